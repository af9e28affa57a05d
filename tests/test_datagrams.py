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
from tests import test_hostile_hub
from tests.test_hostile_hub import CAMERA, OTHER, PAIRS, Hub, Worker
from tests.test_live import TOPSIDE, stop
from worker import protocol
from worker.datagram import MAX_DATAGRAM_BYTES, DatagramError, hub_key, seal, unseal
from worker.security import make_keys, secure_worker

GOOD_DX_M, FORGED_DX_M = 0.02, 0.7


@pytest.fixture
def keys(tmp_path):
    """CURVE keys of the hub and drone-d2: datagrams are only with them."""
    make_keys(tmp_path / "keys", [CAMERA, OTHER])
    return tmp_path / "keys"


# Hub processes of this module's site, each stopped at teardown whatever the test did
hub_of = test_hostile_hub.hub_of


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
    """A worker by hand: an XPUB on drone-d2's endpoint (it hears the hub's requests), a run
    key of its own, and a UDP socket for datagrams to the port and nonce the hub asks with."""

    def __init__(self, site, keys):
        self.camera = CAMERA
        self.ctx = zmq.Context()
        self.pub = self.ctx.socket(zmq.XPUB)
        self.pub.setsockopt(zmq.LINGER, 0)
        secure_worker(self.pub, keys, CAMERA)
        self.pub.bind(camera_endpoint(site, site.camera(CAMERA)))
        self.seq = {"meas": 0, "health": 0}
        self.key = secrets.token_bytes(32)
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.port: int | None = None
        self.nonce = b""
        self.n = 0
        self.t0_s = self.started_s = time.time()
        self.asks: list[dict] = []  # the hub's requests up the link, in order

    def beat(self, name: str | None = None, **body) -> list[bytes]:
        return super().beat(name, pid=4242, started_s=self.started_s, **body)

    def heard(self, timeout_s: float = 0.2) -> None:
        """The hub's requests that came up the link meanwhile (subscriptions aside)."""
        while self.pub.poll(int(timeout_s * 1000)):
            frames = self.pub.recv_multipart()
            if len(frames) == 2:
                self.asks.append({"topic": frames[0].decode(), **protocol.decode(frames).body})
            timeout_s = 0.0

    def asked(self, timeout_s: float = 30.0) -> None:
        """The hub's first ask for drone-d2's datagrams (beating meanwhile), answered with the
        run key."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.beat()
            self.heard()
            asks = [a for a in self.asks if a["topic"] == f"dgram.{CAMERA}"]
            if asks:
                self.port, self.nonce = asks[0]["port"], asks[0]["nonce"]
                body = {"camera": CAMERA, "key": self.key, "pid": 4242,
                        "started_s": self.started_s}  # fmt: skip
                self.send(protocol.encode("dkey", CAMERA, body))
                return
        raise AssertionError("the hub never asked for datagrams")

    def frames(self, seq: int, dx_m: float = GOOD_DX_M, camera: str = CAMERA) -> list[bytes]:
        pair = {CAMERA: ("d2", "D"), OTHER: ("a1", "A")}[camera]
        p = {"pair": pair[0], "cone": pair[1], "offset_m": [dx_m, -0.01, 1.5],
             "cov_m2": [1e-5, 0, 0, 0, 1e-5, 0, 0, 0, 1e-5], "reproj_px": 0.4,
             "jacket_px": 80.0, "topside_px": 80.0}  # fmt: skip
        t_s = self.t0_s + seq * 0.1
        body = {"camera": camera, "seq": seq, "frame": seq, "t_s": t_s, "pairs": [p]}
        return protocol.encode("meas", camera, body)

    def datagram(self, *bodies: bytes, key: bytes | None = None, camera: str = CAMERA) -> bytes:
        data = seal(key or hub_key(self.key, self.nonce), camera, self.n, list(bodies))
        self.n += 1
        return self.again(data)

    def again(self, data: bytes) -> bytes:
        self.udp.sendto(data, ("127.0.0.1", self.port))
        return data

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


def test_each_measurement_is_recorded_once_whichever_way_brings_it_first(site, keys, hub_of):
    """Seqs 0-4 by the link only; 5-9 by a datagram and then the link; 10-14 the other way
    round; 16 by a datagram before 15; 17-21 by datagrams alone while the link skips them (a
    link that dropped), 19 lost both ways. Then seq 6 again in a datagram with another offset,
    a datagram sent twice, 24 forged under another key, stern-a's under drone-d2's key, and
    seq 7 again on the link. Each of 0-23 but 19 is recorded once with its true offset, none
    late; only 19 is asked of the worker's spool; the repeats are refused as such, the forged
    as security events, and nothing but 19 is counted lost; no restart."""
    hub = hub_of("--keys", str(keys))
    worker = DatagramWorker(site, keys)
    try:
        worker.until_heard(hub)
        worker.asked()
        keyed = "select count(*) from events where kind = 'datagrams'"
        assert hub.wait(keyed, 1) == 1, "the hub did not take the key"
        f = [worker.frames(seq) for seq in range(25)]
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
        for seq in (17, 18, 20, 21):  # the link is down; 19 is lost both ways
            worker.datagram(f[seq][1])
        twice = worker.datagram(f[22][1])
        assert hub.wait(PAIRS, 22, CAMERA) == 22
        worker.send(f[22])  # the link back: it skipped 17-21
        worker.send(f[23])
        assert hub.wait(PAIRS, 23, CAMERA) == 23
        worker.datagram(worker.frames(6, dx_m=FORGED_DX_M)[1])  # seq 6 again, another value
        worker.again(twice)  # the same datagram again
        forged = worker.frames(24, dx_m=FORGED_DX_M)[1]
        for _ in range(20):  # not under the camera's key: told of at the 20th in a row
            worker.datagram(forged, key=secrets.token_bytes(32))
        worker.datagram(worker.frames(24, camera=OTHER)[1], camera=OTHER)  # stern-a: no key
        worker.send(f[7])  # a repeat on the link of one a datagram brought first
        body = session_body(
            hub,
            lambda b: (
                b["links"][CAMERA].get("datagrams_replayed") == 1
                and b["datagrams_refused"] >= 21
                and b["stale_messages"][CAMERA] >= 1
            ),
        )
        last = session_body(hub, lambda b: True)
        assert body is not None, (
            "no session message counted the repeats and the refusals: "
            f"{last and (last['links'][CAMERA], last['datagrams_refused'], last['stale_messages'])}"
        )
        worker.heard(0.5)
    finally:
        worker.close()
    assert hub.close() == 0
    db = hub.db()
    got = list(db.execute(
        "select seq, late, dx_m from pair_measurements where camera = ? order by seq",
        [CAMERA],
    ))  # fmt: skip
    assert [r[0] for r in got] == [s for s in range(24) if s != 19]
    assert all(late == 0 for _, late, _ in got)
    assert all(abs(dx - GOOD_DX_M) < 1e-9 for _, _, dx in got), got
    assert hub.count(PAIRS, OTHER) == 0
    resends = [(a["from_seq"], a["to_seq"]) for a in worker.asks if a["topic"].startswith("resend")]
    assert resends and set(resends) == {(19, 19)}, resends  # asked again while unanswered
    link = body["links"][CAMERA]
    assert link["datagram_first"] == 12  # 5-9, 16, 15, 17, 18, 20-22
    assert link["datagrams"] == 18  # 5-9, 10-14, 16, 15, 17, 18, 20-22, seq 6 again
    assert link["lost_live"] == 1 and link["missing"] == 1  # 19
    assert body["lost_messages"][CAMERA] == 1  # 19
    assert body["stale_messages"][CAMERA] == 1  # seq 7 again on the link (datagrams repeat)
    assert not list(db.execute("select text from events where kind = 'worker'"))
    said = [t for (t,) in db.execute("select text from events where kind = 'security'")]
    assert any("signature does not check (20 in a row)" in t for t in said), said
    assert any(f"camera '{OTHER}', which has given no key" in t for t in said), said


def test_a_real_worker_sends_datagrams_and_a_restarted_one_under_a_new_key(
    site, keys, tmp_path, hub_of
):
    """`topside worker` and `topside hub`: the hub takes the worker's key, measurements come
    first by datagram too, none is recorded twice and none is missing; the worker's health
    says it sends to one hub. Started again, the worker sends under a new key, which the hub
    takes; nothing is refused."""
    store = tmp_path / "store.sqlite"
    hub = hub_of("--keys", str(keys))
    cmd = [*TOPSIDE, "worker", "--camera", CAMERA, "--site", str(site.path), "--keys", str(keys)]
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


def test_without_keys_the_hub_asks_for_no_datagrams_and_says_why(hub_of):
    """A plain hub (no --keys): the key and the nonce would cross a link anyone on the box
    can read, so datagrams are off; an event says so and the links carry everything."""
    hub = hub_of()
    try:
        said = "select count(*) from events where kind = 'datagrams' and text like ?"
        assert hub.wait(said, 1, "%need CURVE keys%") == 1
        body = session_body(hub, lambda b: True)
        assert body is not None and body["datagrams"] is None
    finally:
        assert hub.close() == 0


def test_a_worker_started_again_during_a_long_silence_is_taken_at_its_first_heartbeat(site, hub_of):
    """A worker at seq 1500 goes silent (a radio cut) and is started again; it is back at seq
    1200 of its new run, past the 1000 a restart is judged by. Its new run's heartbeat (a
    later started_s) says so: the new run's measurements are recorded, not stale. A replay of
    the old run's heartbeat says nothing, and the old run's measurement after it is stale
    although its seq is past the new run's."""
    hub = hub_of()
    worker = Worker(site, OTHER)
    try:
        first_run = time.time() - 600.0
        worker.seq["health"] = 0
        deadline = time.monotonic() + 40
        while hub.heard(f"health.{OTHER}".encode(), 0.5) is None:
            worker.beat(started_s=first_run, pid=1)
            assert time.monotonic() < deadline, "the hub never heard the worker"
        old = worker.meas(seq=1500)
        assert hub.wait(PAIRS, 1, OTHER) == 1
        worker.seq["health"] = 900  # the new run's heartbeats, past RESTART_SEQ too
        worker.beat(started_s=time.time(), pid=2)
        for seq in range(1200, 1205):
            worker.meas(seq=seq)
        assert hub.wait(PAIRS, 6, OTHER) == 6, "the new run's measurements were not recorded"
        worker.beat(started_s=first_run, pid=1)  # the old run's heartbeat again
        worker.send(old)
        worker.meas(seq=1205)
        assert hub.wait(PAIRS, 7, OTHER) == 7
        body = session_body(hub, lambda b: b["stale_messages"][OTHER] >= 1)
        assert body is not None, "the old run's measurement was not stale"
    finally:
        worker.close()
    assert hub.close() == 0
    seqs = [r[0] for r in hub.db().execute(
        "select seq from pair_measurements where camera = ? order by rowid", [OTHER]
    )]  # fmt: skip
    assert seqs == [1500, 1200, 1201, 1202, 1203, 1204, 1205]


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
    """Each refusal names why, in one line; nothing but the header is read before the
    signature checks."""
    import hashlib
    import hmac

    key, other = secrets.token_bytes(32), secrets.token_bytes(32)
    good = seal(key, CAMERA, 3, [b"a", b"b"])
    d = unseal(good, {CAMERA: key}.get)
    assert (d.camera, d.n, d.bodies) == (CAMERA, 3, [b"a", b"b"])

    def signed(payload: bytes) -> bytes:
        head = b"TSD2" + bytes([len(CAMERA)]) + CAMERA.encode() + payload
        return head + hmac.new(key, head, hashlib.sha256).digest()[:16]

    cases = {
        "at most 1200": good + bytes(MAX_DATAGRAM_BYTES),
        "no TSD2": b"XXXX" + good[4:],
        "too short": good[: 5 + len(CAMERA)],
        "is not msgpack": signed(b"\xc1"),
        "not a map": signed(msgpack.packb([1, 2])),
        "fields n, bodies": signed(msgpack.packb({"n": -1, "bodies": []})),
        "not msgpack": signed(msgpack.packb({"n": 1, "bodies": [b"x"] * 5})),  # over 4
        "signature does not check": seal(other, CAMERA, 3, [b"a"]),
        "which has given no key": seal(key, OTHER, 3, [b"a"]),
    }
    for why, data in cases.items():
        with pytest.raises(DatagramError, match=why):
            unseal(data, {CAMERA: key}.get)
    flipped = good[:-1] + bytes([good[-1] ^ 1])
    with pytest.raises(DatagramError, match="signature does not check"):
        unseal(flipped, {CAMERA: key}.get)
