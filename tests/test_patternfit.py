"""Corners from the whole known pattern under motion blur past a module, and a marker held where
it was when a cable hides it from the detector (issue 16, the murky scene)."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.test_measure import CALIB, SITE, facing, render
from worker.detect import Detection, detect, get_dictionary, make_detector, to_gray
from worker.edges import refine_detections
from worker.measure import HOLD_S, CameraMeasurer, pattern_corners
from worker.patternfit import blur_estimate, fit_pattern, marker_template
from worker.sim.bundle import (
    build_renderer,
    bundle_site,
    calibration_for,
    scenario_model,
    truth_at,
)
from worker.sim.effects import line_kernel
from worker.sim.render import MarkerSpec
from worker.sim.scenarios import DICTIONARY, SCENARIOS

DICT = get_dictionary(DICTIONARY)


def murky_frames(
    blur_px: float,
    angle_deg: float,
    seed: int,
    with_camera: bool = False,
    times_s: tuple[float, ...] = (0.0, 6.0),
):
    """The murky scene's two cameras (55 px markers 45 degrees off their normal, a 936 x 594
    lens with barrel distortion) at two moments, blurred blur_px along angle_deg, defocused,
    in low light with noise 4, JPEG 70: (gray, the markers' true corners, renderer) each, and
    with_camera the camera and the moment too."""
    spec = SCENARIOS["c1-p3-murk-a"]
    model = scenario_model(spec)
    rng = np.random.default_rng(seed)
    for cam in spec.layout.cameras:
        renderer = build_renderer(spec.layout, cam, spec.motion(), model, seed=seed, noise_sigma=0)
        for t_s in times_s:
            image = renderer.render(t_s).astype(np.float32)
            image = cv2.filter2D(image, -1, line_kernel(blur_px, angle_deg))
            image = cv2.GaussianBlur(image, (0, 0), 0.5)
            image = np.clip(0.3 * image + rng.normal(0.0, 4.0, image.shape), 0, 255)
            _ok, jpeg = cv2.imencode(".jpg", image.astype(np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 70])
            gray = to_gray(cv2.imdecode(jpeg, cv2.IMREAD_COLOR))
            truth = renderer.marker_corners_px(t_s)
            yield (gray, truth, renderer, cam, t_s) if with_camera else (gray, truth, renderer)


def corner_error_px(found: np.ndarray, true: np.ndarray) -> float:
    return float(np.linalg.norm(found - true, axis=1).mean())


@pytest.mark.parametrize(("blur_px", "angle_deg"), [(11.0, 20.0), (14.0, 80.0)])
def test_a_marker_blurred_past_a_module_takes_its_corners_from_its_pattern(blur_px, angle_deg):
    """A 11-14 px blur on markers of 7 px modules: the edge corners sit about a pixel or more
    off (measured 0.9-2.7 px), the pattern's fit within 0.35 px (measured 0.1-0.3), from the
    same starting corners (the true ones 1 px off, as ArUco's are under such a blur)."""
    rng = np.random.default_rng(7)
    edges, fitted = [], []
    for gray, truth, renderer in murky_frames(blur_px, angle_deg, seed=5):
        for marker_id, true in truth.items():
            start = Detection(marker_id, true + rng.normal(0.0, 1.0, true.shape))
            refined = refine_detections(gray, [start], renderer.K, renderer.dist)
            out = pattern_corners(gray, [start], refined, lambda i: marker_template(DICT, i), 8)
            assert out[0].blurred, (marker_id, refined[0].edge_width_px)
            edges.append(corner_error_px(refined[0].corners_px, true))
            fitted.append(corner_error_px(out[0].corners_px, true))
    assert len(fitted) == 8
    assert np.mean(edges) > 0.6, edges
    assert np.mean(fitted) < 0.35 and max(fitted) < 0.6, fitted
    assert np.mean(fitted) < 0.4 * np.mean(edges)


def test_a_sharp_marker_keeps_its_edge_corners():
    """Under a 2 px blur the edges are good (0.1 px) and cheaper: the pattern is not fitted."""
    rng = np.random.default_rng(8)
    for gray, truth, renderer in murky_frames(2.0, 20.0, seed=6):
        for marker_id, true in truth.items():
            start = Detection(marker_id, true + rng.normal(0.0, 0.5, true.shape))
            refined = refine_detections(gray, [start], renderer.K, renderer.dist)
            assert refined[0].refined
            out = pattern_corners(gray, [start], refined, lambda i: marker_template(DICT, i), 8)
            assert out == refined
            assert corner_error_px(out[0].corners_px, true) < 0.25


def test_the_fit_leaves_a_marker_off_the_frame_or_without_contrast_alone():
    gray = np.full((200, 200), 128, np.uint8)
    corners = np.array([[150.0, 150.0], [210.0, 150.0], [210.0, 210.0], [150.0, 210.0]])
    assert fit_pattern(gray, corners, marker_template(DICT, 3), np.eye(2), 3.0) is None
    assert blur_estimate(gray, corners - 100.0) is None  # flat grey: no contrast


def cable(frame: np.ndarray, corners: np.ndarray, width_px: int) -> np.ndarray:
    """A dark cable drawn diagonally across a marker and beyond."""
    out = frame.copy()
    a, b = (
        corners[0] - 0.3 * (corners[2] - corners[0]),
        corners[2] + 0.3 * (corners[2] - corners[0]),
    )
    cv2.line(out, tuple(int(v) for v in a), tuple(int(v) for v in b), (25, 25, 25), width_px)
    return out


def test_a_marker_behind_a_cable_is_held_where_it_was_and_one_gone_is_not():
    """The topside marker of a pair is hidden from the detector by a cable across it: the
    measurer fits its pattern where it was a frame ago, and the pair's offset is measured
    (H:1) within 5 mm of the one before; painted out, or HOLD_S after it was last detected, it
    is not held."""
    markers = [MarkerSpec(1, 0.6, facing(-0.5, 0.0)), MarkerSpec(2, 0.6, facing(-0.3, 1.8))]
    frame = render(markers)
    measurer = CameraMeasurer(SITE, SITE.cameras[0], CALIB)
    first = measurer.measure(frame, 0.0, 0)
    assert [m.pair for m in first.pairs] == ["A1"]
    topside = next(d for d in first.detections if d.marker_id == 2).corners_px
    side_px = float(np.linalg.norm(topside[1] - topside[0]))
    hidden = cable(frame, topside, max(3, round(side_px / 7)))
    assert 2 not in {d.marker_id for d in detect(make_detector(SITE.dictionary), to_gray(hidden))}

    held = measurer.measure(hidden, 0.1, 1)
    assert [m.pair for m in held.pairs] == ["A1"]
    assert " H:1 " in held.pairs[0].solution
    assert np.abs(held.pairs[0].offset_m - first.pairs[0].offset_m).max() < 0.005

    painted = frame.copy()
    box = np.round(topside).astype(np.int32)
    x0, y0 = box.min(axis=0) - round(side_px / 8)
    x1, y1 = box.max(axis=0) + round(side_px / 8)
    painted[y0:y1, x0:x1] = frame[y0 - (y1 - y0) - 5 : y0 - 5, x0:x1]  # the backdrop above it
    assert measurer.measure(painted, 0.2, 2).pairs == []

    late = CameraMeasurer(SITE, SITE.cameras[0], CALIB)
    late.measure(frame, 0.0, 0)
    assert late.measure(hidden, HOLD_S + 0.1, 30).pairs == []


def test_the_murky_scenes_pairs_measured_through_a_long_blur():
    """The measurer on the murky scene's two cameras: a frame under a 4 px blur, then one under
    13 px (two of the 55 px markers' modules) a frame later, in which ArUco finds none or one of
    the two markers. With the edges alone the pair is lost; here the markers are found where they
    were and fitted whole (B:2, H:1 or 2), each pair within 60 mm of the truth (measured
    15-44 mm)."""
    spec = SCENARIOS["c1-p3-murk-a"]
    site = bundle_site(spec.layout, "murky", Path("murky.toml"))
    model = scenario_model(spec)
    cone = [c.name for c in spec.layout.cones].index(spec.layout.pairs[0].cone)
    starts_s = (0.0, 6.0)
    later_s = tuple(t + 1.0 / 15.0 for t in starts_s)
    first = murky_frames(4.0, 20.0, seed=9, with_camera=True, times_s=starts_s)
    second = murky_frames(13.0, 20.0, seed=9, with_camera=True, times_s=later_s)
    errors, lost = [], 0
    for (gray0, _, _, cam, t0), (gray1, _, _, _, t1) in zip(first, second, strict=True):
        truth = truth_at(np.array([t1]), spec.motion(), spec.layout)[0][0, cone]
        calibration = calibration_for(model, cam)
        for corners in ("edges", "edges-only"):
            measurer = CameraMeasurer(site, site.camera(cam.id), calibration, corners=corners)
            assert len(measurer.measure(gray0, t0, 0).pairs) == 1
            pairs = measurer.measure(gray1, t1, 1).pairs
            if corners == "edges-only":
                lost += not pairs
                continue
            (pair,) = pairs
            assert " B:2 H:" in pair.solution, pair.solution
            errors.append(np.abs(pair.offset_m - truth).max())
    assert len(errors) == 4 and max(errors) < 0.060, errors
    assert lost == 4


def test_a_marker_seen_twice_is_never_held():
    """Id 2 seen twice (a second plate, a reflection): neither copy is measured, and when a
    cable then hides both from the detector neither is held where it was (which one would it
    be?): no pair. (Before: the last copy listed was held and the pair read 1.5 m out.)"""
    frame = render(
        [
            MarkerSpec(1, 0.6, facing(-0.5, 0.0)),
            MarkerSpec(2, 0.6, facing(-0.3, 1.8)),
            MarkerSpec(2, 0.6, facing(1.2, 1.6)),
        ]
    )
    measurer = CameraMeasurer(SITE, SITE.cameras[0], CALIB)
    first = measurer.measure(frame, 0.0, 0)
    assert first.duplicate_ids == [2] and first.pairs == []
    hidden = frame
    for d in first.detections:
        if d.marker_id == 2:
            hidden = cable(hidden, d.corners_px, 7)
    assert 2 not in {d.marker_id for d in detect(make_detector(SITE.dictionary), to_gray(hidden))}
    assert measurer.measure(hidden, 0.1, 1).pairs == []


def test_the_hub_does_not_read_a_held_pairs_sigma_as_a_small_marker():
    """A held pair reports its sigma widened for the hold (HELD_COV_SCALE): the hub's marker-size
    figures (the marker-small rule's) take the detected pairs only."""
    from console.hub.cameras import CameraView
    from worker.measure import HELD_COV_SCALE
    from worker.protocol import WireMeasurement

    def wire(solution: str, cov_scale: float) -> WireMeasurement:
        cov = np.diag([1e-4, 4e-4, 1e-4]) * cov_scale
        return WireMeasurement(
            0.0, 0, "cam", "A1", "A", np.zeros(3), cov, 0.1, 50.0, 52.0, solution
        )

    view = CameraView()
    view.pair_seen(wire("J:clear W:clear/0 S:clear/0 E:2/2 M:1/1+1/1", 1.0), 10.0)
    before = view.pairs["A1"]
    view.pair_seen(
        wire("J:clear W:clear/0 S:clear/0 B:1 H:1 E:2/2 M:1/1+1/1", HELD_COV_SCALE), 10.1
    )
    assert view.pairs["A1"] == before
    view.pair_seen(wire("J:clear W:clear/0 S:clear/0 E:2/2 M:1/1+1/1", 1.0), 10.2)
    assert view.pairs["A1"][3] == 10.2 and view.pairs["A1"][1] == before[1]


def test_corners_that_are_no_numbers_give_no_fit_and_no_exception():
    """A hostile or broken detection (NaN, collapsed, far off the frame) is no fit, never an
    exception out of the measurer's hot path (found by fuzzing: NaN corners raised)."""
    gray = (np.random.default_rng(3).random((200, 300)) * 255).astype(np.uint8)
    square = np.array([[100.0, 60.0], [160.0, 60.0], [160.0, 120.0], [100.0, 120.0]])
    nan = square.copy()
    nan[0, 0] = np.nan
    collapsed = np.full((4, 2), 100.0)
    template = marker_template(DICT, 3)
    for corners in (nan, collapsed, square + 1e6):
        assert blur_estimate(gray, corners) is None or corners is collapsed
        assert fit_pattern(gray, corners, template, np.eye(2), 5.0) is None
