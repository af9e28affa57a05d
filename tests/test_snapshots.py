"""The cameras' annotated snapshots (worker/snapshot.py): a real worker on a rendered bundle's
video publishes one per second of capture time, they decode and show the markers outlined and
the pair joined, and the hub keeps them in its SQLite store as its retention says."""

import sqlite3
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
import sqlite_utils

from console.hub.service import Hub
from db.record import MAX_PENDING_SNAPSHOTS, Recorder, SnapshotRetention
from db.site import Pair
from db.sitefile import parse_site
from db.store import open_store
from tests.test_hub import SITE, beat, feed
from tests.test_worker import CAMERA, Subscriber, free_port, start_worker, stop_worker, worker_site
from worker.detect import Detection, detect, make_detector, to_gray
from worker.protocol import encode
from worker.sim.bundle import render_bundle
from worker.snapshot import (
    MAX_WIDTH_PX,
    VIEW_PX,
    annotate,
    encode_jpeg,
    snapshot_body,
    strokes,
)

TOPSIDE = [sys.executable, "-m", "console.cli"]


def green(image: np.ndarray) -> np.ndarray:
    """Where the marker outline's colour is (after JPEG): green well above red and blue."""
    b, g, r = (image[:, :, k].astype(int) for k in range(3))
    return g - np.maximum(b, r) > 80


def magenta(image: np.ndarray) -> np.ndarray:
    b, g, r = (image[:, :, k].astype(int) for k in range(3))
    return np.minimum(b, r) - g > 80


def near(mask: np.ndarray, xy, r: int = 3) -> bool:
    x, y = round(float(xy[0])), round(float(xy[1]))
    return bool(mask[max(0, y - r) : y + r + 1, max(0, x - r) : x + r + 1].any())


def test_annotate_outlines_numbers_and_joins_and_scales_down():
    image = np.full((720, 1280), 120, np.uint8)  # grey, as a camera may give
    square = np.array([[0, 0], [80, 0], [80, 80], [0, 80]], dtype=np.float64)
    dets = [Detection(i, square + np.array(at)) for i, at in
            ((10, (200, 400)), (11, (600, 100)), (99, (1000, 500)))]  # fmt: skip
    pair = Pair("a1", "A", jacket_marker=10, topside_marker=11, marker_size_m=1.0, h_m=2.5)
    measured = SimpleNamespace(pair="a1", offset_m=np.array([0.012, -0.345, 2.5]))
    out = annotate(image, dets, [measured], {"a1": pair}, expected_ids={10, 11})
    scale = MAX_WIDTH_PX / 1280
    assert out.shape == (round(720 * scale), MAX_WIDTH_PX, 3) and out.dtype == np.uint8
    for d in dets[:2]:
        assert all(near(green(out), c * scale) for c in d.corners_px)
    b, g, r = (out[:, :, k].astype(int) for k in range(3))
    red = r - np.maximum(b, g) > 80
    assert all(near(red, c * scale) for c in dets[2].corners_px)  # not this camera's: red
    assert not near(green(out), dets[2].corners_px[0] * scale)
    a, c = (dets[0].corners_px.mean(0) * scale, dets[1].corners_px.mean(0) * scale)
    assert near(magenta(out), a + 0.25 * (c - a)) and near(magenta(out), a + 0.75 * (c - a))
    jpeg = encode_jpeg(out)
    assert jpeg[:2] == b"\xff\xd8"
    assert cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR).shape == out.shape


def test_outlines_and_the_pair_line_survive_the_scaling_to_a_full_width_half_block_view():
    """An HD frame's markers (130 px) in a snapshot MAX_WIDTH_PX wide, scaled as the console
    scales it for 160 columns of half-blocks (VIEW_PX wide): every corner still green, the pair
    line still magenta, pixel for pixel (with the 2 px lines drawn before, a corner was not)."""
    image = np.full((1080, 1920), 120, np.uint8)
    square = np.array([[0, 0], [130, 0], [130, 130], [0, 130]], dtype=np.float64)
    dets = [Detection(i, square + np.array(at)) for i, at in ((10, (900, 700)), (14, (880, 150)))]
    pair = Pair("a1", "A", jacket_marker=10, topside_marker=14, marker_size_m=1.0, h_m=2.5)
    measured = SimpleNamespace(pair="a1", offset_m=np.array([0.012, -0.034, 1.25]))
    out = annotate(image, dets, [measured], {"a1": pair}, expected_ids={10, 14})
    assert out.shape[1] == MAX_WIDTH_PX and strokes(MAX_WIDTH_PX)[0] == 8
    jpeg = cv2.imdecode(np.frombuffer(encode_jpeg(out), np.uint8), cv2.IMREAD_COLOR)
    scale = VIEW_PX / 1920
    view = cv2.resize(jpeg, (VIEW_PX, round(1080 * scale)), interpolation=cv2.INTER_AREA)
    for d in dets:
        assert all(near(green(view), c * scale, r=0) for c in d.corners_px), d.marker_id
    a, b = (d.corners_px.mean(0) * scale for d in dets)
    assert near(magenta(view), (a + b) / 2, r=0)


@pytest.fixture(scope="module")
def bundle(tmp_path_factory) -> Path:
    return render_bundle(
        "c2-p5", tmp_path_factory.mktemp("snap") / "b", camera="thesis", duration_s=0.5
    )


def test_a_worker_sends_a_snapshot_a_second_that_shows_its_markers_and_the_hub_keeps_them(
    bundle, tmp_path
):
    """The worker reads its file fast and over again, so capture times are the times of
    reading. Snapshot k is of the first frame captured k seconds or more after the first
    frame; it shows the camera's markers outlined at their corners and the pair's targets
    joined, which the frame itself does not have; the hub, started later, stores those it got,
    byte for byte."""
    site_path, endpoint = worker_site(bundle, tmp_path)
    site = parse_site(site_path)
    store = tmp_path / "store.sqlite"
    sub = Subscriber(endpoint)  # the first subscriber: the worker's frames wait for it
    worker = start_worker(site_path, "--rate", "fast", "--loop")
    hub = None
    try:
        sub.until(lambda: len(sub.meas()) > 0, 20, worker)
        publish = f"tcp://127.0.0.1:{free_port()}"
        hub = subprocess.Popen(
            [*TOPSIDE, "hub", "--site", str(site_path), "--db", str(store), "--publish", publish,
             "--connect", endpoint],
            stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip

        def snaps():
            return [m.body for _, m in sub.messages if m.kind == "snap"]

        sub.until(lambda: len(snaps()) >= 6, 40, worker)
        code, _ = stop_worker(worker)
        assert code == 0, worker.stderr.read()
        hub.terminate()
        assert hub.wait(10) == 0, hub.stderr.read()
    finally:
        for p in (worker, hub):
            if p is not None and p.poll() is None:
                p.kill()
        sub.close()

    meas = [m.body for m in sub.meas()]
    shots = snaps()
    assert [m["seq"] for m in meas] == list(range(len(meas)))  # every frame from the first
    assert [s["seq"] for s in shots] == list(range(len(shots)))
    t0 = meas[0]["t_s"]
    for k, s in enumerate(shots):
        first = next(m for m in meas if m["t_s"] >= t0 + k)
        assert (s["frame"], s["t_s"]) == (first["frame"], first["t_s"]), k
    assert len(shots) >= int(meas[-1]["t_s"] - t0)  # at least one a second, to the last frame

    video = cv2.VideoCapture(str(bundle / "videos" / f"{CAMERA}.avi"))
    raw = []
    while True:
        ok, frame = video.read()
        if not ok:
            break
        raw.append(frame)
    camera = site.camera(CAMERA)
    pairs = [site.pair(p) for p in camera.pairs]
    expected = {i for p in pairs for i in p.marker_ids}
    detector = make_detector(site.dictionary)
    for s in shots[:3]:
        image = cv2.imdecode(np.frombuffer(s["jpeg"], np.uint8), cv2.IMREAD_COLOR)
        assert image.shape == (s["height_px"], s["width_px"], 3)
        assert s["width_px"] == min(MAX_WIDTH_PX, raw[0].shape[1])
        frame = raw[s["frame"] % len(raw)]  # the file read over again: frames count on
        scale = s["width_px"] / frame.shape[1]
        plain = cv2.resize(frame, (s["width_px"], s["height_px"]), interpolation=cv2.INTER_AREA)
        seen = {d.marker_id: d.corners_px * scale for d in detect(detector, to_gray(frame))}
        assert expected <= set(seen)
        for i in expected:
            assert all(near(green(image), c) for c in seen[i]), (s["frame"], i)
            assert not any(near(green(plain), c) for c in seen[i])
        for p in pairs:
            a, b = seen[p.jacket_marker].mean(0), seen[p.topside_marker].mean(0)
            assert near(magenta(image), a + 0.3 * (b - a)) and not near(magenta(plain), a)

    db = sqlite_utils.Database(store)
    kept = list(db["snapshots"].rows)
    assert len(kept) >= 2  # the hub ran for a few of the seconds
    sent = {(s["frame"], s["t_s"]): s for s in shots}
    for row in kept:
        s = sent[(row["frame"], row["t_s"])]
        assert row["camera"] == CAMERA and row["jpeg"] == s["jpeg"]
        assert (row["width_px"], row["height_px"]) == (s["width_px"], s["height_px"])


def snap(camera: str, t_s: float, frame: int) -> list[bytes]:
    image = np.full((36, 64, 3), frame % 250, np.uint8)
    return encode("snap", camera, snapshot_body(camera, frame, t_s, frame, image))


def test_a_session_keeps_a_snapshot_every_10_s_and_every_one_around_an_event(tmp_path):
    """1 Hz snapshots of two cameras for 100 s, a camera lost at 60 s: kept are one per camera
    every 10 s, and every one from 30 s before the loss to 30 s after it (late measurements at
    45 s change nothing). The windows run on the
    hub's clock; the rows keep the workers' capture times."""
    db = open_store(tmp_path / "store.sqlite")
    site_id = db["sites"].insert({"name": "t"}).last_pk
    session = db["sessions"].insert({"site_id": site_id, "name": "t"}).last_pk
    rec = Recorder(db, session)
    for t in range(101):
        if t == 45:  # links and clocks: the pictures do not tell
            rec.event(1000.0 + t, "late", "c1", "camera c1: 3 measurements arrived late")
        if t == 60:
            rec.event(1000.0 + t, "camera", "c2", "camera c2: no heartbeat for 2.0 s")
        for cam in ("c1", "c2"):
            body = snapshot_body(cam, t, 5000.0 + t, t, np.zeros((8, 8, 3), np.uint8))
            rec.snapshot(body, received_s=1000.0 + t)
    assert not rec.flush().error
    want = {0, 10, 20, *range(30, 91), 100}
    for cam in ("c1", "c2"):
        got = [r["t_s"] for r in db["snapshots"].rows_where("camera = ?", [cam])]
        assert sorted(got) == [5000.0 + t for t in sorted(want)], cam


def test_snapshots_held_while_the_store_cannot_be_written_are_capped(tmp_path):
    """Another writer holds the store: the snapshots wait in memory, the oldest beyond
    MAX_PENDING_SNAPSHOTS dropped and counted; once it lets go the rest are written."""
    path = tmp_path / "store.sqlite"
    db = open_store(path)
    site_id = db["sites"].insert({"name": "t"}).last_pk
    rec = Recorder(db, db["sessions"].insert({"site_id": site_id, "name": "t"}).last_pk)
    rec.retention = SnapshotRetention(every_s=0.0)  # keep every one
    db.execute("PRAGMA busy_timeout=0")
    blocker = sqlite3.connect(path)
    blocker.execute("BEGIN EXCLUSIVE")
    n = MAX_PENDING_SNAPSHOTS + 50
    for k in range(n):
        rec.snapshot(snapshot_body("c1", k, 5000.0 + k, k, np.zeros((8, 8, 3), np.uint8)), k)
    failed = rec.flush()
    assert failed.error and "store write failed" in failed.error and failed.dropped == 50
    blocker.rollback()
    blocker.close()
    assert not rec.flush().error
    frames = sorted(r["frame"] for r in db["snapshots"].rows)
    assert frames == list(range(50, n)) and rec.dropped == 50


@pytest.fixture
def hub_here(tmp_path):
    """A Hub in this process (tests/test_hub.py's site), fed with handle() and tick()."""
    path = tmp_path / "site.toml"
    path.write_text(SITE.format(p1=free_port(), p2=free_port()))
    hub = Hub(parse_site(path, check_files=False), tmp_path / "store.sqlite",
              publish=f"tcp://127.0.0.1:{free_port()}")  # fmt: skip
    yield hub
    hub.close()


def test_every_snapshot_is_kept_while_a_camera_is_lost(hub_here):
    """cam2's heartbeats stop at 3 s; it is lost at 5 s and stays lost. cam1's snapshots are all
    kept: those before the loss (it is an event) and every one while cam2 is lost, long after
    the event's 30 s."""
    t0 = time.time() + 1000.0  # past the window of the hub's own start
    msgs = [(t0 + j / 2, beat("cam1", j, t0 + j / 2)) for j in range(2 * 50)]
    msgs += [(t0 + j / 2, beat("cam2", j, t0 + j / 2)) for j in range(7)]
    msgs += [(t0 + k + 0.01, snap("cam1", t0 + k, k)) for k in range(50)]
    feed(hub_here, msgs, t0 + 49.5, tick_s=0.05)
    hub_here.recorder.flush()
    texts = [e["text"] for e in hub_here.db["events"].rows]
    assert any("camera cam2: no heartbeat" in t for t in texts)
    frames = sorted(r["frame"] for r in hub_here.db["snapshots"].rows)
    assert frames == list(range(50))


def test_a_slow_links_snapshot_is_made_small_enough_to_pass_between_two_frames(real_data):
    """A real photograph's snapshot: 960 px wide without a budget; under the budget of a
    2 Mbit/s link at 10 fps (half of 0.1 s, 12.5 kB) a smaller one within it, still a JPEG of
    the whole view; the smallest under a budget none meets."""
    from worker.snapshot import MAX_WIDTH_PX, SMALLER, fitted

    photo = cv2.imread(str(real_data / "aruco" / "singlemarkersoriginal.jpg"))
    assert photo is not None

    def draw(width_px: int):
        h, w = photo.shape[:2]
        scale = min(1.0, width_px / w)
        return cv2.resize(photo, (round(w * scale), round(h * scale)))

    full, jpeg = fitted(draw, None)
    assert full.shape[1] == min(MAX_WIDTH_PX, photo.shape[1])
    budget = 2e6 / 8 * 0.5 / 10.0
    small, small_jpeg = fitted(draw, budget)
    assert len(jpeg) > budget >= len(small_jpeg), (len(jpeg), len(small_jpeg))
    assert small_jpeg.startswith(b"\xff\xd8") and small.shape[1] < full.shape[1]
    assert abs(small.shape[0] / small.shape[1] - full.shape[0] / full.shape[1]) < 0.01
    tiny, _ = fitted(draw, 10.0)
    assert tiny.shape[1] == SMALLER[-1][0]
