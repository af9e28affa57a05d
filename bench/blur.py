"""Corners under motion blur (issue 16, the murky scene): the edge fit against the whole pattern's
fit, by blur length and direction, on the three murky scenes' cameras.

`.venv/bin/python bench/blur.py [--lengths 0,4,7,10,13,15] [--scenes a,b,c]` renders each scene's
two cameras (55 px markers 43-47 degrees off their normal, three lenses and backdrops) sharp at
three moments, then blurs each frame along a line (the length in the frame's px, at three
directions), defocuses it (0.5 px), darkens it to 0.3 with noise 4 and compresses it (JPEG 70),
as the murky scenes do. Each marker starts from its true corners 1 px off (ArUco's are 1-3.5 px
off under such blur) and is refined by worker.edges, then by worker.patternfit from the edge
corners; and, as the measurer decides (worker.measure.pattern_corners), which corners it takes.
Printed: the mean and worst corner error (px) of each, the share the measurer fitted, the edge
width it read, and the pattern fit's CPU time per marker (one BLAS thread, one OpenCV thread).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: see console/cli/__init__.py

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from worker.detect import Detection, get_dictionary, to_gray  # noqa: E402
from worker.edges import refine_detections  # noqa: E402
from worker.measure import pattern_corners  # noqa: E402
from worker.patternfit import blur_estimate, fit_pattern, marker_template  # noqa: E402
from worker.sim.bundle import build_renderer, scenario_model  # noqa: E402
from worker.sim.effects import line_kernel  # noqa: E402
from worker.sim.scenarios import DICTIONARY, SCENARIOS  # noqa: E402

ANGLES_DEG = (20.0, 65.0, 110.0)
MOMENTS_S = (0.0, 5.0, 10.0)


def _murky(image: np.ndarray, length_px: float, angle_deg: float, rng) -> np.ndarray:
    out = image.astype(np.float32)
    kernel = line_kernel(length_px, angle_deg)
    if kernel is not None:
        out = cv2.filter2D(out, -1, kernel)
    out = cv2.GaussianBlur(out, (0, 0), 0.5)
    out = np.clip(0.3 * out + rng.normal(0.0, 4.0, out.shape), 0, 255).astype(np.uint8)
    _ok, jpeg = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, 70])
    return to_gray(cv2.imdecode(jpeg, cv2.IMREAD_COLOR))


def _error_px(found: np.ndarray, true: np.ndarray) -> float:
    return float(np.linalg.norm(found - true, axis=1).mean())


def run(lengths: list[float], scenes: list[str]) -> None:
    cv2.setNumThreads(1)
    dictionary = get_dictionary(DICTIONARY)
    templates: dict[int, np.ndarray] = {}

    def template(i: int) -> np.ndarray:
        if i not in templates:
            templates[i] = marker_template(dictionary, i)
        return templates[i]

    frames = []  # (scene, sharp image, true corners, renderer)
    for suffix in scenes:
        spec = SCENARIOS[f"c1-p3-murk-{suffix}"]
        model = scenario_model(spec)
        for cam in spec.layout.cameras:
            renderer = build_renderer(
                spec.layout, cam, spec.motion(), model, seed=11, noise_sigma=0.0
            )
            for t_s in MOMENTS_S:
                frames.append(
                    (suffix, renderer.render(t_s), renderer.marker_corners_px(t_s), renderer)
                )
    print(
        f"{len(frames)} frames: murky scenes {', '.join(scenes)}, their two cameras, "
        f"{len(MOMENTS_S)} moments; blur directions {', '.join(f'{a:g}' for a in ANGLES_DEG)} deg"
    )
    print(
        f"{'blur px':>7} {'markers':>7}  {'start':>11}  {'edges':>11}  {'pattern':>11}  "
        f"{'measurer':>11}  {'fitted':>6}  {'edge width px':>13}  {'fit ms':>6}"
    )
    for length in lengths:
        rng = np.random.default_rng(round(10 * length))
        errors: dict[str, list[float]] = {k: [] for k in ("start", "edges", "pattern", "measurer")}
        fitted, widths, cpu = 0, [], []
        for k, (_suffix, sharp, truth, renderer) in enumerate(frames):
            gray = _murky(sharp, length, ANGLES_DEG[k % len(ANGLES_DEG)], rng)
            for marker_id, true in truth.items():
                start = Detection(marker_id, true + rng.normal(0.0, 1.0, true.shape))
                edge = refine_detections(gray, [start], renderer.K, renderer.dist)[0]
                errors["start"].append(_error_px(start.corners_px, true))
                errors["edges"].append(_error_px(edge.corners_px, true))
                widths.append(edge.edge_width_px if edge.refined else np.nan)
                estimate = blur_estimate(gray, edge.corners_px)
                t0 = time.process_time()
                fit = None
                if estimate is not None:
                    fit = fit_pattern(gray, edge.corners_px, template(marker_id), estimate[1], 6.0)
                cpu.append(time.process_time() - t0)
                errors["pattern"].append(_error_px(fit.corners_px, true) if fit else np.nan)
                taken = pattern_corners(gray, [start], [edge], template, 8)[0]
                fitted += taken.blurred
                errors["measurer"].append(_error_px(taken.corners_px, true))
        cells = "  ".join(f"{np.nanmean(v):5.3f}/{np.nanmax(v):5.3f}" for v in errors.values())
        n = len(errors["start"])
        print(
            f"{length:7.1f} {n:7d}  {cells}  {100.0 * fitted / n:5.0f}%  "
            f"{np.nanmedian(widths):6.1f} [{np.nanmin(widths):.1f}-{np.nanmax(widths):.1f}]  "
            f"{1000.0 * np.mean(cpu):6.1f}"
        )
    print("errors: mean / worst corner error over the markers, px; fitted: the measurer's share")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--lengths", default="0,4,7,10,13,15", help="blur lengths, px, comma-separated")
    p.add_argument("--scenes", default="a,b,c", help="which murky scenes (a, b, c)")
    args = p.parse_args()
    lengths = [float(x) for x in args.lengths.split(",") if x.strip()]
    scenes = [x.strip() for x in args.scenes.split(",") if x.strip()]
    bad = [s for s in scenes if f"c1-p3-murk-{s}" not in SCENARIOS]
    if bad:
        p.error(f"--scenes: no murky scene {', '.join(bad)} (known: a, b, c)")
    run(lengths, scenes)


if __name__ == "__main__":
    main()
