"""Speed of the live pipeline on one core: OpenCV's default full-frame detectMarkers beside the
tracking detector (worker.track) and the whole measurement, at 1920x1080 and 3840x2160.

Run from the checkout: `.venv/bin/python bench/speed.py` (about 4.5 minutes on two cores);
`--frames N` for N frames per resolution (240 at least, the default 300). Figures only, no
asserts; progress on stderr.

The scene is configuration 1, procedure 5, camera stern-a1 with a second pair (ids 90/94) beside
its own, so four markers are in view. Marker 94 leaves the view (turned away) for 2 s and comes
back 1.5 m aside (re-acquisition by the scan), marker 10 is hidden for a few frames
(re-acquisition in its crop), and a small marker 77 that the site does not know comes into view
(an alarm downstream). Frames are rendered into an MJPG video first, so the read+convert
baseline decodes real video.

Times are CPU time of this process (time.process_time: every thread of it, so a decoder's
helper threads count too), which other work on the machine does not inflate the way it does
wall time; on a core of its own a worker's wall time is the same.

Columns, ms per frame: read+convert (VideoCapture.read and cvtColor to gray); default full-frame
detectMarkers (DetectorParameters() as they come); the tracking detector (default TrackConfig)
and one whose crops run a single learned threshold window (faster, corners not identical); whole =
read+convert + measure, CameraMeasurer.measure with the default tracking detector in place of
its detector (pose and edge corners included).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from db.site import Pair
from worker.detect import Detection, detect, make_detector
from worker.edges import refine_detection
from worker.measure import CameraMeasurer
from worker.sim.bundle import bundle_site, calibration_for, scene_markers, scene_panels
from worker.sim.render import CameraRenderer, MarkerSpec, Pose
from worker.sim.scenarios import DICTIONARY, H_M, SCENARIOS, CameraModel, scaled_hd
from worker.track import TrackConfig, TrackingDetector

SCENARIO, CAMERA = "c1-p5", "stern-a1"
FPS = 30.0
SECOND_PAIR = ("x1", 90, 94)  # pair id, jacket and topside marker beside the camera's own
SECOND_PAIR_SHIFT_M = -3.0  # along the markers' x axis
UNKNOWN_ID = 77
UNKNOWN_SIZE_M = 0.3
HIDE_BRIEFLY = (10, 40, 46)  # marker, first and last+1 frame hidden: back in its crop
LEAVE = (94, 90, 150)  # marker, frames away; it comes back elsewhere
LEAVE_RETURN_SHIFT_M = np.array([1.5, -0.6, 0.0])  # in its own axes: back 1.5 m aside
UNKNOWN_FROM_FRAME = 200
TARGETS = {"1920x1080": 4.0, "3840x2160": 10.0}
BUDGET_MS = 100.0  # 10 Hz
CONFIGS = {
    "track": TrackConfig(),  # the default: crops with the detector's own threshold windows
    "track-1win": TrackConfig(verify_every_frames=15),  # crops with one learned window
}


def _away(pose: Pose) -> Pose:
    """The plate turned to face away: not drawn, not in the reference."""
    return Pose(pose.position_m, pose.R @ np.diag([1.0, -1.0, -1.0]))


def _hidden(
    spec: MarkerSpec, frames: tuple[int, int], after: np.ndarray | None = None
) -> MarkerSpec:
    first, end = frames

    def pose_at(t_s: float) -> Pose:
        k = round(t_s * FPS)
        pose = spec.pose_at(t_s)
        if first <= k < end:
            return _away(pose)
        if after is not None and k >= end:
            return Pose(pose.position_m + pose.R @ after, pose.R)
        return pose

    return MarkerSpec(spec.id, spec.size_m, pose_at, spec.quiet_modules)


def scene(model: CameraModel) -> tuple[CameraRenderer, CameraMeasurer]:
    """The renderer of the four-marker scene and a CameraMeasurer for its two pairs."""
    spec = SCENARIOS[SCENARIO]
    layout, motion = spec.layout, spec.motion()
    cam = next(c for c in layout.cameras if c.id == CAMERA)
    pair = layout.pair(cam.pair)
    shift = pair.marker_axes[:, 0] * SECOND_PAIR_SHIFT_M
    own = {pair.jacket_marker: SECOND_PAIR[1], pair.topside_marker: SECOND_PAIR[2]}
    markers = []
    for m in scene_markers(layout, cam, motion):
        markers.append(m)
        if m.id in own:

            def moved(t_s: float, m=m) -> Pose:
                pose = m.pose_at(t_s)
                return Pose(pose.position_m + shift, pose.R)

            markers.append(MarkerSpec(own[m.id], m.size_m, moved, m.quiet_modules))
            if m.id == pair.jacket_marker:

                def unknown(t_s: float, m=m) -> Pose:
                    pose = m.pose_at(t_s)
                    p = pose.position_m + pose.R @ np.array([1.2, -0.2, 0.0])
                    return Pose(p, pose.R) if t_s * FPS >= UNKNOWN_FROM_FRAME - 0.5 else _away(pose)

                markers.append(MarkerSpec(UNKNOWN_ID, UNKNOWN_SIZE_M, unknown, m.quiet_modules))
    marker_id, first, end = HIDE_BRIEFLY
    leave_id, leave_first, leave_end = LEAVE
    markers = [
        _hidden(m, (first, end))
        if m.id == marker_id
        else _hidden(m, (leave_first, leave_end), LEAVE_RETURN_SHIFT_M)
        if m.id == leave_id
        else m
        for m in markers
    ]
    calibration = calibration_for(model, cam)
    renderer = CameraRenderer(
        calibration,
        Pose(np.asarray(cam.position_m, dtype=np.float64), cam.camera_axes),
        markers,
        dictionary=DICTIONARY,
        seed=7,
        panels=scene_panels(layout, cam, motion),
    )
    site = bundle_site(layout, "bench speed", Path("bench-speed-site.toml"))
    pair_id, jacket, topside = SECOND_PAIR
    second = Pair(pair_id, pair.cone, jacket, topside, pair.marker_size_m, H_M)
    camera = dataclasses.replace(site.camera(CAMERA), pairs=(cam.pair, pair_id))
    others = tuple(c for c in site.cameras if c.id != CAMERA)
    site = dataclasses.replace(site, pairs=(*site.pairs, second), cameras=(camera, *others))
    measurer = CameraMeasurer(site, camera, calibration)
    measurer.detector = TrackingDetector(
        make_detector(site.dictionary), measurer.expected_ids, CONFIGS["track"]
    )
    return renderer, measurer


def render_video(renderer: CameraRenderer, path: Path, n_frames: int) -> None:
    fourcc = cv2.VideoWriter_fourcc(*"MJPG")
    writer = cv2.VideoWriter(str(path), cv2.CAP_OPENCV_MJPEG, fourcc, FPS, renderer.size_px)
    if not writer.isOpened():
        raise OSError(f"{path}: cannot open an MJPG video writer")
    writer.set(cv2.VIDEOWRITER_PROP_QUALITY, 95)
    try:
        for k in range(n_frames):
            writer.write(renderer.render(k / FPS))
    finally:
        writer.release()


@dataclass
class Run:
    """Per-frame times (ms) of one resolution, and what the tracker found when."""

    size: str
    ms: dict[str, list[float]]
    corner_diff_px: dict[str, float]
    edges_diff_px: dict[str, float]  # the same after worker.edges (CameraMeasurer's default)
    id_mismatch_frames: dict[str, int]
    first_seen: dict[str, dict[int, int]]  # detector -> marker id -> first frame after events
    latency_frames: int
    big_side_px: float


def _timed(f: Callable[..., object], *args: object) -> tuple[object, float]:
    t0 = time.process_time()
    out = f(*args)
    return out, 1e3 * (time.process_time() - t0)


def run(model: CameraModel, n_frames: int, workdir: Path) -> Run:
    size = f"{model.width_px}x{model.height_px}"
    print(f"{size}: rendering {n_frames} frames", file=sys.stderr)
    renderer, measurer = scene(model)
    video = workdir / f"{size}.avi"
    render_video(renderer, video, n_frames)
    default = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_ARUCO_MIP_36h12),
        cv2.aruco.DetectorParameters(),
    )
    reference = make_detector(DICTIONARY)
    expected = measurer.expected_ids
    trackers = {
        name: TrackingDetector(make_detector(DICTIONARY), expected, cfg)
        for name, cfg in CONFIGS.items()
    }
    names = ["read+convert", "full default", *trackers, "measure (track)", "whole (track)"]
    ms: dict[str, list[float]] = {n: [] for n in names}
    diff = {n: 0.0 for n in trackers}
    edges_diff = {n: 0.0 for n in trackers}
    K, dist, modules = measurer.calibration.K, measurer.calibration.dist, measurer.module_count

    def edges(image: np.ndarray, dets: list[Detection]) -> list[Detection]:
        return [refine_detection(image, d, K, dist, modules) for d in dets]

    mismatch = {n: 0 for n in trackers}
    events = {HIDE_BRIEFLY[0]: HIDE_BRIEFLY[2], LEAVE[0]: LEAVE[2], UNKNOWN_ID: UNKNOWN_FROM_FRAME}
    first_seen: dict[str, dict[int, int]] = {n: {} for n in [*trackers, "full"]}
    cap = cv2.VideoCapture(str(video))
    print(f"{size}: timing", file=sys.stderr)
    for k in range(n_frames):
        t0 = time.process_time()
        ok, frame = cap.read()
        if not ok:
            raise OSError(f"{video}: frame {k} cannot be read")
        gray = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        read_ms = 1e3 * (time.process_time() - t0)
        ms["read+convert"].append(read_ms)
        _, t = _timed(default.detectMarkers, gray)
        ms["full default"].append(t)
        truth = detect(reference, gray)
        truth_edges = edges(gray, truth)
        _note(first_seen["full"], truth, events, k)
        for name, tracker in trackers.items():
            got, t = _timed(tracker.detect, gray)
            ms[name].append(t)
            _note(first_seen[name], got, events, k)
            if [d.marker_id for d in got] != [d.marker_id for d in truth]:
                mismatch[name] += 1
                continue
            for a, b in zip(got, truth, strict=True):
                diff[name] = max(diff[name], float(np.abs(a.corners_px - b.corners_px).max()))
            for a, b in zip(edges(gray, got), truth_edges, strict=True):
                if a.refined and b.refined:
                    gap = float(np.abs(a.corners_px - b.corners_px).max())
                    edges_diff[name] = max(edges_diff[name], gap)
        _, t = _timed(measurer.measure, gray, k / FPS, k)
        ms["measure (track)"].append(t)
        ms["whole (track)"].append(read_ms + t)
    cap.release()
    any_tracker = next(iter(trackers.values()))
    return Run(
        size,
        ms,
        diff,
        edges_diff,
        mismatch,
        first_seen,
        any_tracker.latency_frames,
        any_tracker.big_side_px,
    )


def _note(first: dict[int, int], dets, events: dict[int, int], k: int) -> None:
    """The first frame at or after each marker's event (back in view) that it is reported."""
    for d in dets:
        if d.marker_id in events and k >= events[d.marker_id] and d.marker_id not in first:
            first[d.marker_id] = k


def report(r: Run) -> None:
    print(f"\n== {r.size}, {len(r.ms['full default'])} frames, one OpenCV thread ==")
    print(f"{'ms per frame':<16}{'p50':>8}{'p99':>8}{'mean':>8}{'max':>8}")
    for name, values in r.ms.items():
        v = np.array(values)
        p50, p99 = np.percentile(v, 50), np.percentile(v, 99)
        print(f"{name:<16}{p50:8.2f}{p99:8.2f}{v.mean():8.2f}{v.max():8.2f}")
    full = np.array(r.ms["full default"])
    target = TARGETS.get(r.size)
    for name in CONFIGS:
        v = np.array(r.ms[name])
        ratio_mean, ratio_p50 = full.mean() / v.mean(), np.median(full) / np.median(v)
        verdict = "" if target is None else f" target {target:.0f}x: "
        verdict += "" if target is None else ("holds" if ratio_mean >= target else "MISSED")
        print(
            f"{name}: {ratio_mean:.1f}x faster (mean), {ratio_p50:.1f}x (p50);{verdict}; "
            f"corners vs full-frame detect max {r.corner_diff_px[name]:.4f} px "
            f"({r.edges_diff_px[name]:.4f} px after worker.edges), "
            f"frames with other ids {r.id_mismatch_frames[name]} (the unknown id's latency)"
        )
    whole = np.array(r.ms["whole (track)"])
    worst = whole.max()
    verdict = "holds" if worst < BUDGET_MS else "MISSED"
    print(
        f"whole measurement: worst frame {worst:.1f} ms = {1e3 / worst:.1f} Hz; "
        f"10 Hz on every frame: {verdict}"
    )
    leave_id, leave_first, back = LEAVE
    hide_id, hide_first, shown = HIDE_BRIEFLY
    searching = [*range(hide_first, shown + 2), *range(leave_first, back + 2)]
    worst = {name: max(r.ms[name][k] for k in searching) for name in [*CONFIGS, "whole (track)"]}
    print(
        "while a marker is missing or re-acquired (frames "
        f"{hide_first}-{shown + 1}, {leave_first}-{back + 1}), worst frame: "
        + ", ".join(f"{name} {ms:.1f} ms" for name, ms in worst.items())
    )
    print(
        f"scan: whole frame covered every {r.latency_frames} frames (the latency bound for an "
        f"unknown id); a missing expected marker back at about its last size, or any marker "
        f">= {r.big_side_px:.0f} px while one is missing, is found on its first frame back"
    )
    for name, first in r.first_seen.items():
        late = {
            f"{hide_id} (hidden, back in place)": first.get(hide_id, -1) - shown,
            f"{leave_id} (left, back elsewhere)": first.get(leave_id, -1) - back,
            f"{UNKNOWN_ID} (unknown id)": first.get(UNKNOWN_ID, -1) - UNKNOWN_FROM_FRAME,
        }
        text = ", ".join(f"{k} +{v}" if v >= 0 else f"{k} never" for k, v in late.items())
        print(f"  first reported, frames after it is back in view, {name}: {text}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=300, help="frames per resolution (30 fps)")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    n_frames = max(args.frames, UNKNOWN_FROM_FRAME + 40)
    with tempfile.TemporaryDirectory() as tmp:
        for model in (scaled_hd(1920, 1080), scaled_hd(3840, 2160)):
            report(run(model, n_frames, Path(tmp)))


if __name__ == "__main__":
    main()
