"""The hub on real ZeroMQ sockets on 127.0.0.1 and a real SQLite file: messages in, cones
tracked and recorded, garbage counted and survived, the last values for a late console, the
session resumed after a restart. (Workers feeding a hub end to end: tests/test_live.py.)"""

import getpass
import signal
import socket
import subprocess
import sys
import threading
import time
from types import SimpleNamespace

import msgpack
import numpy as np
import pytest
import sqlite_utils
import zmq

from console.cli.demo import free_port
from console.hub.service import Hub, closed_epochs
from console.tracking.cones import epochs
from console.tui.client import request
from db.sitefile import parse_site
from tests.test_faults import until_session
from worker import protocol
from worker.protocol import CAMERA_LOST_S

TOPSIDE = [sys.executable, "-m", "console.cli"]

SITE = """
[site]
name = "hub test"

[[cone]]
name = "A"
x_m = 15.0
y_m = -12.0
z_m = 0.0
d_max_m = 1.2
d_min_m = 0.4
s_m = 1.0

[[cone]]
name = "D"
x_m = -15.0
y_m = 12.0
z_m = 0.0
d_max_m = 1.2
d_min_m = 0.4
s_m = 1.0

[[pair]]
id = "a1"
cone = "A"
jacket_marker = 10
topside_marker = 11
marker_size_m = 1.0
h_m = 2.5

[[pair]]
id = "a2"
cone = "A"
jacket_marker = 12
topside_marker = 13
marker_size_m = 1.0
h_m = 2.5

[[camera]]
id = "cam1"
source = "file:cam1.avi"
calibration = "cam1.json"
pairs = ["a1"]
yaw_deg = -45.0
axes = ["x", "y", "z"]
endpoint = "tcp://127.0.0.1:{p1}"

[[camera]]
id = "cam2"
source = "file:cam2.avi"
calibration = "cam2.json"
pairs = ["a2"]
yaw_deg = 45.0
axes = ["x", "y", "z"]
endpoint = "tcp://127.0.0.1:{p2}"
"""


@pytest.fixture
def setup(tmp_path):
    ports = {"p1": free_port(), "p2": free_port(), "hub": free_port()}
    path = tmp_path / "site.toml"
    path.write_text(SITE.format(**ports))
    site = parse_site(path, check_files=False)
    ctx = zmq.Context.instance()
    pubs = {}
    for cam, key in (("cam1", "p1"), ("cam2", "p2")):
        s = ctx.socket(zmq.XPUB)  # a PUB that hears subscriptions: start() waits for the hub's
        s.setsockopt(zmq.XPUB_VERBOSE, 1)  # every one, a hub started again's as well
        s.setsockopt(zmq.LINGER, 0)
        s.bind(f"tcp://127.0.0.1:{ports[key]}")
        pubs[cam] = s
    yield site, tmp_path / "store.sqlite", pubs, f"tcp://127.0.0.1:{ports['hub']}"
    for s in pubs.values():
        s.close(0)


STARTED: list[subprocess.Popen] = []


@pytest.fixture(autouse=True)
def no_hub_outlives_its_test():
    yield
    while STARTED:
        p = STARTED.pop()
        if p.poll() is None:
            p.kill()
            p.wait(5)


START_S = 60.0  # a hub's start on a loaded box: imports, the store, its links


def start(site, store, publish, *extra: str, pubs=None) -> subprocess.Popen:
    """`topside hub` as its own process, as systemd runs it (killed after the test if it is
    still running, whatever happened), once it is up: with the test's publishers (XPUB, as
    setup makes them), once its subscription reached each; else once it publishes its session.
    (A fixed 1.5 s was not always enough on a loaded box: the first heartbeats went unheard.)"""
    for s in (pubs or {}).values():  # what an earlier hub subscribed is not this one's
        while s.poll(0):
            s.recv()
    args = ["hub", "--site", str(site.path), "--db", str(store), "--publish", publish, *extra]
    hub = subprocess.Popen([*TOPSIDE, *args], stderr=subprocess.PIPE, text=True)
    STARTED.append(hub)
    deadline = time.monotonic() + START_S
    waiting = dict(pubs or {})
    session = None if pubs else subscriber(publish, b"session.")
    try:
        while waiting or session is not None:
            assert hub.poll() is None, hub.stderr.read()
            assert time.monotonic() < deadline, f"hub not up in {START_S:.0f} s: {list(waiting)}"
            for cam, s in list(waiting.items()):
                if s.poll(100) and s.recv().startswith(b"\x01health."):
                    del waiting[cam]
            if session is not None and session.poll(100):
                session.recv_multipart()
                session.close(0)
                session = None
    finally:
        if session is not None:
            session.close(0)
    return hub


def stop(hub: subprocess.Popen) -> None:
    hub.send_signal(signal.SIGTERM)
    assert hub.wait(10) == 0, hub.stderr.read()


def subscriber(publish: str, prefix: bytes) -> zmq.Socket:
    s = zmq.Context.instance().socket(zmq.SUB)
    s.setsockopt(zmq.LINGER, 0)
    s.setsockopt(zmq.RCVTIMEO, 3000)
    s.connect(publish)
    s.setsockopt(zmq.SUBSCRIBE, prefix)
    return s


def session_when(publish: str, test) -> dict:
    """The first of the hub's session messages (once a second) that passes test: its figures
    once it has caught up, however loaded the box (a fixed wait read them sometimes too early)."""
    session = subscriber(publish, b"session.")
    try:
        body = until_session(session, test, START_S)
    finally:
        session.close(0)
    assert body is not None, f"no session message passed the test in {START_S:.0f} s"
    return body


def settled():
    """A session test: two messages in a row with the same count of messages received."""
    seen = []

    def test(body: dict) -> bool:
        seen.append(body["received"])
        return len(seen) >= 2 and seen[-1] == seen[-2]

    return test


def meas(cam: str, seq: int, t_s: float, offset) -> list[bytes]:
    yaw = -45.0 if cam == "cam1" else 45.0
    a = np.radians(yaw)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    cov = R @ np.diag([1e-6, 1e-4, 1e-6]) @ R.T
    pair = {
        "pair": "a1" if cam == "cam1" else "a2",
        "cone": "A",
        "offset_m": list(offset),
        "cov_m2": cov.reshape(9),
        "local_m": [0.0, 0.0, 0.0],
        "jacket_px": 90.0,
        "topside_px": 91.0,
        "reproj_px": 0.1,
        "solution": "J:clear",
        "method": "joint",
    }
    body = {"camera": cam, "seq": seq, "frame": seq, "t_s": t_s, "pairs": [pair]}
    return protocol.encode("meas", cam, body)


def beat(cam: str, seq: int, t_s: float) -> list[bytes]:
    """A worker's heartbeat: the hub waits for a camera only while it is known to be live."""
    body = {"camera": cam, "seq": seq, "t_s": t_s, "state": "live", "fps": 30.0}
    return protocol.encode("health", cam, body)


def rows(store, table: str) -> list[dict]:
    return list(sqlite_utils.Database(store)[table].rows)


def test_measurements_are_tracked_recorded_and_garbage_survived(setup):
    site, store, pubs, publish = setup
    hub = start(site, store, publish, pubs=pubs)
    t0 = time.time()
    for k in range(30):
        t = t0 + k / 30
        for cam in ("cam1", "cam2"):
            pubs[cam].send_multipart(meas(cam, k, t, (0.1, -0.2, 1.5)))
        pubs["cam1"].send_multipart([b"meas.cam1", b"\xc1 not msgpack"])
        time.sleep(1 / 60)
    pubs["cam2"].send_multipart([b"meas.cam2", msgpack.packb({"v": 7})])
    body = session_when(publish, lambda b: b["decode_errors"] >= 31)
    assert body["decode_errors"] == 31 and "schema version 7" in body["last_error"]
    deadline = time.monotonic() + START_S  # the last epochs close after the hub's latency
    while len(rows(store, "cone_offsets")) < 30 and time.monotonic() < deadline:
        time.sleep(0.2)
    stop(hub)
    pairs = rows(store, "pair_measurements")
    assert len(pairs) == 60
    assert {p["camera"] for p in pairs} == {"cam1", "cam2"}
    cones = rows(store, "cone_offsets")
    assert len(cones) >= 30 and {c["cone"] for c in cones} == {"A"}
    assert all(c["quality"] in ("fused", "single") for c in cones)
    assert sum(c["quality"] == "fused" for c in cones) >= 25
    last = cones[-1]
    assert (last["dx_m"], last["dy_m"], last["dz_m"]) == pytest.approx((0.1, -0.2, 1.5), abs=1e-3)
    events = rows(store, "events")
    bad = [e for e in events if e["kind"] == "bad-message"]
    assert bad and ("not msgpack" in bad[0]["text"])
    assert events[-1]["text"] == "hub stopped: session ended"  # SIGTERM ends the session
    assert sqlite_utils.Database(store).execute("pragma integrity_check").fetchone()[0] == "ok"


def test_fuzzed_messages_and_an_oversized_one_leave_the_hub_recording(setup):
    """Through real sockets: messages of every damage tests/test_protocol.py fuzzes the decoder
    with (of these, the ids and heartbeat fields made the hub process die before the decoder
    checked them), and one beyond ZMQ_MAXMSGSIZE, which ZeroMQ drops with its connection and,
    a protocol error, never connects again: that camera was gone until the hub restarted; now
    the hub connects it anew. Every good measurement sent beside the garbage is recorded."""
    from hypothesis import HealthCheck, given, settings

    from tests.test_protocol import multipart

    site, store, pubs, publish = setup
    hub = start(site, store, publish, pubs=pubs)
    garbage: list[list[bytes]] = []

    @settings(max_examples=150, deadline=None, database=None, derandomize=True,
              suppress_health_check=list(HealthCheck))  # fmt: skip
    @given(frames=multipart())
    def collect(frames):
        if frames:  # ZeroMQ sends no message of no frames
            garbage.append([frames[0].replace(b"cam1", b"cam2", 1), *frames[1:]])

    collect()
    garbage += [  # what made the hub process die before the decoder checked these fields
        [b"meas.cam2", msgpack.packb({"v": 1, "camera": "cam2", "seq": 1, "frame": 1,
                                      "t_s": 1.0, "pairs": [], "unknown_ids": ["x"]})],
        [b"health.cam2", msgpack.packb({"v": 1, "camera": "cam2", "seq": 1, "t_s": 1.0,
                                        "state": "live", "fps": 1.0, "markers_seen": [[1]]})],
    ]  # fmt: skip
    t0 = time.time()
    for k, frames in enumerate(garbage):
        pubs["cam1"].send_multipart(meas("cam1", k, t0 + k / 100, (0.1, -0.2, 1.5)))
        pubs["cam2"].send_multipart(frames)
        time.sleep(0.002)
    big = [b"snap.cam2", b"\x00" * (protocol.MAX_MESSAGE_BYTES + 4096)]
    pubs["cam2"].send_multipart(big)  # the hub's socket drops it and the connection
    n = len(garbage)
    for k in range(n, n + 300):  # cam2's link is back within these 3 s
        pubs["cam1"].send_multipart(meas("cam1", k, t0 + k / 100, (0.1, -0.2, 1.5)))
        pubs["cam2"].send_multipart(meas("cam2", k, t0 + k / 100, (0.1, -0.2, 1.5)))
        time.sleep(0.01)
    body = session_when(publish, settled())  # the hub has taken all it was sent
    assert hub.poll() is None, hub.stderr.read()
    stop(hub)
    pairs = rows(store, "pair_measurements")
    cam1 = {p["seq"] for p in pairs if p["camera"] == "cam1"}
    assert cam1 == set(range(n + 300))  # not one lost beside the garbage
    cam2 = sorted(p["seq"] for p in pairs if p["camera"] == "cam2" and p["seq"] >= n)
    assert cam2 and cam2[-1] == n + 299  # recording cam2 again after the oversized message
    refused = 0  # of those the hub subscribes to
    for frames in garbage:
        try:
            protocol.decode(frames)
        except protocol.ProtocolError:
            refused += frames[0].startswith((b"meas.", b"health.", b"snap."))
    assert body["decode_errors"] >= refused > n / 3  # each counted, none fatal
    assert body["tracking_errors"] == 0 and body["received"] >= 2 * n
    assert body["relinks"] >= 1


def test_a_late_console_gets_the_current_state_at_once_and_the_session_resumes(setup):
    site, store, pubs, publish = setup
    hub = start(site, store, publish, pubs=pubs)
    t0 = time.time()
    for k in range(10):
        for cam in ("cam1", "cam2"):
            pubs[cam].send_multipart(meas(cam, k, t0 + k / 30, (0.3, 0.0, 2.0)))
        time.sleep(1 / 30)
    time.sleep(0.3)
    console = subscriber(publish, b"cone.")
    msg = protocol.decode(console.recv_multipart())  # nothing new was sent: the cached value
    assert (msg.kind, msg.name) == ("cone", "A")
    assert msg.body["offset_m"] == pytest.approx([0.3, 0.0, 2.0], abs=1e-3)
    assert msg.body["quality"] == "fused" and msg.body["clearance_m"] == pytest.approx(
        1.0, abs=1e-3
    )
    console.close(0)
    hub.kill()  # kill -9: the session stays open (SIGTERM would end it)
    hub.wait(10)
    (first,) = rows(store, "sessions")
    assert first["ended_s"] is None

    again = start(site, store, publish, pubs=pubs)
    stop(again)
    assert [s["id"] for s in rows(store, "sessions")] == [first["id"]]  # resumed
    texts = [e["text"] for e in rows(store, "events")]
    assert texts.count("hub started a new session") == 1
    assert texts.count("hub resumed the session") == 1
    fresh = Hub(site, store, publish=publish, new_session=True)
    assert fresh.session_id != first["id"] and not fresh.resumed
    fresh.close()


def cone_states(console: zmq.Socket, n: int) -> list[dict]:
    """The next n cone states at a console (other messages passed over); fails if they do not
    come."""
    out = []
    while len(out) < n:
        try:
            msg = protocol.decode(console.recv_multipart())
        except zmq.Again:
            pytest.fail(f"{len(out)} of {n} cone states came: {[b['t_s'] for b in out]}")
        if msg.kind == "cone":
            out.append(msg.body)
    return out


def test_an_epoch_closes_once_every_live_camera_is_past_it_and_waits_for_one_behind(setup):
    """The hub's deadline is a minute here, so every state that comes was closed early: when
    each camera had delivered its frame of the epoch and a later one. A camera that is live but
    behind is waited for (its frames join their epochs, none is late); one that went silent is
    not, once it is lost (no heartbeat for CAMERA_LOST_S): the epochs close without it."""
    site, store, pubs, publish = setup
    hub = start(site, store, publish, "--latency-ms", "60000", pubs=pubs)
    console = subscriber(publish, b"cone.")
    console.setsockopt(zmq.SUBSCRIBE, b"health.")
    for cam in pubs:  # as a worker does, a heartbeat before the first frame
        pubs[cam].send_multipart(beat(cam, 0, time.time()))
    heard = {protocol.decode(console.recv_multipart()).name for _ in pubs}
    assert heard == set(pubs)  # the hub knows both are live; the console is subscribed
    t0 = time.time()
    t = [t0 + k / 30 for k in range(200)]
    sent = 0

    def send(cam: str, k: int) -> None:
        nonlocal sent
        pubs[cam].send_multipart(beat(cam, k + 1, time.time()))
        lag = 0.005 if cam == "cam2" else 0.0
        pubs[cam].send_multipart(meas(cam, k, t[k] + lag, (0.1, -0.2, 1.5)))
        sent += 1

    # Both cameras on time: epoch k closes when both have sent frame k + 1.
    for k in range(6):
        send("cam1", k)
        send("cam2", k)
        time.sleep(1 / 30)
    on_time = cone_states(console, 5)
    assert [b["t_s"] for b in on_time] == [t[k] + 0.005 for k in range(5)]
    assert all(b["cameras"] == ["cam1", "cam2"] for b in on_time)

    # cam2 falls 100 ms behind, still live: its frames 6 to 11 come with cam1's 9 to 14.
    for k in range(6, 15):
        send("cam1", k)
        if k >= 9:
            send("cam2", k - 3)
        time.sleep(1 / 30)
    behind = cone_states(console, 7)  # epochs 5 to 11
    assert [b["t_s"] for b in behind] == [t[k] + 0.005 for k in range(5, 12)]
    assert all(b["cameras"] == ["cam1", "cam2"] for b in behind)

    # cam2 goes silent: cam1's epochs wait until it is lost, then close on their own.
    for k in range(15, 15 + round(30 * (CAMERA_LOST_S + 0.5))):
        send("cam1", k)
        time.sleep(1 / 30)
    alone = cone_states(console, 3)  # epochs 12 to 14 had cam2's last frames before them
    assert [b["t_s"] for b in alone] == [t[k] for k in range(12, 15)]
    assert all(b["cameras"] == ["cam1"] for b in alone)
    console.close(0)
    stop(hub)
    assert len(rows(store, "pair_measurements")) == sent
    assert not [e for e in rows(store, "events") if e["kind"] == "late"]


# ---------------------------------------------------------------- in process, a simulated clock


@pytest.fixture
def hub_here(tmp_path):
    """A Hub in this process, fed with handle() and tick() on a clock the test sets."""
    ports = {"p1": free_port(), "p2": free_port(), "hub": free_port()}
    path = tmp_path / "site.toml"
    path.write_text(SITE.format(**ports))
    site = parse_site(path, check_files=False)
    hub = Hub(site, tmp_path / "store.sqlite", publish=f"tcp://127.0.0.1:{ports['hub']}")
    yield hub
    hub.close()


def feed(hub, messages, until_s, tick_s=0.01):
    """messages: (arrival time, frames). Ticks every tick_s like the hub's loop; the states,
    each with the hub's time when it was tracked."""
    messages = sorted(messages, key=lambda m: m[0])
    now, i, states = messages[0][0], 0, []
    while now < until_s:
        while i < len(messages) and messages[i][0] <= now:
            hub.handle(messages[i][1], messages[i][0])
            i += 1
        states += [(now, s) for s in hub.tick(now)]
        now += tick_s
    return states


def two_cameras(t0: float, n: int, bias_m: float = 0.0, cam2_delay_s: float = 0.005, n2=None):
    """cam1's n frames at 30 fps; cam2 captures 15 ms after it (n2 frames, default n); each
    frame arrives 5 ms after capture (cam2's after cam2_delay_s)."""
    msgs = []
    for k in range(n):
        t1, t2 = t0 + k / 30, t0 + k / 30 + 0.015
        msgs.append((t1 + 0.005, meas("cam1", k, t1, [0.1, 0.2, 1.0])))
        if k < (n if n2 is None else n2):
            msgs.append((t2 + cam2_delay_s, meas("cam2", k, t2, [0.1, 0.2, 1.0 + bias_m])))
    return msgs


def heartbeats(t0: float, until_s: float) -> list:
    n = int((until_s - t0) / 0.5) + 1
    return [
        (t0 + j * 0.5, beat(cam, j, t0 + j * 0.5)) for j in range(n) for cam in ("cam1", "cam2")
    ]


@pytest.mark.parametrize("live", [False, True])
@pytest.mark.parametrize("bias_m, quality", [(0.0, "fused"), (0.2, "disputed")])
def test_cameras_that_do_not_capture_together_are_checked_against_each_other(
    hub_here, bias_m, quality, live
):
    """cam2 captures 15 ms after cam1. The hub tracked each camera's frame as soon as it was
    ready, so every epoch held one camera and a camera 0.2 m off was never compared with the
    other (the filter followed whichever came first, called fused). The newest epoch waits
    until its window has passed; with heartbeats (the cameras are known to be live) until both
    cameras are past it."""
    t0 = 1000.0
    msgs = two_cameras(t0, 60, bias_m) + (heartbeats(t0, t0 + 2.5) if live else [])
    states = [s for _, s in feed(hub_here, msgs, t0 + 2.5) if s.cone == "A"]
    assert len(states) == 60 and hub_here.stats.late == 0
    assert all(s.cameras == ("cam1", "cam2") for s in states)
    assert all(s.quality == quality for s in states[5:]), {s.quality for s in states}


@pytest.mark.parametrize("live", [False, True])
def test_an_epoch_of_live_cameras_closes_when_both_are_past_it_not_at_the_deadline(hub_here, live):
    """Epoch k is cam1's frame k and cam2's 15 ms later. With heartbeats it closes when cam1's
    frame k + 1 arrives, 23 ms after cam2's capture (plus a tick); without, at the deadline:
    its window (1/30 s) and the latency (50 ms) past cam1's capture, 68 ms after cam2's."""
    t0 = 1000.0
    msgs = two_cameras(t0, 60) + (heartbeats(t0, t0 + 2.5) if live else [])
    tracked = [(now, s) for now, s in feed(hub_here, msgs, t0 + 2.5) if s.cone == "A"]
    assert len(tracked) == 60
    waited_s = [now - s.t_s for now, s in tracked[:-1]]  # the last: no frame k + 1 comes
    if live:
        assert max(waited_s) < 0.0233 + 0.0101
    else:
        assert min(waited_s) > 0.0683 - 1e-9


def test_a_live_camera_later_than_the_latency_is_not_waited_for(hub_here):
    """cam2's frames arrive 200 ms after capture, its heartbeats on time: cam1's epochs are
    tracked at the deadline without it, and cam2's frames are recorded, counted late, said.
    (cam2 stops first: its last frames would come after all of cam1's.)"""
    t0 = 1000.0
    msgs = two_cameras(t0, 60, cam2_delay_s=0.2, n2=50) + heartbeats(t0, t0 + 2.5)
    states = [s for _, s in feed(hub_here, msgs, t0 + 2.5) if s.cone == "A"]
    assert len(states) == 60 and all(s.cameras == ("cam1",) for s in states)
    assert hub_here.stats.late == 50
    hub_here.recorder.flush()
    (late,) = [e for e in hub_here.db["events"].rows if e["kind"] == "late"]
    assert "cam2" in late["text"] and "later than the 50 ms the hub waits" in late["text"]


def frames(*cam_t: tuple[str, float]) -> list:
    return [SimpleNamespace(camera=c, t_s=t) for c, t in cam_t]


def test_a_camera_faster_than_the_window_could_split_an_epoch_so_it_is_waited_for():
    """camA at 60 fps, camB at 0.030 s: the epoch {A 0.000, B 0.030} is final only once A has
    delivered a frame at or past 0.030; A's frame at 0.0167 splits it instead (a camera's
    second frame starts the next epoch), and then B's 0.030 cannot join the first any more."""
    w = 1 / 30
    before = list(epochs(frames(("camA", 0.0), ("camB", 0.030)), w))
    assert len(before) == 1
    assert closed_epochs(before, w, -1.0, {"camA": 0.0, "camB": 0.030}) == 0
    after = list(epochs(frames(("camA", 0.0), ("camB", 0.030), ("camA", 0.0167)), w))
    assert [len(g) for g in after] == [1, 2]
    assert closed_epochs(after, w, -1.0, {"camA": 0.0167, "camB": 0.030}) == 1
    assert closed_epochs(after, w, -1.0, {"camA": 0.031, "camB": 0.030}) == 2
    # A camera delivering but not known to be live counts only at the deadline.
    live = {"camA": 0.031, "camB": 0.030, "camC": -np.inf}
    assert closed_epochs(after, w, -1.0, live) == 0
    assert closed_epochs(after, w, 0.0167 + w, live) == 2


def test_a_worker_speaking_for_another_camera_or_from_the_future_is_refused(hub_here):
    t0 = 1000.0
    wrong = meas("cam1", 0, t0, [0.0, 0.0, 1.0])
    wrong[0] = b"meas.cam2"  # cam1's body under cam2's topic
    future = meas("cam1", 1, t0 + 3600.0, [0.0, 0.0, 1.0])
    hub_here.handle(wrong, t0)
    hub_here.handle(future, t0)
    assert hub_here.stats.decode_errors == 2 and hub_here.buffer == []


def ask(hub, body):
    """The console's request (console.tui.client.request), answered by the hub's loop step."""
    out = {}
    th = threading.Thread(target=lambda: out.update(r=request(hub.control_endpoint, body)))
    th.start()
    deadline = time.monotonic() + 3
    while th.is_alive() and time.monotonic() < deadline:
        if hub.control.poll(50):
            hub._control()
    th.join(1)
    return out["r"]


def test_alarms_raised_acknowledged_over_the_control_socket_and_garbage_refused(hub_here):
    """A camera whose heartbeats stop raises camera-lost; a console acknowledges it over the
    control socket; the transitions land in alarm_log with the operator; garbage gets a reply
    that says so, and the hub carries on."""

    hub = hub_here
    t0 = time.time()
    beat = {"camera": "cam1", "seq": 0, "t_s": t0, "state": "live", "fps": 30.0}
    hub.handle(protocol.encode("health", "cam1", beat), t0)
    hub.tick(t0 + 0.3)
    hub.tick(t0 + 3.0)  # no heartbeat for 3 s: lost
    hub.tick(t0 + 3.3)
    assert hub.alarms.alarms["camera-lost.cam1"].priority == 1

    reply = ask(hub, {"op": "ack", "alarm": "camera-lost.cam1", "operator": "anna@bridge"})
    assert reply == {"v": 1, "ok": True, "text": "acknowledged 1 alarm"}
    assert (
        ask(hub, {"op": "explode"})["text"]
        == "unknown op 'explode' (ack, shelve, on_station, off_station)"
    )
    assert ask(hub, {"op": "shelve", "alarm": "camera-lost.cam1"}) == {
        "v": 1, "ok": False, "text": "shelve needs seconds",
    }  # fmt: skip
    raw = zmq.Context.instance().socket(zmq.REQ)
    raw.setsockopt(zmq.LINGER, 0)
    raw.connect(hub.control_endpoint)
    raw.send(b"\xc1 not msgpack")
    assert hub.control.poll(2000)
    hub._control()
    assert raw.poll(2000)
    assert msgpack.unpackb(raw.recv())["ok"] is False
    raw.close(0)
    hub.recorder.flush()
    log = list(hub.db["alarm_log"].rows_where("alarm = ?", ["camera-lost.cam1"]))
    me = f"{getpass.getuser()}@{socket.gethostname()}"  # who runs the console, not its word
    assert [(r["what"], r["operator"]) for r in log] == [
        ("raised", None), ("acknowledged", me),
    ]  # fmt: skip


def test_a_stream_that_fails_and_comes_back_is_an_event_each_way(hub_here):
    """The worker stays up while its source is lost: its heartbeats say so, and the hub records
    the outage as events (with the worker's error), so the gap in the camera's rows is told."""
    hub, t0 = hub_here, time.time()
    states = ["opening", "live", "live", "reconnecting", "reconnecting", "live", "live"]
    error = "rtsp://cam1: the stream broke off"
    for k, state in enumerate(states):
        body = {"camera": "cam1", "seq": k, "t_s": t0 + k / 2, "state": state, "fps": 30.0,
                "last_error": error if state != "live" else None}  # fmt: skip
        hub.handle(protocol.encode("health", "cam1", body), t0 + k / 2)
    hub.recorder.flush()
    said = [e for e in hub.db["events"].rows if e["kind"] == "camera"]
    assert [e["text"] for e in said] == [
        "camera cam1: stream reconnecting: rtsp://cam1: the stream broke off",
        "camera cam1: stream live again",
    ]
    assert [e["t_s"] - t0 for e in said] == pytest.approx([1.5, 2.5])


def small_meas(cam: str, seq: int, t_s: float, offset, px: float) -> list[bytes]:
    """meas() with markers of px on a side and a depth sigma of 0.3 m."""
    frames = meas(cam, seq, t_s, offset)
    body = protocol.decode(frames).body
    p = body["pairs"][0]
    p["jacket_px"] = p["topside_px"] = px
    p["cov_m2"] = list(np.diag([1e-4, 0.09, 1e-4]).reshape(9))
    return protocol.encode("meas", cam, body)


@pytest.mark.parametrize("ahead_m, raised", [(20.0, False), (1.0, True)])
def test_marker_small_is_for_the_set_down_not_the_approach(hub_here, ahead_m, raised):
    """Markers too small for the 150 mm tolerance: an alarm within 5 m of the bucket (where
    the tolerance applies), none 20 m out in the approach (c1-p1, c2-p1 at 640x360)."""
    t0 = time.time()
    msgs = [
        (t0 + k / 30 + 0.005, small_meas(cam, k, t0 + k / 30, [0.0, -ahead_m, 1.5], 30.0))
        for k in range(90)
        for cam in ("cam1", "cam2")
    ]
    feed(hub_here, msgs + heartbeats(t0, t0 + 3.0), t0 + 3.0)
    small = [a for a in hub_here.alarms.alarms if a.startswith("marker-small.")]
    assert bool(small) == raised, small
