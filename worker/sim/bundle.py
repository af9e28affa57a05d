"""A bundle: one rendered scenario on disk - site, calibrations, one video per camera and the
ground truth - that the tracker can run on like a recording (docs/bundle.md)."""

from __future__ import annotations

import csv
import json
import math
import zlib
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from db.site import Camera, Pair, Site, parse_site, site_to_toml
from worker import software_version
from worker.calibration import Calibration
from worker.sim.render import CameraRenderer, MarkerSpec, Panel, Pose
from worker.sim.scenarios import (
    CAMERA_MODELS,
    DICTIONARY,
    LEG_RADIUS_M,
    QUIET_MODULES,
    SCENARIOS,
    CameraModel,
    CameraSpec,
    Layout,
    Trajectory,
    marker_centre_m,
    offset_m,
)

TRUTH_HEADER = ("t_s", "frame", "cone", "dx_m", "dy_m", "dz_m")
VIDEO_FOURCC = "MJPG"
VIDEO_QUALITY = 95
STEEL_BGR = (88, 92, 96)
TOPSIDE_BGR = (70, 74, 80)
CONE_BGR = (40, 120, 215)
LEG_DEPTH_M = 14.0  # how far down the jacket leg is drawn
COLUMN_HEIGHT_M = 10.0


def calibration_for(model: CameraModel, cam: CameraSpec) -> Calibration:
    K, dist = model.intrinsics(cam)
    return Calibration(
        K=K,
        dist=dist,
        width_px=model.width_px,
        height_px=model.height_px,
        rms_px=0.0,
        method=f"simulated ({model.name})",
    )


def frame_count(trajectory: Trajectory, fps: float, duration_s: float | None = None) -> int:
    """Frames at t = k / fps for k = 0 .. up to the (truncated) end of the procedure."""
    end_s = trajectory.duration_s if duration_s is None else min(duration_s, trajectory.duration_s)
    return math.floor(end_s * fps + 1e-9) + 1


def _marker_pose_at(
    layout: Layout, pair_id: str, which: str, mount: str, trajectory: Trajectory
) -> Callable[[float], Pose]:
    pair = layout.pair(pair_id)
    centre = marker_centre_m(layout.cone(pair.cone), pair, which)
    R = pair.marker_axes

    def pose_at(t_s: float) -> Pose:
        return Pose(centre + offset_m(trajectory.truth_array(np.array([t_s]))[0], mount, which), R)

    return pose_at


def scene_markers(layout: Layout, cam: CameraSpec, trajectory: Trajectory) -> list[MarkerSpec]:
    """Every marker of the layout as seen from `cam`'s still frame (vessel or jacket)."""
    out = []
    for p in layout.pairs:
        for which, marker_id in (("jacket", p.jacket_marker), ("topside", p.topside_marker)):
            pose_at = _marker_pose_at(layout, p.id, which, cam.mount, trajectory)
            out.append(MarkerSpec(marker_id, p.marker_size_m, pose_at, QUIET_MODULES))
    return out


def scene_panels(layout: Layout, cam: CameraSpec, trajectory: Trajectory) -> list[Panel]:
    """The camera's own leg, stabbing cone and topside column, facing it like its plates."""
    pair = layout.pair(cam.pair)
    cone = layout.cone(pair.cone)
    axis = np.array([cone.x_m, cone.y_m, 0.0])
    right = pair.marker_axes[:, 0]

    def quad(half_bottom_m: float, z_bottom: float, half_top_m: float, z_top: float) -> np.ndarray:
        up = np.array([0.0, 0.0, 1.0])
        return np.array(
            [
                axis - half_top_m * right + z_top * up,
                axis + half_top_m * right + z_top * up,
                axis + half_bottom_m * right + z_bottom * up,
                axis - half_bottom_m * right + z_bottom * up,
            ]
        )

    leg = quad(LEG_RADIUS_M, -LEG_DEPTH_M, LEG_RADIUS_M, 0.0)
    cone_q = quad(cone.d_min_m / 2, -cone.s_m, cone.d_max_m / 2, 0.0)
    column = quad(LEG_RADIUS_M, 0.0, LEG_RADIUS_M, COLUMN_HEIGHT_M)

    def moving(vertices: np.ndarray, which: str) -> Callable[[float], np.ndarray]:
        def at(t_s: float) -> np.ndarray:
            d = trajectory.truth_array(np.array([t_s]))[0]
            return vertices + offset_m(d, cam.mount, which)

        return at

    return [
        Panel(moving(leg, "jacket"), STEEL_BGR),
        Panel(moving(column, "topside"), TOPSIDE_BGR),
        Panel(moving(cone_q, "topside"), CONE_BGR),
    ]


def build_renderer(
    layout: Layout, cam: CameraSpec, trajectory: Trajectory, model: CameraModel, seed: int = 0
) -> CameraRenderer:
    return CameraRenderer(
        calibration_for(model, cam),
        Pose(np.asarray(cam.position_m, dtype=np.float64), cam.camera_axes),
        scene_markers(layout, cam, trajectory),
        dictionary=DICTIONARY,
        seed=zlib.crc32(f"{seed}:{cam.id}".encode()),
        panels=scene_panels(layout, cam, trajectory),
    )


def bundle_site(layout: Layout, name: str, path: Path) -> Site:
    pairs = tuple(
        Pair(p.id, p.cone, p.jacket_marker, p.topside_marker, p.marker_size_m, p.h_m)
        for p in layout.pairs
    )
    cameras = tuple(
        Camera(
            id=c.id,
            source=f"file:videos/{c.id}.avi",
            calibration=f"calib/{c.id}.json",
            pairs=(c.pair,),
            yaw_deg=c.yaw_deg,
            axes=c.axes,
        )
        for c in layout.cameras
    )
    return Site(name, DICTIONARY, path, layout.cones, pairs, cameras)


def _open_video(path: Path, fps: float, size_px: tuple[int, int]) -> cv2.VideoWriter:
    fourcc = cv2.VideoWriter_fourcc(*VIDEO_FOURCC)
    writer = cv2.VideoWriter(str(path), cv2.CAP_OPENCV_MJPEG, fourcc, fps, size_px)
    if not writer.isOpened():
        raise OSError(f"{path}: cannot open an {VIDEO_FOURCC} video writer")
    writer.set(cv2.VIDEOWRITER_PROP_QUALITY, VIDEO_QUALITY)
    return writer


def render_bundle(
    name: str,
    out_dir: Path,
    *,
    camera: str | CameraModel = "hd",
    fps: float = 30.0,
    speed_mps: float = 0.5,
    duration_s: float | None = None,
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
) -> Path:
    """Renders scenario `name` into out_dir (created) and returns out_dir."""
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario '{name}' (known: {', '.join(SCENARIOS)})")
    if isinstance(camera, str) and camera not in CAMERA_MODELS:
        raise ValueError(f"unknown camera model '{camera}' (known: {', '.join(CAMERA_MODELS)})")
    spec = SCENARIOS[name]
    model = CAMERA_MODELS[camera] if isinstance(camera, str) else camera
    layout = spec.layout
    trajectory = spec.trajectory(speed_mps)
    n_frames = frame_count(trajectory, fps, duration_s)
    out_dir = Path(out_dir)
    for sub in ("calib", "videos"):
        (out_dir / sub).mkdir(parents=True, exist_ok=True)

    for cam in layout.cameras:
        calibration_for(model, cam).save(out_dir / "calib" / f"{cam.id}.json")
    site_path = out_dir / "site.toml"
    site_path.write_text(site_to_toml(bundle_site(layout, f"sim {name}", site_path)))
    parse_site(site_path)

    size_px = (model.width_px, model.height_px)
    renderers = [build_renderer(layout, cam, trajectory, model, seed) for cam in layout.cameras]
    videos = [out_dir / "videos" / f"{c.id}.avi" for c in layout.cameras]
    writers = [_open_video(path, fps, size_px) for path in videos]
    times_s = np.arange(n_frames) / fps
    try:
        for k, t_s in enumerate(times_s):
            for renderer, writer in zip(renderers, writers, strict=True):
                writer.write(renderer.render(float(t_s)))
            if progress is not None:
                progress(k + 1, n_frames)
    finally:
        for writer in writers:
            writer.release()

    write_truth(out_dir / "truth.csv", times_s, trajectory, layout.monitored_cones())
    meta = bundle_metadata(name, layout, model, trajectory, fps, n_frames, seed, speed_mps)
    (out_dir / "bundle.json").write_text(json.dumps(meta, indent=1) + "\n")
    return out_dir


def write_truth(path: Path, times_s: np.ndarray, trajectory: Trajectory, cones) -> None:
    truth = trajectory.truth_array(times_s)
    with path.open("w", newline="") as f:
        out = csv.writer(f)
        out.writerow(TRUTH_HEADER)
        for k, (t_s, d) in enumerate(zip(times_s, truth, strict=True)):
            for cone in cones:
                out.writerow([f"{t_s:.6f}", k, cone, *(f"{v:.6f}" for v in d)])


def bundle_metadata(
    name: str,
    layout: Layout,
    model: CameraModel,
    trajectory: Trajectory,
    fps: float,
    n_frames: int,
    seed: int,
    speed_mps: float,
) -> dict:
    spec = SCENARIOS[name]
    return {
        "scenario": name,
        "description": spec.description,
        "configuration": spec.configuration,
        "procedure": spec.procedure,
        "fps": fps,
        "frame_count": n_frames,
        "duration_s": (n_frames - 1) / fps,
        "image_size_px": [model.width_px, model.height_px],
        "camera_model": model.name,
        "seed": seed,
        "speed_mps": speed_mps,
        "software": software_version(),
        "video": {"container": "avi", "fourcc": VIDEO_FOURCC, "quality": VIDEO_QUALITY},
        "waypoints_m": trajectory.waypoints_m.tolist(),
        "hold_dz_m": trajectory.dz_m,
        "cameras": {
            c.id: {
                "mount": c.mount,
                "pair": c.pair,
                "position_m": [round(float(v), 4) for v in c.position_m],
                "yaw_deg": c.yaw_deg,
                "pitch_deg": c.pitch_deg,
                "range_m": c.range_m,
            }
            for c in layout.cameras
        },
    }
