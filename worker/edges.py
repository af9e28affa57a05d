"""Marker corners from the marker's four outer edges, for accuracy beyond ArUco's SUBPIX.

cornerSubPix is made for chessboard X-corners; on the L-shaped outer corner of a black square it
settles about 0.15 px inside the true corner (measured on rendered and on pixel-exact markers).
That bias shrinks every marker, so ranges read long and offsets scale with them. Here each edge is
located where the intensity profile across it is steepest, at many points along it; a straight
line is fitted through them in undistorted coordinates (edges are straight only there), and the
corners are the intersections of adjacent lines, distorted back into the image.
"""

from __future__ import annotations

import cv2
import numpy as np

from worker.detect import Detection

SAMPLES_PER_EDGE = 24
END_MARGIN = 0.12  # fraction of each edge left out at both ends, away from the corner blur
# Each profile across an edge: this many samples over twice the marker's reach (at most
# MAX_REACH_PX), so MAX_STEP_PX apart at the most and finer on small markers. One count for all
# markers lets a frame's markers be sampled and fitted together, in one set of array operations.
MAX_REACH_PX = 6.0
MAX_STEP_PX = 0.25
SAMPLES_ACROSS = round(2 * MAX_REACH_PX / MAX_STEP_PX) + 1
# Edge points off the fitted line by more than 3 robust sigmas are dropped; in normalised image
# coordinates, so this floor (about 0.05 px at f = 1000 px) keeps clean edges whole.
OUTLIER_FLOOR = 5e-5
_ALONG = np.linspace(END_MARGIN, 1 - END_MARGIN, SAMPLES_PER_EDGE)  # where the profiles sit
_ACROSS = np.linspace(-1.0, 1.0, SAMPLES_ACROSS)  # a profile's samples, in reaches
MAX_MOVE_PX = 2.0
MAX_MOVE_MODULES = 0.6
EXTRA_PASSES = 2  # at most, for markers whose corners moved more than SETTLED_PX in the last
SETTLED_PX = 0.05
EXTRA_PASS_FROM_PX = 1.0
_NEXT = [1, 2, 3, 0]  # corner i + 1 (np.roll(c, -1, axis=1), cheaper)
_PREV = [3, 0, 1, 2]  # corner i - 1


def _normalised(points_px: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 1, 2)
    return cv2.undistortPoints(pts, K, dist).reshape(-1, 2)


def _distort(normalised: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    obj = np.column_stack([normalised, np.ones(len(normalised))]).astype(np.float64)
    img, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), K, dist)
    return img.reshape(-1, 2)


def _corners_from_edges(
    gray: np.ndarray, c: np.ndarray, K: np.ndarray, dist: np.ndarray, reach_px: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The corners (m, 4, 2) of m markers from their edges (reach_px per edge, (4m,)), which
    markers gave them (m,), and each marker's widest edge, px (m,; edgefit.edge_points)."""
    from worker import edgefit  # numba: imported by the first refinement, not by every command

    m = len(c)
    map_x, map_y, base, normal = edgefit.profile_grid(c, reach_px, _ALONG, _ACROSS)
    profile = cv2.remap(gray, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    points_px, keep, width = edgefit.edge_points(profile, base, normal, reach_px)
    points = np.zeros_like(points_px)  # lines are straight in undistorted coordinates
    points[keep] = _normalised(points_px[keep], K, dist)
    corners, ok = edgefit.fit_corners(points, keep, SAMPLES_PER_EDGE // 2, OUTLIER_FLOOR)
    widest = np.nan_to_num(width.reshape(m, 4), nan=np.inf).max(axis=1)
    return _distort(corners.reshape(-1, 2), K, dist).reshape(m, 4, 2), ok, widest


def _reach_px(c: np.ndarray, module_count: int) -> np.ndarray:
    """How far each edge's profiles reach either side of it, px (4m,), edge 4 i + j of marker i
    running from corner j to j + 1: inside the black border and the white quiet zone, a module
    wide each, measured across that edge. A marker seen obliquely has narrower modules across
    its foreshortened sides (45 degrees off its normal: 0.7 of the others); one reach per marker
    from its mean side let those edges' profiles run into the data bits and past the quiet zone,
    their plateaus then read off the wrong levels and the edges failed or shifted."""
    v = c[:, _NEXT] - c  # edge j: corner j -> j + 1, (m, 4, 2)
    length = np.maximum(np.linalg.norm(v, axis=2), 1e-9)
    normal = np.stack([-v[..., 1], v[..., 0]], axis=2) / length[..., None]
    before = v[:, _PREV]  # edge j - 1 ends at corner j
    after = v[:, _NEXT]  # edge j + 1 starts at corner j + 1
    across = 0.5 * (np.abs((before * normal).sum(axis=2)) + np.abs((after * normal).sum(axis=2)))
    return np.clip(0.8 * across / module_count, 1.0, MAX_REACH_PX).reshape(-1)


def refine_many(
    gray: np.ndarray,
    corners_px: np.ndarray,
    K: np.ndarray,
    dist: np.ndarray,
    module_count: int = 8,
    passes: int = 2,
) -> tuple[np.ndarray, np.ndarray]:
    """The corners (m, 4, 2) of m markers refined from their four outer edges, which were (m,),
    and each one's widest edge transition, px (m,; 0 if never fitted): a marker whose edges
    fail keeps its input corners. All in one set of array operations
    a pass (about the cost of one marker).

    module_count: modules across the marker, its bits and the black border (8 for 6x6).

    A second pass re-centres the profiles on the edges found by the first: a profile that sits
    off-centre on a blurred edge sees one plateau less well than the other.
    """
    c = np.asarray(corners_px, dtype=np.float64).reshape(-1, 4, 2)
    reach = _reach_px(c, module_count)
    # How far the edges may move the detector's corners: 2 px, or under motion blur, where
    # ArUco's corners sit 2-3.5 px off on 55 px markers (the V3 validation scene: the fit
    # converged on all 24 profiles of every edge and was thrown away for the SUBPIX corners,
    # 0.2-0.5 m off), up to 0.6 of a module.
    side_px = np.linalg.norm(c - c[:, _NEXT], axis=2).mean(axis=1)
    limit = np.maximum(MAX_MOVE_PX, MAX_MOVE_MODULES * side_px / module_count)
    current, ok = c.copy(), np.ones(len(c), dtype=bool)
    width = np.zeros(len(c))
    moving = ok.copy()
    for k in range(passes + EXTRA_PASSES):
        idx = np.flatnonzero(ok & moving)
        if len(idx) == 0:
            break
        edges_idx = (4 * idx[:, None] + np.arange(4)).reshape(-1)
        found, good, width[idx] = _corners_from_edges(gray, current[idx], K, dist, reach[edges_idx])
        good &= np.linalg.norm(found - c[idx], axis=2).max(axis=1) <= limit[idx]
        ok[idx] = good
        step = np.linalg.norm(found - current[idx], axis=2).max(axis=1)
        current[idx[good]] = found[good]
        # Past the passes asked for, only markers that started a pixel or more off (the
        # detector's corners under motion blur) and still moved go round again: their profiles
        # were off-centre on the blurred edges. The others end as they always did.
        if k + 1 >= passes:
            far = np.linalg.norm(current[idx] - c[idx], axis=2).max(axis=1) > EXTRA_PASS_FROM_PX
            moving[idx] = (step > SETTLED_PX) & far
    current[~ok] = c[~ok]
    return current, ok, width


def refine_corners(
    gray: np.ndarray,
    corners_px: np.ndarray,
    K: np.ndarray,
    dist: np.ndarray,
    module_count: int = 8,
    passes: int = 2,
) -> np.ndarray:
    """One marker's corners (4, 2) refined from its four outer edges (refine_many); the input
    corners if any edge fails."""
    out, _, _ = refine_many(gray, corners_px, K, dist, module_count, passes)
    return out[0]


def refine_detections(
    gray: np.ndarray,
    dets: list[Detection],
    K: np.ndarray,
    dist: np.ndarray,
    module_count: int = 8,
) -> list[Detection]:
    """The detections with edge-fitted corners, marked refined; each unchanged when its
    refining fails. One call for all of a frame's markers."""
    if not dets:
        return []
    corners, refined, width = refine_many(
        gray, np.stack([d.corners_px for d in dets]), K, dist, module_count
    )
    return [
        Detection(d.marker_id, c, refined=True, edge_width_px=float(w)) if ok else d
        for d, c, ok, w in zip(dets, corners, refined, width, strict=True)
    ]


def refine_detection(
    gray: np.ndarray, det: Detection, K: np.ndarray, dist: np.ndarray, module_count: int = 8
) -> Detection:
    """The detection with edge-fitted corners, marked refined; unchanged when refining fails."""
    return refine_detections(gray, [det], K, dist, module_count)[0]
