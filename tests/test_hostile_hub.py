"""Issue 17's probes, each against a real hub process on 127.0.0.1 and real ZeroMQ peers: huge
and countless subscriptions, control requests from anyone, a camera speaking for another, pairs
and values not the site's, replays, and a flood of measurements with seqs going back."""

import os
import socket
import struct
import subprocess
import threading
import time
from pathlib import Path

import pytest
import sqlite_utils
import zmq

from console.cli.demo import free_port, write_live_site
from console.tui.client import request
from db.site import camera_endpoint
from db.sitefile import parse_site
from tests.cli import topside
from tests.test_live import TOPSIDE, stop
from worker import protocol
from worker.security import make_keys, make_operator_keys, secure_worker

CAMERA = "drone-d2"  # pair d2 of cone D
OTHER = "stern-a"  # pair a1 of cone A


@pytest.fixture
def site(tmp_path):
    return parse_site(write_live_site("c2-p5", "thesis", 10.0, tmp_path))


class Hub:
    """A hub process of the site, its store, and a console's subscriber on its publisher."""

    def __init__(self, site, tmp: Path, *extra: str):
        self.store = tmp / "store.sqlite"
        self.port = free_port()
        self.publish = f"tcp://127.0.0.1:{self.port}"
        self.proc = subprocess.Popen(
            [
                *TOPSIDE,
                "hub",
                "--site",
                str(site.path),
                "--db",
                str(self.store),
                "--publish",
                self.publish,
                "--log-level",
                "WARNING",
                *extra,
            ]
        )
        self.ctx = zmq.Context()
        self.sub = self.ctx.socket(zmq.SUB)
        self.sub.setsockopt(zmq.LINGER, 0)
        for prefix in (b"cone.", b"health.", b"session."):
            self.sub.setsockopt(zmq.SUBSCRIBE, prefix)
        self.sub.connect(self.publish)

    def heard(self, prefix: bytes, timeout_s: float = 30.0) -> list[bytes] | None:
        """The next message of a topic prefix the console hears, or None by the deadline."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.sub.poll(100):
                frames = self.sub.recv_multipart()
                if frames[0].startswith(prefix):
                    return frames
        return None

    def rss_kb(self) -> int:
        for line in Path(f"/proc/{self.proc.pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
        raise AssertionError("no VmRSS")

    def db(self) -> sqlite_utils.Database:
        return sqlite_utils.Database(self.store)

    def count(self, sql: str, *args) -> int:
        try:
            return self.db().execute(sql, args).fetchone()[0]
        except Exception:  # the tables come with the hub's first migration
            return 0

    def wait(self, sql: str, n: int, *args, timeout_s: float = 30.0) -> int:
        deadline = time.monotonic() + timeout_s
        got = 0
        while time.monotonic() < deadline:
            got = self.count(sql, *args)
            if got >= n:
                return got
            time.sleep(0.2)
        return got

    def close(self) -> int:
        self.sub.close(0)
        self.ctx.destroy(linger=0)
        return stop(self.proc) if self.proc.poll() is None else self.proc.returncode


class Worker:
    """A fake worker: a PUB bound on a camera's endpoint, sending what a test tells it."""

    def __init__(self, site, camera: str, keys: Path | None = None):
        self.camera = camera
        self.ctx = zmq.Context()
        self.pub = self.ctx.socket(zmq.PUB)
        self.pub.setsockopt(zmq.LINGER, 0)
        self.pub.setsockopt(zmq.SNDHWM, 100_000)
        if keys is not None:
            secure_worker(self.pub, keys, camera)
        self.pub.bind(camera_endpoint(site, site.camera(camera)))
        self.seq = {"meas": 0, "health": 0}

    def beat(self, name: str | None = None, **body) -> list[bytes]:
        name = name or self.camera
        b = {"camera": name, "seq": self.seq["health"], "t_s": time.time(), "state": "live",
             "fps": 10.0} | body  # fmt: skip
        self.seq["health"] += 1
        return self.send(protocol.encode("health", name, b))

    def meas(self, name=None, pair=None, seq=None, body=None, **fields) -> list[bytes]:
        """A measurement of one pair (the camera's own unless told), its fields as told."""
        name = name or self.camera
        pair = pair or {"drone-d2": ("d2", "D"), "stern-a": ("a1", "A")}[name]
        p = {"pair": pair[0], "cone": pair[1], "offset_m": [0.02, -0.01, 1.5],
             "cov_m2": [1e-5, 0, 0, 0, 1e-5, 0, 0, 0, 1e-5], "reproj_px": 0.4,
             "jacket_px": 80.0, "topside_px": 80.0, "roll_deg": 0.0} | fields  # fmt: skip
        k = self.seq["meas"] if seq is None else seq
        body = {"camera": name, "seq": k, "frame": k, "t_s": time.time(), "pairs": [p]} | (
            body or {}
        )
        self.seq["meas"] += 1
        return self.send(protocol.encode("meas", name, body))

    def send(self, frames: list[bytes]) -> list[bytes]:
        self.pub.send_multipart(frames)
        return frames

    def until_heard(self, hub: Hub, timeout_s: float = 40.0) -> None:
        """Heartbeats until the hub republishes one (its link to this endpoint is up)."""
        deadline = time.monotonic() + timeout_s
        topic = f"health.{self.camera}".encode()
        while time.monotonic() < deadline:
            self.beat()
            if hub.heard(topic, 0.5) is not None:
                return
        raise AssertionError(f"the hub never heard {self.camera}")

    def close(self) -> None:
        self.pub.close(0)
        self.ctx.destroy(linger=0)


@pytest.fixture
def hub_of(site, tmp_path):
    made = []

    def make(*extra: str) -> Hub:
        made.append(Hub(site, tmp_path, *extra))
        return made[-1]

    yield make
    for hub in made:
        hub.close()


PAIRS = "select count(*) from pair_measurements where camera = ?"
cut: list[int] = []  # how many bytes of each huge subscription went before the hub hung up


def huge_subscription(port: int, size_mb: int) -> threading.Thread:
    """A ZMTP 3.0 peer (an XSUB, by hand: a real XSUB keeps its own subscriptions in a trie and
    would itself grow by gigabytes) that sends one subscription of size_mb MB to the hub's
    publisher, streamed; the thread ends when the hub hangs up or all is sent."""

    def run() -> None:
        sent = 0
        with socket.create_connection(("127.0.0.1", port), timeout=20) as s:
            try:
                s.sendall(
                    b"\xff" + bytes(8) + b"\x7f\x03\x00" + b"NULL".ljust(20, b"\0") + bytes(32)
                )
                ready = b"\x05READY\x0bSocket-Type" + struct.pack(">I", 4) + b"XSUB"
                s.sendall(b"\x04" + bytes([len(ready)]) + ready)
                s.sendall(b"\x02" + struct.pack(">Q", 1 + (size_mb << 20)) + b"\x01")
                chunk = b"x" * (1 << 20)
                for _ in range(size_mb):
                    s.sendall(chunk)
                    sent += len(chunk)
            except OSError:  # the hub hung up: what it does with an over-long message
                pass
        cut.append(sent)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


def test_huge_and_countless_subscriptions_leave_the_hub_recording_and_small(site, hub_of):
    """3 x 10 MB and 3 x 100 MB subscriptions on the publish port, then 50,000 distinct ones:
    the hub refuses them, records every measurement meanwhile, keeps publishing cones, stays
    within +50 MB of RSS and stops on SIGTERM."""
    hub = hub_of()
    worker = Worker(site, CAMERA)
    try:
        worker.until_heard(hub)
        sent = 0
        for _ in range(20):  # the hub settles: its store, its caches
            worker.meas()
            sent += 1
            time.sleep(0.05)
        assert hub.wait(PAIRS, sent, CAMERA) == sent
        base_kb = hub.rss_kb()
        attacker = zmq.Context()
        cut.clear()
        peak_kb, cones, last_cone, gap_s = base_kb, 0, time.monotonic(), 0.0
        before = sent
        for size_mb in (10, 10, 10, 100, 100, 100):
            link = huge_subscription(hub.port, size_mb)
            end = time.monotonic() + 1.0
            while time.monotonic() < end:  # the hub goes on meanwhile
                worker.meas()
                sent += 1
                if hub.heard(b"cone.", 0.05) is not None:
                    cones += 1
                    gap_s = max(gap_s, time.monotonic() - last_cone)
                    last_cone = time.monotonic()
                peak_kb = max(peak_kb, hub.rss_kb())
            link.join(20)
            assert not link.is_alive() and cut[-1] < size_mb << 20, cut  # cut off early
        flood = attacker.socket(zmq.XSUB)
        flood.setsockopt(zmq.LINGER, 0)
        flood.connect(hub.publish)
        for i in range(50_000):
            flood.send(b"\x01cone." + f"{i:0120d}".encode())
            if i % 5000 == 0:
                worker.meas()
                sent += 1
                peak_kb = max(peak_kb, hub.rss_kb())
        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            worker.meas()
            sent += 1
            hub.heard(b"cone.", 0.05)
            peak_kb = max(peak_kb, hub.rss_kb())
        flood.close(0)
        attacker.destroy(linger=0)
        print(f"RSS {base_kb} -> peak {peak_kb} kB; bytes sent before the hang-up {cut}; "
              f"{cones} cone messages, longest gap {gap_s:.2f} s; {sent} measurements")  # fmt: skip
        assert hub.wait(PAIRS, sent, CAMERA) == sent  # not one measurement lost
        assert sent - before > 50
        assert cones > 0 and gap_s < 3.0, (cones, gap_s)  # cones published all the while
        assert peak_kb - base_kb < 50 * 1024, (base_kb, peak_kb)
        session = hub.heard(b"session.", 5.0)
        assert session is not None
        assert protocol.decode(session).body["subscriptions_refused"] > 0
    finally:
        worker.close()
    assert hub.close() == 0  # SIGTERM heard


def test_control_requests_name_the_os_user_and_never_shelve_a_high_alarm(site, hub_of):
    """Without --keys: whatever a request says its operator is, the alarm log names the OS user
    of the process that sent it; a HIGH alarm is not shelved, a shelf lasts at most 15 min."""
    import getpass

    hub = hub_of()
    control = f"tcp://127.0.0.1:{hub.port + 1}"
    worker = Worker(site, CAMERA)
    try:
        worker.until_heard(hub)
        for _ in range(40):  # an unknown marker in view: marker-unknown (medium), after 1 s
            worker.meas(body={"pairs": [], "unknown_ids": [77]})
            worker.beat()
            time.sleep(0.1)
        unknown = f"marker-unknown.{CAMERA}.77"
        assert hub.wait("select count(*) from alarm_log where alarm = ?", 1, unknown) == 1
        # its heartbeats stop: camera-lost, a HIGH alarm, waited for below
        lost = f"camera-lost.{CAMERA}"
        assert hub.wait("select count(*) from alarm_log where alarm = ?", 1, lost) == 1
        liar = {"operator": "captain@bridge"}
        r = request(control, {"op": "shelve", "alarm": lost, "seconds": 1e9, **liar})
        assert r["ok"] is False and "never shelved" in r["text"], r
        r = request(control, {"op": "shelve", "alarm": unknown, "seconds": 1e9, **liar})
        assert r == {"v": 1, "ok": True, "text": f"shelved {unknown} for 900 s"}
        r = request(control, {"op": "ack", "alarm": "*", **liar})
        assert r["ok"] is True
    finally:
        worker.close()
    assert hub.close() == 0
    me = f"{getpass.getuser()}@{socket.gethostname()}"
    rows = list(hub.db().execute("select what, operator from alarm_log where operator is not null"))
    assert rows and {op for _, op in rows} == {me}, rows
    assert ("shelved", me) in rows and ("acknowledged", me) in rows


def test_control_with_keys_takes_requests_from_operator_keys_only(site, tmp_path, hub_of,
                                                                  monkeypatch):  # fmt: skip
    """With --keys: a request without a key, or with a stranger's, never reaches the alarms
    and is a security event and an alarm; an operator's key acts, named by its file."""
    keys, stranger = tmp_path / "keys", tmp_path / "stranger"
    r = topside("keys", "--out", keys, "--camera", CAMERA, "--operator", "anna")
    assert r.returncode == 0, r.stderr
    assert (keys / "operators" / "anna.key").is_file() and "anna's console" in r.stdout
    make_keys(stranger, [])
    make_operator_keys(stranger, ["anna"])  # a pair named anna, but not the listed one
    (stranger / "hub.key").write_bytes((keys / "hub.key").read_bytes())
    hub = hub_of("--keys", str(keys))
    control = f"tcp://127.0.0.1:{hub.port + 1}"
    worker = Worker(site, CAMERA, keys)
    try:
        worker.until_heard(hub)
        # its heartbeats stop: camera-lost, a HIGH alarm, waited for below
        lost = f"camera-lost.{CAMERA}"
        assert hub.wait("select count(*) from alarm_log where alarm = ?", 1, lost) == 1
        liar = {"op": "ack", "alarm": "*", "operator": "captain@bridge"}
        monkeypatch.setenv("TOPSIDE_OPERATOR_KEY", str(tmp_path / "none.key_secret"))
        assert "no such key file" in request(control, liar)["text"]
        monkeypatch.setenv("HOME", str(tmp_path))  # no ~/.config/topside/operator.key_secret
        monkeypatch.delenv("TOPSIDE_OPERATOR_KEY")
        assert request(control, liar, timeout_s=1.0)["ok"] is False  # plain: no handshake
        monkeypatch.setenv("TOPSIDE_OPERATOR_KEY", str(stranger / "consoles/anna.key_secret"))
        assert request(control, liar, timeout_s=1.0)["ok"] is False
        assert hub.wait("select count(*) from events where kind = 'security'", 1) >= 1
        assert hub.wait("select count(*) from alarm_log where alarm = 'control-refused'", 1)
        assert hub.count("select count(*) from alarm_log where what = 'acknowledged'") == 0
        monkeypatch.setenv("TOPSIDE_OPERATOR_KEY", str(keys / "consoles/anna.key_secret"))
        r = request(control, liar)
        assert r["ok"] is True and r["text"].startswith("acknowledged"), r
    finally:
        worker.close()
    assert hub.close() == 0
    acks = list(
        hub.db().execute("select alarm, operator from alarm_log where what = 'acknowledged'")
    )
    assert acks and {op for _, op in acks} == {"anna"}, acks
    texts = [t for (t,) in hub.db().execute("select text from events where kind = 'security'")]
    assert any("control request" in t for t in texts), texts


def both_speak(worker: Worker, n: int, pause_s: float = 0.0) -> None:
    """n of stern-a's measurements sent on the worker's link, each beside one of its own."""
    for _ in range(n):
        worker.meas(OTHER)
        worker.meas()
        if pause_s:
            time.sleep(pause_s)  # a pace, not a wait: the hub is not waited for here


def test_a_camera_speaks_only_for_itself(site, hub_of):
    """A publisher on drone-d2's endpoint sends stern-a's measurements: none is recorded, the
    refusal is a security event (one a second at most); its own are."""
    hub = hub_of()
    worker = Worker(site, CAMERA)
    try:
        worker.until_heard(hub)
        both_speak(worker, 30, pause_s=0.05)
        assert hub.wait(PAIRS, 30, CAMERA) == 30
    finally:
        worker.close()
    assert hub.close() == 0
    assert hub.count(PAIRS, OTHER) == 0
    assert hub.count("select count(*) from health_samples where camera = ?", OTHER) == 0
    said = [t for (t,) in hub.db().execute("select text from events where kind = 'security'")]
    assert said and all(f"meas.{OTHER} from camera {CAMERA}'s link" in t for t in said), said
    assert len(said) <= 5  # 30 refused in 1.5 s: a burst of 3, then one a second


def test_pairs_cones_and_values_must_be_the_sites(site, hub_of):
    """Pair zz of cone Q, pair d2 said to be of cone A, jacket_px -1e300, an offset of 200 m:
    none is stored; the good ones around them are."""
    hub = hub_of()
    worker = Worker(site, CAMERA)
    try:
        worker.until_heard(hub)
        for bad in (
            {"pair": ("zz", "Q")},
            {"pair": ("d2", "A")},
            {"jacket_px": -1e300},
            {"topside_px": 0.0},
            {"offset_m": [200.0, 0.0, 1.0]},
        ):
            worker.meas(**bad)
            worker.meas()
        assert hub.wait(PAIRS, 5, CAMERA) == 5
    finally:
        worker.close()
    assert hub.close() == 0
    rows = list(hub.db().execute("select pair, cone, jacket_px from pair_measurements"))
    assert rows == [("d2", "D", 80.0)] * 5, rows
    bad = [t for (t,) in hub.db().execute("select text from events where kind = 'bad-message'")]
    assert any("pair 'zz' is not the site's" in t for t in bad), bad


def test_replayed_messages_are_dropped_and_counted(site, hub_of):
    """15 captured messages sent again 10 s later (the camera lost meanwhile): no duplicate
    row, no "back" event; one event tells they were dropped, with their count."""
    hub = hub_of()
    worker = Worker(site, CAMERA)
    try:
        worker.until_heard(hub)
        captured = []
        for _ in range(5):
            captured += [worker.beat(), worker.meas(), worker.meas()]
            time.sleep(0.1)
        assert hub.wait(PAIRS, 10, CAMERA) == 10
        lost = "select count(*) from events where kind = 'camera' and text like '%no heartbeat%'"
        assert hub.wait(lost, 1, timeout_s=20.0) == 1
        time.sleep(max(0.0, 10.0 - 4.0))
        for frames in captured:
            worker.send(frames)
        assert hub.wait("select count(*) from events where kind = 'stale'", 1) >= 1
        deadline, counted = time.monotonic() + 10.0, None
        while counted != len(captured) and time.monotonic() < deadline:
            session = hub.heard(b"session.", 2.0)
            counted = protocol.decode(session).body["stale_messages"][CAMERA] if session else None
        assert counted == len(captured)  # each replayed message counted once
    finally:
        worker.close()
    assert hub.close() == 0
    assert hub.count(PAIRS, CAMERA) == 10
    assert hub.count("select count(*) from events where text like '%is back%'") == 0
    assert hub.count("select count(*) from events where text = 'worker restarted'") == 0
    assert hub.count(lost) == 1
    stale = hub.db().execute("select text from events where kind = 'stale'").fetchall()
    assert len(stale) <= 3 and "a replay or a repeat, dropped" in stale[0][0], stale


def test_a_flood_with_seqs_going_back_is_dropped_and_its_events_rate_limited(site, hub_of):
    """943 measurements without heartbeats, seq going back from 942 to 0, over some 6 s: the
    first is stored, a worker restart is taken at most once every 2 s, the rest dropped; the
    camera's events stay at about one a second of each kind."""
    hub = hub_of()
    worker = Worker(site, CAMERA)
    try:
        worker.until_heard(hub)
        start = time.monotonic()
        for seq in range(942, -1, -1):
            worker.meas(seq=seq)
            time.sleep(0.006)
        took_s = time.monotonic() - start
        time.sleep(2.0)
    finally:
        worker.close()
    assert hub.close() == 0
    stored = hub.count(PAIRS, CAMERA)
    assert 1 <= stored <= 2 + took_s / 2.0, (stored, took_s)
    events = hub.count("select count(*) from events where source = ?", CAMERA)
    kinds = {k for (k,) in hub.db().execute("select kind from events where source = ?", [CAMERA])}
    assert events <= len(kinds) * (3 + took_s + 4), (events, kinds, took_s)
    held = [d for (d,) in hub.db().execute("select data from events where source = ?", [CAMERA])]
    assert any(d and "suppressed" in d for d in held) or events < 10
    assert os.path.exists(hub.store)


def impostor(site, keys: Path, key: str, on_camera: str) -> tuple[zmq.Context, zmq.Socket]:
    """A CURVE publisher with camera `key`'s pair from `keys`, bound on `on_camera`'s endpoint."""
    ctx = zmq.Context()
    pub = ctx.socket(zmq.PUB)
    pub.setsockopt(zmq.LINGER, 0)
    secure_worker(pub, keys, key)
    pub.bind(camera_endpoint(site, site.camera(on_camera)))
    return ctx, pub


def test_with_keys_a_camera_speaks_only_with_its_own_key(site, tmp_path, hub_of):
    """With --keys, stern-a's (listed) key on drone-d2's endpoint: nothing it sends is taken,
    not even as drone-d2; drone-d2's own key there is."""
    keys = tmp_path / "keys"
    make_keys(keys, [CAMERA, OTHER])
    hub = hub_of("--keys", str(keys))
    thief, pub = impostor(site, keys, OTHER, CAMERA)
    try:
        said = "select count(*) from events where kind = 'security' and text like ?"
        deadline, seq = time.monotonic() + 40.0, 0
        while time.monotonic() < deadline:  # until the hub has connected and said so
            body = {"camera": CAMERA, "seq": seq, "t_s": time.time(), "state": "stalled", "fps": 1}
            pub.send_multipart(protocol.encode("health", CAMERA, body))
            seq += 1
            if hub.count(said, f"%{OTHER} (its key) on {CAMERA}%"):
                break
            time.sleep(0.1)
        assert hub.count(said, f"%{OTHER} (its key) on {CAMERA}%") >= 1
    finally:
        pub.close(0)
        thief.destroy(linger=0)
    worker = Worker(site, CAMERA, keys)
    try:
        worker.until_heard(hub)
        worker.meas()
        assert hub.wait(PAIRS, 1, CAMERA) == 1
    finally:
        worker.close()
    assert hub.close() == 0
    states = {s for (s,) in hub.db().execute("select state from health_samples")}
    assert states == {"live"}  # the real worker's heartbeats, none of the thief's


def test_a_strangers_key_refused_again_and_again_leaves_the_hub_recording(site, tmp_path, hub_of):
    """A valid CURVE pair the hub does not list, on drone-d2's endpoint: ZeroMQ retries it some
    7 times a second and the hub leaves those retries to it (disconnecting a link mid-handshake
    aborts libzmq 4.3.5); it counts the refusals, records the listed worker, and stops cleanly."""
    keys, stranger = tmp_path / "keys", tmp_path / "stranger"
    make_keys(keys, [CAMERA, OTHER])
    make_keys(stranger, [CAMERA])
    (stranger / "hub.key").write_bytes((keys / "hub.key").read_bytes())
    hub = hub_of("--keys", str(keys))
    ctx, pub = impostor(site, stranger, CAMERA, CAMERA)
    worker = Worker(site, OTHER, keys)
    try:
        worker.until_heard(hub)
        body, deadline = {}, time.monotonic() + 60.0
        while body.get("handshakes_refused", 0) < 20:  # some three seconds of refusals
            assert time.monotonic() < deadline, f"refusals not counted: {body}"
            frames = hub.heard(b"session.", 5.0)
            body = protocol.decode(frames).body if frames else body
        assert body["relinks"] == 0  # every refused link was ZeroMQ's to retry
        worker.meas()
        assert hub.wait(PAIRS, 1, OTHER) == 1
        assert hub.proc.poll() is None
    finally:
        pub.close(0)
        ctx.destroy(linger=0)
        worker.close()
    assert hub.close() == 0


def test_a_camera_named_by_host_is_still_itself_after_its_worker_restarts(site, tmp_path):
    """drone-d2's endpoint named by host (tcp://localhost:PORT). ZeroMQ names a link's retries
    by the address it resolved (tcp://127.0.0.1:PORT): read as given, the restarted worker's
    link was bound to no camera (another camera's messages on it taken) and its retries were
    not seen as retries (the hub disconnected the link, the abort's way). Both before and
    after the restart, stern-a's messages on it are refused, and no link is made anew."""
    text = site.path.read_text()
    ours = camera_endpoint(site, site.camera(CAMERA))
    named = site.path.with_name("named.toml")
    named.write_text(text.replace(f'"{ours}"', f'"{ours.replace("127.0.0.1", "localhost")}"'))
    site = parse_site(named)
    assert camera_endpoint(site, site.camera(CAMERA)).startswith("tcp://localhost:")
    hub = Hub(site, tmp_path)
    try:
        for life in range(2):  # the worker, then the worker started again
            worker = Worker(site, CAMERA)
            try:
                worker.until_heard(hub)
                both_speak(worker, 10)
                assert hub.wait(PAIRS, 10 * (life + 1), CAMERA) == 10 * (life + 1)
            finally:
                worker.close()
        body = {}
        while "relinks" not in body:
            frames = hub.heard(b"session.", 5.0)
            assert frames is not None, "no session message"
            body = protocol.decode(frames).body
        assert body["relinks"] == 0
    finally:
        assert hub.close() == 0
    assert hub.count(PAIRS, OTHER) == 0
