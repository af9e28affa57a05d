"""Datagrams beside the link (worker/datagram.py, console/hub/datagrams.py): each measurement
recorded once, whichever way brings it first; only datagrams signed under the key the camera's
own link gave are taken; a real worker sends them to a real hub, and a restarted one under a
new key. Real hub and worker processes, real ZeroMQ and UDP sockets on 127.0.0.1."""

import dataclasses
import json
import secrets
import socket
import subprocess
import time

import msgpack
import pytest
import zmq
from hypothesis import given, settings
from hypothesis import strategies as st

from console.cli.demo import write_live_site
from db.site import camera_endpoint
from db.sitefile import parse_site, site_to_toml
from tests.test_hostile_hub import CAMERA, OTHER, PAIRS, Hub, Worker
from tests.test_live import TOPSIDE, stop
from worker import protocol
from worker.datagram import MAX_DATAGRAM_BYTES, DatagramError, seal, unseal

GOOD_DX_M, FORGED_DX_M = 0.02, 0.7


@pytest.fixture
def site(tmp_path):
    """c2-p5 with drone-d2 sending datagrams."""
    site = parse_site(write_live_site("c2-p5", "thesis", 10.0, tmp_path))
    cams = tuple(
        dataclasses.replace(c, datagrams=True) if c.id == CAMERA else c for c in site.cameras
    )
    site.path.write_text(site_to_toml(dataclasses.replace(site, cameras=cams)))
    return parse_site(site.path)


class DatagramWorker(Worker):
    """A worker by hand: an XPUB on drone-d2's endpoint (it hears the hub's asks), a key of
    its own, and a UDP socket for datagrams to the port the hub asks with."""

    def __init__(self, site):
        self.camera = CAMERA
        self.ctx = zmq.Context()
        self.pub = self.ctx.socket(zmq.XPUB)
        self.pub.setsockopt(zmq.LINGER, 0)
        self.pub.bind(camera_endpoint(site, site.camera(CAMERA)))
        self.seq = {"meas": 0, "health": 0}
        self.key = secrets.token_bytes(32)
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.port: int | None = None
        self.n = 0
        self.t0_s = time.time()

    def asked(self, timeout_s: float = 30.0) -> int:
        """The hub's first ask for drone-d2's datagrams (beating meanwhile): its UDP port."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.beat()
            if self.pub.poll(200):
                frames = self.pub.recv_multipart()
                if len(frames) == 2 and frames[0] == f"dgram.{CAMERA}".encode():
                    self.port = protocol.decode(frames).body["port"]
                    return self.port
        raise AssertionError("the hub never asked for datagrams")

    def frames(self, seq: int, dx_m: float = GOOD_DX_M, camera: str = CAMERA) -> list[bytes]:
        pair = {CAMERA: ("d2", "D"), OTHER: ("a1", "A")}[camera]
        p = {"pair": pair[0], "cone": pair[1], "offset_m": [dx_m, -0.01, 1.5],
             "cov_m2": [1e-5, 0, 0, 0, 1e-5, 0, 0, 0, 1e-5], "reproj_px": 0.4,
             "jacket_px": 80.0, "topside_px": 80.0}  # fmt: skip
        t_s = self.t0_s + seq * 0.1
        body = {"camera": camera, "seq": seq, "frame": seq, "t_s": t_s, "pairs": [p]}
        return protocol.encode("meas", camera, body)

    def datagram(self, *bodies: bytes, key: bytes | None = None, camera: str = CAMERA) -> None:
        self.udp.sendto(
            seal(key or self.key, camera, self.n, list(bodies)), ("127.0.0.1", self.port)
        )
        self.n += 1

    def close(self) -> None:
        self.udp.close()
        super().close()


def session_body(hub: Hub, test, timeout_s: float = 20.0) -> dict | None:
    """The first session message by the deadline for which test(body) holds."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        frames = hub.heard(b"session.", 2.0)
        if frames is not None and test(body := protocol.decode(frames).body):
            return body
    return None


def test_each_measurement_is_recorded_once_whichever_way_brings_it_first(site, tmp_path):
    """Seqs 0-4 by the link only, 5-9 by a datagram and then the link, 10-14 the other way
    round, 16 by a datagram before 15; seq 6 sent again in a datagram with another offset, 19
    forged under another key, stern-a's under drone-d2's key. Each of 0-19 is recorded once,
    with its true offset, none late, nothing counted stale, lost or restarted; the seven
    datagrams that came first are counted so; the forged ones refused as security events."""
    hub = Hub(site, tmp_path)
    worker = DatagramWorker(site)
    try:
        worker.until_heard(hub)
        worker.asked()
        worker.send(protocol.encode("dkey", CAMERA, {"camera": CAMERA, "key": worker.key}))
        keyed = "select count(*) from events where kind = 'datagrams'"
        assert hub.wait(keyed, 1) == 1, "the hub did not take the key"
        f = [worker.frames(seq) for seq in range(20)]
        rows = lambda: hub.count(PAIRS, CAMERA)  # noqa: E731
        for seq in range(0, 5):
            worker.send(f[seq])
        assert hub.wait(PAIRS, 5, CAMERA) == 5
        for seq in range(5, 10):  # a datagram first, then the link
            worker.datagram(f[seq][1], f[seq - 1][1])
            assert hub.wait(PAIRS, seq + 1, CAMERA) == seq + 1
            worker.send(f[seq])
        for seq in range(10, 15):  # the link first, then a datagram
            worker.send(f[seq])
            assert hub.wait(PAIRS, seq + 1, CAMERA) == seq + 1
            worker.datagram(f[seq][1])
        worker.datagram(f[16][1])  # 16 before 15: a datagram went astray, the next came
        assert hub.wait(PAIRS, 16, CAMERA) == 16
        worker.datagram(f[15][1])
        assert hub.wait(PAIRS, 17, CAMERA) == 17
        worker.send(f[15])
        worker.send(f[16])
        worker.datagram(worker.frames(6, dx_m=FORGED_DX_M)[1])  # seq 6 again, another value
        forged = worker.frames(19, dx_m=FORGED_DX_M)[1]
        worker.datagram(forged, key=secrets.token_bytes(32))  # not under the camera's key
        worker.datagram(worker.frames(19, camera=OTHER)[1], camera=OTHER)  # stern-a: no key
        worker.send(f[17])
        worker.send(f[18])
        worker.send(f[19])
        assert hub.wait(PAIRS, 20, CAMERA) == 20
        body = session_body(
            hub,
            lambda b: b["links"][CAMERA].get("received") == 20 and b["datagrams_refused"] >= 2,
        )
        assert body is not None, "no session message counted all 20 and the refusals"
        assert rows() == 20
    finally:
        worker.close()
    assert hub.close() == 0
    db = hub.db()
    got = list(db.execute(
        "select seq, late, dx_m from pair_measurements where camera = ? order by seq",
        [CAMERA],
    ))  # fmt: skip
    assert [r[0] for r in got] == list(range(20))
    assert all(late == 0 for _, late, _ in got)
    assert all(abs(dx - GOOD_DX_M) < 1e-9 for _, _, dx in got), got
    assert hub.count(PAIRS, OTHER) == 0
    link = body["links"][CAMERA]
    assert link["datagram_first"] == 7  # 5-9, 16 and 15
    assert link["datagrams"] == 13  # 5-9, 10-14, 16, 15 and seq 6 again: all under the key
    assert link["lost_live"] == 0 and link["missing"] == 0
    assert body["lost_messages"][CAMERA] == 0
    assert body["stale_messages"][CAMERA] == 0
    odd = list(db.execute("select kind, text from events where kind in ('stale', 'worker')"))
    assert odd == [], odd
    said = [t for (t,) in db.execute("select text from events where kind = 'security'")]
    assert any("signature does not check" in t for t in said), said
    assert any(f"camera '{OTHER}', which has given no key" in t for t in said), said


def test_a_real_worker_sends_datagrams_and_a_restarted_one_under_a_new_key(site, tmp_path):
    """`topside worker` and `topside hub`: the hub takes the worker's key, measurements come
    first by datagram too, none is recorded twice and none is missing; the worker's health
    says it sends to one hub. Started again, the worker sends under a new key, which the hub
    takes; nothing is refused."""
    store = tmp_path / "store.sqlite"
    hub = Hub(site, tmp_path)
    cmd = [*TOPSIDE, "worker", "--camera", CAMERA, "--site", str(site.path)]
    worker = subprocess.Popen(cmd, stderr=subprocess.DEVNULL)
    keyed = "select count(*) from events where kind = 'datagrams'"
    try:
        assert hub.wait(PAIRS, 40, CAMERA, timeout_s=90) >= 40, "the worker's rows did not come"
        assert hub.wait(keyed, 1) == 1
        assert stop(worker) == 0
        rows = hub.count(PAIRS, CAMERA)
        worker = subprocess.Popen(cmd, stderr=subprocess.DEVNULL)
        assert hub.wait(keyed, 2, timeout_s=60) == 2, "the new run's key was not taken"
        assert hub.wait(PAIRS, rows + 30, CAMERA, timeout_s=60) >= rows + 30
        body = session_body(hub, lambda b: b["links"][CAMERA].get("datagram_first", 0) > 0)
        assert body is not None, "no measurement came first by datagram"
        assert stop(worker) == 0
    finally:
        if worker.poll() is None:
            worker.kill()
    assert hub.close() == 0
    db = hub.db()
    twice = db.execute(
        "select count(*) - count(distinct seq || '/' || t_s) from pair_measurements "
        "where camera = ?",
        [CAMERA],
    ).fetchone()[0]
    assert twice == 0, f"{twice} measurements recorded twice"
    link = body["links"][CAMERA]
    assert link["datagrams"] > 0 and link["missing"] == 0 and link["gone"] == 0
    assert body["datagrams_refused"] == 0
    beats = [json.loads(b) for (b,) in db.execute(
        "select body from health_samples where camera = ? order by rowid", [CAMERA]
    )]  # fmt: skip
    assert any(b.get("datagram_hubs") == 1 and b.get("datagrams_sent", 0) > 0 for b in beats)
    assert store.exists()


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=MAX_DATAGRAM_BYTES + 64))
def test_any_bytes_are_a_datagram_or_one_line_why_not(data):
    """Whatever comes to the hub's UDP port: a checked datagram, or DatagramError with one
    line; nothing else is raised."""
    key = bytes(32)
    try:
        d = unseal(data, lambda camera: key)
    except DatagramError as exc:
        assert "\n" not in str(exc) and len(str(exc)) < 200
    else:
        assert isinstance(d.camera, str)


def test_a_datagram_is_refused_when_large_foreign_garbled_or_not_signed():
    key, other = secrets.token_bytes(32), secrets.token_bytes(32)
    good = seal(key, CAMERA, 3, [b"a", b"b"])
    d = unseal(good, {CAMERA: key}.get)
    assert (d.camera, d.n, d.bodies) == (CAMERA, 3, [b"a", b"b"])
    cases = {
        "at most 1200": good + bytes(MAX_DATAGRAM_BYTES),
        "no TSD1": b"XXXX" + good[4:],
        "not msgpack": good[:4] + b"\xc1" + good[5:],
        "signature does not check": seal(other, CAMERA, 3, [b"a"]),
        "which has given no key": seal(key, OTHER, 3, [b"a"]),
        "signature does not check ": good[:-1] + bytes([good[-1] ^ 1]),
    }
    for why, data in cases.items():
        with pytest.raises(DatagramError, match=why.strip()):
            unseal(data, {CAMERA: key}.get)
    too_many = b"TSD1" + msgpack.packb({"camera": CAMERA, "n": 1, "bodies": [b"x"] * 5})
    with pytest.raises(DatagramError, match="not msgpack"):
        unseal(too_many + bytes(16), {CAMERA: key}.get)
