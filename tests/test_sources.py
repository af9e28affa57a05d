"""Live frame sources (worker/sources.py): URIs, video files at real and fast rate, the
simulator, and the one-line errors of sources that are missing or garbage."""

import functools
import threading
import time
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import cv2
import numpy as np
import pytest

from worker.sources import (
    DeviceSource,
    EndOfSource,
    SimSource,
    SourceError,
    StreamSource,
    VideoFileSource,
    check_image,
    live_source,
    open_source,
    parse_source,
)

SIZE = (160, 120)
SIM_OPTIONS = {"model": "thesis", "fps": "30", "seed": "0"}


def write_video(path: Path, n: int = 6, fps: float = 20.0, size=SIZE) -> Path:
    writer = cv2.VideoWriter(
        str(path), cv2.CAP_OPENCV_MJPEG, cv2.VideoWriter_fourcc(*"MJPG"), fps, size
    )
    assert writer.isOpened()
    for k in range(n):
        writer.write(np.full((size[1], size[0], 3), 20 * k, dtype=np.uint8))
    writer.release()
    return path


@pytest.mark.parametrize(
    ("uri", "kind", "target", "options"),
    [
        ("/dev/video2", "device", "/dev/video2", {}),
        ("usb:1", "device", "1", {}),
        ("file:videos/a.avi", "file", "videos/a.avi", {}),
        ("file:///d/a.avi?rate=fast&loop=1", "file", "/d/a.avi", {"rate": "fast", "loop": "1"}),
        ("videos/a.avi", "file", "videos/a.avi", {}),
        ("rtsp://10.0.0.5:554/live?x=1", "stream", "rtsp://10.0.0.5:554/live?x=1", {}),
        ("rtmp://host/app/key", "stream", "rtmp://host/app/key", {}),
        ("https://host/cam.mjpg", "stream", "https://host/cam.mjpg", {}),
        ("sim://c2-p5?model=thesis&fps=30&seed=0", "sim", "c2-p5", SIM_OPTIONS),
    ],
)
def test_parse_source_kinds(uri, kind, target, options):
    spec = parse_source(uri)
    assert (spec.kind, spec.target, spec.options) == (kind, target, options)


@pytest.mark.parametrize(
    ("uri", "words"),
    [
        ("ftp://host/x", "unknown scheme"),
        ("usb:cam", "usb:N"),
        ("file:a.avi?speed=2", "unknown option 'speed'"),
        ("file:a.avi?rate=slow", "real or fast"),
        ("sim://?fps=3", "names no"),
    ],
)
def test_parse_source_refuses_with_one_permanent_line(uri, words):
    with pytest.raises(SourceError) as err:
        parse_source(uri)
    assert words in str(err.value) and "\n" not in str(err.value)
    assert err.value.permanent


def test_replay_ignores_worker_options(tmp_path):
    assert open_source("file:v.avi?rate=fast", tmp_path).path == tmp_path / "v.avi"


def test_video_file_fast_then_end(tmp_path):
    src = VideoFileSource(write_video(tmp_path / "v.avi", n=6), rate="fast")
    assert not src.keep_newest  # every frame of a recording is measured
    src.open()
    t0 = time.time()
    frames = [src.read() for _ in range(6)]
    with pytest.raises(EndOfSource):
        src.read()
    src.close()
    assert all(img.shape == (SIZE[1], SIZE[0], 3) for _, img in frames)
    times = [t for t, _ in frames]
    assert times == sorted(times) and abs(times[0] - t0) < 1.0  # stamped at capture (epoch)


def test_video_file_real_rate_is_paced(tmp_path):
    src = VideoFileSource(write_video(tmp_path / "v.avi", n=6, fps=20.0), rate="real")
    assert src.keep_newest
    src.open()
    times = [src.read()[0] for _ in range(6)]
    src.close()
    assert 0.2 < times[-1] - times[0] < 0.4  # 5 intervals of 50 ms


def test_missing_and_garbage_files_say_which_file(tmp_path):
    missing = VideoFileSource(tmp_path / "nope.avi")
    with pytest.raises(SourceError, match=r"nope\.avi: no such video file") as err:
        missing.open()
    assert not err.value.permanent  # the file may yet appear: retried
    junk = tmp_path / "junk.avi"
    junk.write_bytes(np.random.default_rng(0).bytes(20000))
    with pytest.raises(SourceError, match=r"junk\.avi: cannot open as video"):
        VideoFileSource(junk).open()


def test_missing_device_and_refused_stream_fail_fast(tmp_path):
    with pytest.raises(SourceError, match="no such device") as err:
        DeviceSource("/dev/video97", (640, 480)).open()
    assert not err.value.permanent
    t0 = time.monotonic()
    with pytest.raises(SourceError, match="cannot open the stream"):
        StreamSource("rtsp://127.0.0.1:9/none").open()  # port 9: nothing listens
    assert time.monotonic() - t0 < 6.0


class QuietHandler(SimpleHTTPRequestHandler):
    def log_message(self, *args) -> None:
        pass


def test_http_stream_through_ffmpeg_reads_then_reports_the_break(tmp_path):
    write_video(tmp_path / "cam.avi", n=5)
    server = ThreadingHTTPServer(
        ("127.0.0.1", 0), functools.partial(QuietHandler, directory=str(tmp_path))
    )
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        src = StreamSource(f"http://127.0.0.1:{server.server_address[1]}/cam.avi")
        assert src.keep_newest  # a live stream: old frames are dropped, not queued
        src.open()
        shots = [src.read() for _ in range(5)]
        assert all(img.shape == (SIZE[1], SIZE[0], 3) for _, img in shots)
        with pytest.raises(SourceError, match="broke off"):
            src.read()  # the sender stopped: the worker reconnects
        src.close()
    finally:
        server.shutdown()
        server.server_close()


def test_sim_source_renders_the_camera_at_its_rate():
    src = SimSource("c2-p5", "drone-a", {"fps": "20"}, (936, 594), time.monotonic())
    src.open()
    t0 = time.monotonic()
    shots = [src.read() for _ in range(6)]
    dt = time.monotonic() - t0
    assert all(img.shape == (594, 936, 3) and img.dtype == np.uint8 for _, img in shots)
    assert 0.15 < dt < 0.6  # about 5 frame intervals of 50 ms
    src.close()


@pytest.mark.parametrize(
    ("scenario", "camera", "options", "words"),
    [
        ("nope", "drone-a", {}, "unknown scenario"),
        ("c2-p5", "cam-x", {}, "no camera 'cam-x'"),
        ("c2-p5", "drone-a", {"fps": "fast"}, "fps must be a number"),
        ("c2-p5", "drone-a", {"model": "vga"}, "unknown model"),
    ],
)
def test_sim_source_configuration_errors_are_permanent(scenario, camera, options, words):
    with pytest.raises(SourceError, match=words) as err:
        SimSource(scenario, camera, options, (936, 594), 0.0).open()
    assert err.value.permanent


def test_live_source_resolves_files_against_the_site_folder(tmp_path):
    src = live_source(
        parse_source("file:videos/a.avi?rate=fast"),
        tmp_path,
        camera_id="c",
        calib_size_px=SIZE,
    )
    assert isinstance(src, VideoFileSource)
    assert src.file.path == tmp_path / "videos" / "a.avi" and src.rate == "fast"
    forced = live_source(
        parse_source("file:a.avi?rate=fast"),
        tmp_path,
        camera_id="c",
        calib_size_px=SIZE,
        rate="real",
    )
    assert forced.rate == "real"


@pytest.mark.parametrize(
    ("image", "words"),
    [
        (None, "no image"),
        ("jpeg", "a str"),
        (np.zeros((120, 160, 3), np.float32), "dtype float32"),
        (np.zeros((120, 160, 2), np.uint8), "shape"),
        (np.zeros((240, 320, 3), np.uint8), "320x240 px but the calibration is for 160x120"),
    ],
)
def test_check_image_names_the_problem(image, words):
    assert words in check_image(image, SIZE)


def test_check_image_accepts_gray_and_bgr():
    assert check_image(np.zeros((120, 160), np.uint8), SIZE) is None
    assert check_image(np.zeros((120, 160, 3), np.uint8), SIZE) is None
