"""Faults survived, with real processes: a hub process recording simulated worker processes
(sim://, two cameras at 10 fps) over ZeroMQ on 127.0.0.1 into a SQLite file on a tmpfs, as
bench/faults.py runs them (its Session, LinkProxy and Witness: a subscriber beside the hub that
sees every measurement the workers send). Each fault: nothing committed before it is lost, the
session goes on (the same one), integrity_check passes, and the fault shows in the data. The
whole matrix, with the times: bench/faults.py."""

import itertools
import json
import sqlite3
import subprocess
import time

import pytest
import zmq

from bench.faults import (
    Session,
    committed,
    committed_lost,
    first_fresh_row,
    integrity,
    mount_tmpfs,
    read_store,
    store_written_again,
)
from worker import protocol
from worker.protocol import CAMERA_LOST_S

SCENARIO = "c2-p8"
FPS = 10.0
CAMERAS = ("stern-a", "drone-a")  # drone-a's link runs through the proxy
BUSY_TIMEOUT_S = 5.0  # db/store.py open_store


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """The session every test here injects its fault into (and removes it). The store is on
    a tmpfs of its own, so the disk can be filled; where none can be mounted the store is on
    the plain disk and the disk-full test fails saying why."""
    folder = tmp_path_factory.mktemp("faults")
    store_dir = folder / "store"
    store_dir.mkdir()
    why = mount_tmpfs(store_dir, "16m")
    s = Session(store_dir, folder, SCENARIO, FPS, model="half", cameras=CAMERAS)
    s.mount_problem = why
    try:
        started = s.wait_for(lambda: all(camera_rows(s, c) for c in CAMERAS), 60)
        assert started, f"the session did not start recording: see the logs in {folder}"
        yield s
    finally:
        s.close()
        if why is None:
            subprocess.run(["umount", "-l", str(store_dir)], check=False)


def camera_rows(s: Session, cam: str, after_s: float = 0.0) -> list:
    return s.camera_rows(cam, after_s, by="t_s")


def recording(s: Session) -> float:
    """Waits until every camera has a row captured from now on; the time it began waiting."""
    t = time.time()
    assert s.wait_for(lambda: all(camera_rows(s, c, t) for c in CAMERAS), 30), "not recording"
    return t


def events_since(s: Session, t_s: float) -> list[tuple]:
    sql = "select t_s, kind, source, text, data from events where t_s >= ? order by t_s"
    return read_store(s.store, sql, [t_s])


def sent_between(s: Session, t0: float, t1: float, cam: str | None = None) -> set:
    return {k for k in list(s.witness.rows) if t0 <= k[1] <= t1 and cam in (None, k[0])}


def stored(s: Session) -> set:
    return set(read_store(s.store, "select camera, t_s, pair from pair_measurements"))


def test_a_hub_killed_mid_session_resumes_it_and_records_what_it_missed_late(live):
    s = live
    recording(s)
    (session,) = [r[0] for r in read_store(s.store, "select id from sessions")]
    before = committed(s.store)
    t0 = time.time()
    s.kill("hub")  # kill -9, whatever it had in memory
    time.sleep(1.0)  # systemd's RestartSec
    t1 = time.time()
    s.start_hub()
    assert first_fresh_row(s, None, t1) is not None, "the restarted hub records nothing"
    assert committed_lost(s.store, before) == 0
    assert [r[0] for r in read_store(s.store, "select id from sessions")] == [session]
    assert integrity(s.store) == "ok"
    hub = [e for e in events_since(s, t0) if e[1] == "hub"]
    texts = [e[3] for e in hub]
    assert "hub resumed the session" in texts, texts
    (unclean,) = [e for e in hub if e[3].startswith("hub had stopped without saying so")]
    gap_s = json.loads(unclean[4])["gap_s"]
    assert gap_s >= t1 - t0 and json.loads(unclean[4])["clean_stop"] is False
    deadline = time.monotonic() + 60  # what the workers measured while no hub ran comes late
    for cam in CAMERAS:
        while True:
            rows = read_store(
                s.store,
                "select count(*), coalesce(min(late), 1), count(distinct pair || '/' || seq) "
                "from pair_measurements where camera = ? and t_s > ? and t_s < ?",
                [cam, t0 + 0.2, t1 - 0.2],
            )  # fmt: skip
            n, all_late, distinct = rows[0]
            if n > 0 or time.monotonic() > deadline:
                break
            time.sleep(0.2)
        assert n > 0, f"{cam}: nothing recorded of the outage: the catch-up did not come"
        assert all_late == 1, f"{cam}: rows of the outage recorded as live"
        assert distinct == n, f"{cam}: a pair's measurement recorded twice"


def test_a_link_cut_and_restored_loses_nothing_and_shows_the_camera_lost_and_back(live):
    """The link passes nothing for longer than the hub waits for a heartbeat: the camera is
    reported lost; TCP keeps what was sent meanwhile and delivers it once the link is back,
    so every measurement lands (late: recorded, not tracked), and the camera is back."""
    s = live
    recording(s)
    before = committed(s.store)
    t0 = time.time()
    s.proxy.cut()
    time.sleep(CAMERA_LOST_S + 1.5)
    t1 = time.time()
    s.proxy.restore()
    assert first_fresh_row(s, s.PROXIED, t1) is not None, "the camera did not come back"
    deadline, texts = time.monotonic() + 30.0, []
    while time.monotonic() < deadline and f"camera {s.PROXIED} is back" not in texts:
        time.sleep(0.2)  # the events as the hub writes them (a fixed 1 s before)
        texts = [e[3] for e in events_since(s, t0) if e[2] == s.PROXIED]
    lost = next(i for i, t in enumerate(texts) if "no heartbeat" in t)
    assert f"camera {s.PROXIED} is back" in texts[lost:], texts
    during = sent_between(s, t0 + 0.5, t1 - 0.5, s.PROXIED)
    assert during, "the worker sent nothing while the link was cut"
    while time.monotonic() < deadline and stored(s) < during:  # written as they come
        time.sleep(0.2)
    assert during <= stored(s)
    arrived = read_store(
        s.store, "select min(received_s) from pair_measurements where camera = ? and t_s > ?",
        [s.PROXIED, t0 + 0.5],
    )[0][0]  # fmt: skip
    assert arrived >= t1  # they came when the link was back, not before
    assert committed_lost(s.store, before) == 0
    assert integrity(s.store) == "ok"


def test_a_store_locked_by_a_writer_past_the_busy_timeout_keeps_the_hub_live(live):
    """Another connection holds the write lock (BEGIN IMMEDIATE) for longer than the hub's
    busy timeout. The hub writing in its own loop waited out that timeout on every try, so its
    consoles heard nothing for seconds at a time; now the rows wait in memory, the consoles
    go on, the failure and the recovery are events, and every row lands once it is free."""
    s = live
    recording(s)
    before = committed(s.store)
    console = zmq.Context.instance().socket(zmq.SUB)
    console.setsockopt(zmq.LINGER, 0)
    console.connect(s.publish)
    for prefix in (b"cone.", b"session."):
        console.setsockopt(zmq.SUBSCRIBE, prefix)
    time.sleep(0.5)
    while console.poll(0):
        console.recv_multipart()  # the cached last values
    lock = sqlite3.connect(s.store, isolation_level=None)
    lock.execute("begin immediate")
    t0 = time.time()
    cones, sessions = [], []
    while time.time() - t0 < BUSY_TIMEOUT_S + 2.0:
        if console.poll(100):
            msg = protocol.decode(console.recv_multipart())
            (cones if msg.kind == "cone" else sessions).append((time.time(), msg.body))
    lock.execute("rollback")
    lock.close()
    t1 = time.time()
    console.close(0)
    times = [t0] + [t for t, _ in cones] + [t1]
    silent_s = max(b - a for a, b in itertools.pairwise(times))
    assert silent_s < BUSY_TIMEOUT_S / 2, f"no cone state for {silent_s:.1f} s"
    assert store_written_again(s, t1) is not None, "the held rows were never written"
    held = [b for t, b in sessions if t > t0 + 1.0]
    assert held and all(b["rows_pending"] > 0 and b["rows_dropped"] == 0 for b in held)
    assert "database is locked" in (held[-1]["last_error"] or "")
    time.sleep(0.5)
    assert sent_between(s, t0, t1) <= stored(s)  # nothing dropped, nothing lost
    texts = [e[3] for e in events_since(s, t0) if e[1] == "store"]
    assert texts[0] == "store write failed: database is locked: rows kept in memory", texts
    assert texts[1].startswith("store written again after")
    raised = read_store(
        s.store, "select alarm from alarm_log where what = 'raised' and t_s >= ?", [t0]
    )
    assert ("store-write",) in raised
    assert committed_lost(s.store, before) == 0
    assert integrity(s.store) == "ok"


def session_bodies(s: Session) -> zmq.Socket:
    sub = zmq.Context.instance().socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.connect(s.publish)
    sub.setsockopt(zmq.SUBSCRIBE, b"session.")
    return sub


def until_session(sub: zmq.Socket, test, timeout_s: float) -> dict | None:
    """The first session message from the hub for which test(body) holds, or None."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if sub.poll(100):
            body = protocol.decode(sub.recv_multipart()).body
            if test(body):
                return body
    return None


def test_a_full_disk_holds_rows_in_memory_until_space_is_freed(live):
    """The tmpfs under the store filled to its last byte: the hub's writes fail (once the
    WAL it reuses must grow), the rows wait in memory, the hub goes on; with space again they
    are all written, and the failure and the recovery are events."""
    s = live
    if s.mount_problem is not None:
        pytest.fail(
            f"this test fills a tmpfs under the store and could not make one: {s.mount_problem}"
            " (mount -t tmpfs needs root)"
        )
    recording(s)
    before = committed(s.store)
    sub = session_bodies(s)
    filler = s.store.parent / "filler"
    t0 = time.time()
    with open(filler, "wb", buffering=0) as fh:
        try:
            while True:
                fh.write(b"\0" * 4096)
        except OSError as exc:
            assert exc.errno == 28, exc  # ENOSPC
    full = until_session(sub, lambda b: "disk is full" in (b["last_error"] or ""), 30.0)
    assert full is not None, "the disk is full but the hub reports no failed write"
    time.sleep(2.0)
    t1 = time.time()
    filler.unlink()
    held = until_session(sub, lambda b: b["t_s"] > t1, 5.0)
    sub.close(0)
    assert s.hub_alive() and held is not None
    assert full["rows_pending"] > 0 and held["rows_dropped"] == 0
    assert store_written_again(s, t1) is not None, "the held rows were never written"
    texts = [e[3] for e in events_since(s, t0) if e[1] == "store"]
    assert texts[0] == "store write failed: database or disk is full: rows kept in memory", texts
    assert texts[1].startswith("store written again after")
    time.sleep(0.5)
    assert sent_between(s, t0, t1) <= stored(s)  # nothing dropped, nothing lost
    assert committed_lost(s.store, before) == 0
    assert integrity(s.store) == "ok"
