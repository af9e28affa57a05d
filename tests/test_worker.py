"""The worker process (worker/run.py): real processes, real ZeroMQ sockets on 127.0.0.1 and a
rendered bundle's real video files; also its pure parts, the health bookkeeping and sd_notify."""

import dataclasses
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import cv2
import numpy as np
import pytest
import zmq

from console.analysis.replay import _replay_pairs
from console.cli.demo import free_port
from db.sitefile import parse_site, site_to_toml
from worker.health import Health, one_line, source_state
from worker.notify import Notifier, watchdog_interval_s
from worker.protocol import SCHEMA_VERSION, Message, decode
from worker.run import FrameSlot
from worker.sim.bundle import render_bundle
from worker.sources import Frame

CAMERA = "drone-a"
ROOT = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------- helpers


@pytest.fixture(scope="module")
def bundle(tmp_path_factory) -> Path:
    return render_bundle(
        "c2-p5", tmp_path_factory.mktemp("w") / "b", camera="thesis", duration_s=0.5
    )


def worker_site(bundle: Path, folder: Path, source: str | None = None) -> tuple[Path, str]:
    """The bundle's site with absolute paths, CAMERA's source replaced and a free endpoint."""
    site = parse_site(bundle / "site.toml")
    endpoint = f"tcp://127.0.0.1:{free_port()}"
    cameras = []
    for cam in site.cameras:
        calib = str(cam.calibration_path(site))
        src = f"file:{bundle / 'videos' / (cam.id + '.avi')}"
        if cam.id == CAMERA:
            cameras.append(
                dataclasses.replace(cam, source=source or src, calibration=calib, endpoint=endpoint)
            )
        else:
            cameras.append(dataclasses.replace(cam, source=src, calibration=calib))
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "site.toml"
    path.write_text(site_to_toml(dataclasses.replace(site, cameras=tuple(cameras), path=path)))
    parse_site(path)
    return path, endpoint


def start_worker(site: Path, *extra: str, env: dict | None = None) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "worker.run", "--camera", CAMERA, "--site", str(site), *extra],
        cwd=ROOT,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, **(env or {})},
    )


def stop_worker(proc: subprocess.Popen, sig: int = signal.SIGTERM) -> tuple[int, float]:
    t0 = time.monotonic()
    proc.send_signal(sig)
    try:
        code = proc.wait(30)  # how long it took is the caller's to judge (5 s: not when loaded)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return code, time.monotonic() - t0


class Subscriber:
    """A SUB socket on a worker's endpoint, keeping every decoded message."""

    def __init__(self, endpoint: str):
        self.ctx = zmq.Context()
        self.sock = self.ctx.socket(zmq.SUB)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.setsockopt(zmq.SUBSCRIBE, b"")
        self.sock.connect(endpoint)
        self.messages: list[tuple[float, Message]] = []  # (arrival time.time(), message)

    def until(self, done, timeout_s: float, proc: subprocess.Popen | None = None) -> None:
        end = time.monotonic() + timeout_s
        while not done():
            if proc is not None and proc.poll() is not None:
                pytest.fail(f"worker exited with {proc.returncode}: {proc.stderr.read()}")
            if time.monotonic() > end:
                last = self.health()[-1].body if self.health() else None
                pytest.fail(f"timed out after {timeout_s} s; last health: {last}")
            if self.sock.poll(50):
                self.messages.append((time.time(), decode(self.sock.recv_multipart())))

    def meas(self) -> list[Message]:
        return [m for _, m in self.messages if m.kind == "meas"]

    def health(self) -> list[Message]:
        return [m for _, m in self.messages if m.kind == "health"]

    def close(self) -> None:
        self.sock.close()
        self.ctx.term()


class NotifySocket:
    """A datagram socket standing in for systemd's $NOTIFY_SOCKET; '@' names are abstract."""

    def __init__(self, address: str):
        self.address = address
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind("\0" + address[1:] if address.startswith("@") else address)
        self.sock.settimeout(0.05)
        self.lines: list[str] = []

    def drain(self) -> list[str]:
        while True:
            try:
                self.lines += self.sock.recv(4096).decode().split("\n")
            except TimeoutError:
                return self.lines

    def close(self) -> None:
        self.sock.close()


def write_video(path: Path, size: tuple[int, int], n: int = 5) -> None:
    tmp = path.with_name("tmp-" + path.name)
    writer = cv2.VideoWriter(
        str(tmp), cv2.CAP_OPENCV_MJPEG, cv2.VideoWriter_fourcc(*"MJPG"), 30.0, size
    )
    for k in range(n):
        writer.write(np.full((size[1], size[0], 3), 40 + k, np.uint8))
    writer.release()
    os.replace(tmp, path)


# ---------------------------------------------------------------- the worker process


def test_fast_file_publishes_what_replay_measures_and_stops_on_sigterm(bundle, tmp_path):
    site, endpoint = worker_site(bundle, tmp_path)
    notify = NotifySocket(f"@topside-test-{uuid.uuid4().hex}")
    sub = Subscriber(endpoint)
    proc = start_worker(site, "--rate", "fast", env={"NOTIFY_SOCKET": notify.address})
    try:
        expected: list = []
        _replay_pairs(
            bundle, tmp_path / "r.csv", "joint", "edges", [CAMERA], None, expected, tracking=True
        )
        n = len({m.frame for m in expected})
        assert n >= 15
        sub.until(lambda: any(m.body["state"] == "ended" for m in sub.health()[2:]), 30, proc)
        meas = sub.meas()
        assert [m.body["frame"] for m in meas] == list(range(n))  # every frame, none lost
        assert [m.body["seq"] for m in meas] == list(range(n))
        got = {(m.body["frame"], p["pair"]): p for m in meas for p in m.body["pairs"]}
        assert len(got) == len(expected)
        for e in expected:
            p = got[(e.frame, e.pair)]
            assert np.allclose(p["offset_m"], e.offset_m, rtol=0, atol=1e-9)
            assert np.allclose(p["cov_m2"], e.cov_m2.reshape(9), rtol=0, atol=1e-12)
            assert np.allclose(p["local_m"], e.local_m, rtol=0, atol=1e-9)
            assert p["solution"] == e.solution and p["cone"] == e.cone
        t = [m.body["t_s"] for m in meas]
        assert t == sorted(t) and abs(t[0] - time.time()) < 30  # capture times, Unix epoch
        health = sub.health()
        seqs = [m.body["seq"] for m in health]
        assert seqs == sorted(set(seqs))
        last = health[-1].body
        assert last["v"] == SCHEMA_VERSION and last["camera"] == CAMERA
        assert last["frames"] == n and last["dropped"] == 0 and last["bad_frames"] == 0
        assert last["frame_size"] == last["calib_size"] == [936, 594]
        assert last["markers_expected"] and last["pid"] == proc.pid
        assert last["last_error"] is None and last["version"].startswith("topside")
        seen = [m.body for m in health if m.body["markers_seen"]]
        assert seen and set(seen[0]["markers_seen"]) == set(seen[0]["markers_expected"])
        assert all(v > 20 for v in seen[0]["marker_px"].values())
        assert seen[0]["proc_ms_p50"] > 0 and seen[0]["reproj_px"] < 1.0
        lines = notify.drain()
        assert "READY=1" in lines and "WATCHDOG=1" in lines
        assert any(line.startswith("STATUS=ended") for line in lines)
        code, took_s = stop_worker(proc)
        assert code == 0, proc.stderr.read()
        assert took_s < 1.0
        assert "STOPPING=1" in notify.drain()
    finally:
        if proc.poll() is None:
            proc.kill()
        sub.close()
        notify.close()


def test_missing_garbage_and_wrong_size_files_do_not_kill_it(bundle, tmp_path):
    video = tmp_path / "cam.avi"
    site, endpoint = worker_site(bundle, tmp_path, source=f"file:{video}")
    notify = NotifySocket(str(tmp_path / "notify.sock"))
    sub = Subscriber(endpoint)
    proc = start_worker(site, "--rate", "fast", "--loop", env={"NOTIFY_SOCKET": notify.address})

    def health_since(k: int) -> list[dict]:
        return [m.body for m in sub.health()[k:]]

    def said(words: str, k: int) -> bool:
        return any(words in (h["last_error"] or "") for h in health_since(k))

    try:
        sub.until(lambda: said("no such video file", 0), 10, proc)
        sub.until(lambda: len(sub.health()) >= 4, 5, proc)  # it keeps heart-beating
        bodies = health_since(0)
        assert {h["state"] for h in bodies} <= {"opening", "reconnecting", "failed"}
        assert str(video) in bodies[-1]["last_error"] and "\n" not in bodies[-1]["last_error"]
        assert bodies[-1]["state"] == "reconnecting"
        lines = notify.drain()  # systemd hears it while the source is away
        assert "READY=1" in lines and lines.count("WATCHDOG=1") >= 1

        write_video(video, (320, 240))  # a video, but not of the calibration's size
        k = len(sub.health())
        sub.until(lambda: any(h["bad_frames"] >= 5 for h in health_since(k)), 10, proc)
        wrong = [h for h in health_since(k) if h["bad_frames"] >= 5][-1]
        assert "320x240 px but the calibration is for 936x594" in wrong["last_error"]
        assert wrong["frame_size"] == [320, 240] and wrong["frames"] == 0

        (tmp_path / "junk").write_bytes(np.random.default_rng(1).bytes(50_000))
        os.replace(tmp_path / "junk", video)  # the file replaced by garbage
        k = len(sub.health())
        sub.until(lambda: said("cannot open as video", k), 10, proc)
        assert health_since(k)[-1]["state"] == "reconnecting"

        shutil.copy(bundle / "videos" / f"{CAMERA}.avi", tmp_path / "good.avi")
        os.replace(tmp_path / "good.avi", video)  # the right video: it resumes, no restart
        sub.until(lambda: any(m.body["pairs"] for m in sub.meas()), 10, proc)
        sub.until(lambda: any(h["frames"] > 0 for h in health_since(0)), 5, proc)
        assert health_since(0)[-1]["reconnects"] >= 1
        assert sub.meas()[0].body["pairs"][0]["pair"] == "a2"
        assert proc.poll() is None
        code, took_s = stop_worker(proc, signal.SIGINT)
        assert code == 0 and took_s < 1.0
    finally:
        if proc.poll() is None:
            proc.kill()
        sub.close()
        notify.close()


def test_a_video_damaged_in_the_middle_is_measured_to_its_end(bundle, tmp_path):
    """A video written with OpenCV, 4 kB in its middle overwritten with random bytes, so that
    one frame cannot be decoded: the worker reports that frame (bad_frames, last_error) and
    measures the rest to the end of the file. It took the failed read for the file's end and
    lost the frames after it."""
    cap = cv2.VideoCapture(str(bundle / "videos" / f"{CAMERA}.avi"))
    frames = []
    while (got := cap.read())[0]:
        frames.append(got[1])
    cap.release()
    video = tmp_path / "damaged.avi"
    h, w = frames[0].shape[:2]
    fourcc = cv2.VideoWriter_fourcc(*"MJPG")
    writer = cv2.VideoWriter(str(video), cv2.CAP_OPENCV_MJPEG, fourcc, 30.0, (w, h))
    for f in frames:
        writer.write(f)
    writer.release()
    data = bytearray(video.read_bytes())
    at = int(len(data) * 0.45)
    data[at : at + 4000] = np.random.default_rng(7).bytes(4000)
    video.write_bytes(bytes(data))
    cap = cv2.VideoCapture(str(video))
    undecodable = [k for k in range(len(frames)) if not cap.read()[0]]
    cap.release()
    assert len(undecodable) == 1 and 0 < undecodable[0] < len(frames) - 1, undecodable
    (bad,) = undecodable

    site, endpoint = worker_site(bundle, tmp_path, source=f"file:{video}")
    sub = Subscriber(endpoint)
    proc = start_worker(site, "--rate", "fast")
    try:
        sub.until(lambda: any(m.body["state"] == "ended" for m in sub.health()[2:]), 30, proc)
        meas = [m.body for m in sub.meas()]
        assert [b["frame"] for b in meas] == [k for k in range(len(frames)) if k != bad]
        assert all(b["pairs"] for b in meas)  # measured as before, after the damage too
        last = sub.health()[-1].body
        assert last["state"] == "ended" and last["bad_frames"] == 1
        assert last["frames"] == len(frames) - 1
        assert last["last_error"] == f"frame {bad}: the source returned no image"
        code, _ = stop_worker(proc)
        assert code == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        sub.close()


def test_sim_worker_produces_live_frames_at_its_rate(bundle, tmp_path):
    site, endpoint = worker_site(bundle, tmp_path, source="sim://c2-p5?fps=10&seed=0")
    sub = Subscriber(endpoint)
    proc = start_worker(site)
    try:
        sub.until(lambda: len(sub.meas()) >= 2, 15, proc)
        t0 = time.monotonic()
        n0 = len(sub.meas())
        sub.until(lambda: time.monotonic() - t0 > 2.0, 5, proc)
        rate = (len(sub.meas()) - n0) / (time.monotonic() - t0)
        assert 7.0 < rate < 12.0, rate
        meas = [(arrived, m.body) for arrived, m in sub.messages if m.kind == "meas"]
        assert all(0 <= arrived - b["t_s"] < 0.5 for arrived, b in meas)  # live: fresh frames
        frames = [b["frame"] for _, b in meas]
        assert frames == sorted(frames)
        assert sum(1 for _, b in meas if b["pairs"]) >= len(meas) - 1
        h = sub.health()[-1].body
        assert h["state"] == "live" and 7.0 <= h["fps"] <= 12.0 and h["source"].startswith("sim")
        assert h["frame_size"] == [936, 594]
        code, _ = stop_worker(proc)
        assert code == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        sub.close()


class StallingHandler(BaseHTTPRequestHandler):
    """Serves the first 60 % of a video once `go` is set, then holds the connection open,
    sending nothing."""

    data = b""
    go = threading.Event()
    release = threading.Event()

    def do_GET(self) -> None:
        self.go.wait(10)
        self.send_response(200)
        self.send_header("Content-Type", "video/x-msvideo")
        self.send_header("Content-Length", str(len(self.data)))
        self.end_headers()
        self.wfile.write(self.data[: len(self.data) * 6 // 10])
        self.wfile.flush()
        self.release.wait(10)

    def log_message(self, *args) -> None:
        pass


def test_a_stream_that_stalls_is_reported_and_sigterm_still_stops_it(bundle, tmp_path):
    handler = type(
        "Handler", (StallingHandler,), {"go": threading.Event(), "release": threading.Event()}
    )
    handler.data = (bundle / "videos" / f"{CAMERA}.avi").read_bytes()
    server = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    server.daemon_threads = True
    threading.Thread(target=server.serve_forever, daemon=True).start()
    site, endpoint = worker_site(bundle, tmp_path)
    sub = Subscriber(endpoint)
    url = f"http://127.0.0.1:{server.server_address[1]}/cam.avi"
    proc = start_worker(site, "--source", url)
    try:
        sub.until(lambda: len(sub.health()) >= 1, 10, proc)  # subscribed: no frame is missed
        handler.go.set()
        sub.until(lambda: any(h.body["state"] == "stalled" for h in sub.health()), 10, proc)
        states = [h.body["state"] for h in sub.health()]
        assert "live" in states and states.index("live") < states.index("stalled")
        stalled = next(h.body for h in sub.health() if h.body["state"] == "stalled")
        assert "no frame from the source" in stalled["last_error"]
        assert stalled["frames"] >= len(sub.meas()) > 0
        code, took_s = stop_worker(proc)  # its grabber is stuck in FFmpeg's read
        assert code == 0 and took_s < 1.0
    finally:
        if proc.poll() is None:
            proc.kill()
        handler.go.set()
        handler.release.set()
        server.shutdown()
        server.server_close()
        sub.close()


def test_connect_publishes_to_a_hub_s_bound_subscriber(bundle, tmp_path):
    site, _ = worker_site(bundle, tmp_path)
    hub = f"tcp://127.0.0.1:{free_port()}"
    ctx = zmq.Context()
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    for kind in (b"meas.", b"health."):  # what the hub subscribes to
        sub.setsockopt(zmq.SUBSCRIBE, kind)
    sub.bind(hub)
    proc = start_worker(site, "--connect", hub, "--rate", "fast")
    try:
        n = json.loads((bundle / "bundle.json").read_text())["frame_count"]
        frames: set[int] = set()
        end = time.monotonic() + 15
        while len(frames) < n and time.monotonic() < end and proc.poll() is None:
            if sub.poll(50):
                msg = decode(sub.recv_multipart())
                if msg.kind == "meas":
                    frames.add(msg.body["frame"])
        assert frames == set(range(n))  # it waited for the subscription: nothing lost
        assert stop_worker(proc)[0] == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        sub.close()
        ctx.term()


def test_an_unusable_source_uri_is_reported_failed_and_the_worker_stays(bundle, tmp_path):
    site, endpoint = worker_site(bundle, tmp_path, source="ftp://camera/1")
    sub = Subscriber(endpoint)
    proc = start_worker(site)
    try:
        sub.until(lambda: len(sub.health()) >= 3, 10, proc)
        h = sub.health()[-1].body
        assert h["state"] == "failed" and "unknown scheme" in h["last_error"]
        assert stop_worker(proc)[0] == 0
    finally:
        if proc.poll() is None:
            proc.kill()
        sub.close()


def test_configuration_errors_are_one_line_and_exit_2(bundle, tmp_path):
    site, endpoint = worker_site(bundle, tmp_path)
    r = subprocess.run(
        [sys.executable, "-m", "worker.run", "--camera", "nope", "--site", str(site)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "no camera 'nope'" in r.stderr
    with socket.socket() as busy:  # the endpoint's port is taken
        busy.bind(("127.0.0.1", int(endpoint.rsplit(":", 1)[1])))
        busy.listen()
        r = subprocess.run(
            [sys.executable, "-m", "worker.run", "--camera", CAMERA, "--site", str(site)],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=30,
        )
    assert r.returncode == 2
    assert "cannot bind" in r.stderr and "--endpoint" in r.stderr


def test_a_port_held_for_a_moment_is_waited_for(bundle, tmp_path):
    """A restarted worker's port can still be held a moment (the old process going, another
    program's passing connection): it waits for it instead of giving up."""
    site, endpoint = worker_site(bundle, tmp_path)
    busy = socket.socket()
    busy.bind(("127.0.0.1", int(endpoint.rsplit(":", 1)[1])))
    busy.listen()
    proc = start_worker(site, "--loop")
    said: list[str] = []
    reader = threading.Thread(target=lambda: said.extend(proc.stderr), daemon=True)
    reader.start()
    sub = None
    try:
        deadline = time.monotonic() + 60.0  # its start on a loaded box (a fixed 2 s was not)
        while not any("is taken, waiting" in line for line in said):
            assert proc.poll() is None and time.monotonic() < deadline, "".join(said)
            time.sleep(0.1)
        busy.close()
        sub = Subscriber(endpoint)
        sub.until(lambda: len(sub.health()) >= 2, 15, proc)
        assert stop_worker(proc)[0] == 0
        reader.join(5)
        assert any("bound to" in line for line in said), "".join(said)
    finally:
        busy.close()
        if proc.poll() is None:
            proc.kill()
        if sub is not None:
            sub.close()


# ---------------------------------------------------------------- the pure parts


def make_health() -> Health:
    return Health("cam", "file:v.avi", [3, 4], (936, 594), "host", 1, 1000.0, "topside 0")


def test_health_windows_and_counters():
    h = make_health()
    for k in range(20):  # 20 frames over 2 s, 10 ms then 30 ms each
        h.record_frame(k * 0.1, 10.0 if k < 10 else 30.0, (936, 594), 1000.0 + k, {3: 50.0}, [0.1])
    h.record_frame(2.0, 20.0, (936, 594), 1020.0, {3: 52.0, 9: 10.0}, [0.4, 0.2])
    h.record_bad_frame(2.0, "frame 21: bad\nthing", (320, 240))
    h.add_dropped(2)
    b = h.body(2.05, 1020.05, "live")
    assert b["seq"] == 0 and h.body(2.05, 1020.1, "live")["seq"] == 1
    assert b["fps"] == 10.0  # the frames at 1.1 .. 2.0 s, in (1.05, 2.05]
    assert b["frames"] == 21 and b["dropped"] == 2 and b["bad_frames"] == 1
    assert b["last_error"] == "frame 21: bad thing"
    assert b["proc_ms_p50"] == 20.0 and 29.0 < b["proc_ms_p99"] <= 30.0
    assert b["markers_seen"] == [3, 9] and b["markers_expected"] == [3, 4]
    assert b["marker_px"] == {"3": 52.0, "9": 10.0}  # string keys: msgpack strict_map_key
    assert b["reproj_px"] == 0.4 and b["frame_size"] == [320, 240]
    assert b["last_frame_s"] == 1020.0
    later = h.body(20.0, 1038.0, "stalled")  # nothing for a long time: windows empty
    assert later["fps"] == 0.0 and later["markers_seen"] == [] and later["reproj_px"] is None
    assert later["proc_ms_p50"] is None and later["frames"] == 21
    assert "stalled, 0.0 fps" in h.status_line(20.0, "stalled")


def test_health_body_is_a_valid_message():
    from worker.protocol import encode

    h = make_health()
    h.record_frame(0.0, 5.0, (936, 594), 1.0, {3: 50.0}, [])
    msg = decode(encode("health", "cam", h.body(0.5, 2.0, "live")))
    assert msg.body["marker_px"] == {"3": 50.0} and msg.body["reproj_px"] is None


def test_stalled_is_a_live_source_without_frames_for_a_second():
    assert source_state("live", 10.0, 10.9) == "live"
    assert source_state("live", 10.0, 11.1) == "stalled"
    assert source_state("reconnecting", None, 99.0) == "reconnecting"
    assert one_line("a\n  b\tc", limit=100) == "a b c" and len(one_line("x" * 500)) == 300


def test_frame_slot_keeps_the_newest_and_counts_what_it_overwrote():
    stop = threading.Event()
    live = FrameSlot(keep_newest=True)
    for k in range(3):
        live.put(Frame(k, 0.0, None), stop)
    assert live.take(0).index == 2 and live.dropped == 2 and live.take(0) is None
    handoff = FrameSlot(keep_newest=False)
    handoff.put(Frame(0, 0.0, None), stop)
    t = threading.Thread(target=handoff.put, args=(Frame(1, 0.0, None), stop))
    t.start()
    time.sleep(0.15)
    assert t.is_alive()  # waits for the first to be taken: a fast file loses nothing
    assert handoff.take(1).index == 0
    t.join(1)
    assert handoff.take(1).index == 1 and handoff.dropped == 0


@pytest.mark.parametrize("abstract", [False, True])
def test_notify_sends_ready_watchdog_and_status(tmp_path, abstract):
    address = f"@topside-{uuid.uuid4().hex}" if abstract else str(tmp_path / "n.sock")
    sink = NotifySocket(address)
    try:
        n = Notifier(address)
        assert n.enabled
        assert n.ready("opening, 0.0 fps") and n.watchdog() and n.status("live\n30 fps")
        assert sink.drain() == [
            "READY=1",
            "STATUS=opening, 0.0 fps",
            "WATCHDOG=1",
            "STATUS=live 30 fps",
        ]
        n.close()
    finally:
        sink.close()


def test_notify_is_a_no_op_without_a_socket(monkeypatch, tmp_path):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    n = Notifier()
    assert not n.enabled and not n.ready() and not n.watchdog()
    gone = Notifier(str(tmp_path / "nobody-listens.sock"))
    assert not gone.watchdog() and "NOTIFY_SOCKET" in gone.last_error  # never raises
    monkeypatch.setenv("WATCHDOG_USEC", "1000000")
    assert watchdog_interval_s(1.0) == 0.5
    monkeypatch.setenv("WATCHDOG_USEC", "30000000")
    assert watchdog_interval_s(1.0) == 1.0
