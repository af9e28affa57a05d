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
_NEXT = [1, 2, 3, 0]  # corner i + 1 (np.roll(c, -1, axis=1), cheaper)
_PREVIOUS = [3, 0, 1, 2]  # corner i - 1


def _normalised(points_px: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    pts = np.asarray(points_px, dtype=np.float64).reshape(-1, 1, 2)
    return cv2.undistortPoints(pts, K, dist).reshape(-1, 2)


def _distort(normalised: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    obj = np.column_stack([normalised, np.ones(len(normalised))]).astype(np.float64)
    img, _ = cv2.projectPoints(obj, np.zeros(3), np.zeros(3), K, dist)
    return img.reshape(-1, 2)


def _median(values: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The median of each row's values where mask holds (np.median's, row by row), (rows,)."""
    ordered = np.sort(np.where(mask, values, np.inf), axis=1)
    n = mask.sum(axis=1)
    rows = np.arange(len(values))
    lo, hi = ordered[rows, np.maximum(n - 1, 0) // 2], ordered[rows, n // 2]
    return np.where(n > 0, 0.5 * (lo + hi), np.nan)


def _edge_points(
    gray: np.ndarray, a: np.ndarray, b: np.ndarray, reach_px: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel points of the step edges from corners a to b of m markers (image px, (m, 4, 2)
    each), all their edges in one go, each marker's profiles reaching reach_px (m,) either side:
    points (4m, SAMPLES_PER_EDGE, 2) and which of them are kept (4m, n)."""
    a, b = a.reshape(-1, 2), b.reshape(-1, 2)
    along = b - a
    u = along / np.linalg.norm(along, axis=1, keepdims=True)
    normal = np.stack([-u[:, 1], u[:, 0]], axis=1)  # (4m, 2)
    steps = SAMPLES_ACROSS
    reach = np.repeat(reach_px, 4)  # per edge
    offsets = reach[:, None] * _ACROSS[None, :]  # (4m, steps)
    base = a[:, None, :] + _ALONG[None, :, None] * along[:, None, :]  # (4m, n, 2)
    # The sample grid, x and y apart (remap takes two contiguous maps): (4m * n, steps) each.
    xy = [
        (base[:, :, k, None] + offsets[:, None, :] * normal[:, k, None, None])
        .reshape(-1, steps)
        .astype(np.float32)
        for k in (0, 1)
    ]
    profile = cv2.remap(gray, xy[0], xy[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    profile = profile.astype(np.float64)
    # The step's position from its area: with the two plateau levels at the ends of the profile,
    # the normalised profile integrates to the distance from one end to the edge. Unlike the
    # steepest point, this is free of pixel locking and of any symmetric blur.
    ends = max(2, steps // 6)
    lo_side = profile[:, :ends].mean(axis=1)
    hi_side = profile[:, -ends:].mean(axis=1)
    contrast = hi_side - lo_side
    q = profile  # normalised in place: 0 on the low plateau, 1 on the high
    q -= lo_side[:, None]
    q /= np.where(np.abs(contrast) < 1e-9, 1.0, contrast)[:, None]
    np.clip(q, -0.2, 1.2, out=q)
    step_px = np.repeat(2 * reach / (steps - 1), SAMPLES_PER_EDGE)  # per profile
    area = (q.sum(axis=1) - 0.5 * (q[:, 0] + q[:, -1])) * step_px  # the trapezoid rule
    pos = (np.repeat(reach, SAMPLES_PER_EDGE) - area).reshape(-1, SAMPLES_PER_EDGE)
    strength = np.abs(contrast).reshape(-1, SAMPLES_PER_EDGE)
    # Keep only clean steps: enough contrast, and the edge well inside the profile.
    ordered = np.sort(strength, axis=1)  # the median of every row's profiles, as _median's
    middle = 0.5 * (ordered[:, (SAMPLES_PER_EDGE - 1) // 2] + ordered[:, SAMPLES_PER_EDGE // 2])
    keep = (strength > 0.5 * middle[:, None]) & (np.abs(pos) < 0.8 * reach[:, None])
    return base + pos[..., None] * normal[:, None, :], keep


def _line_normals(
    px: np.ndarray, py: np.ndarray, keep: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Total least squares lines n.x = c through each row's kept points (x and y apart,
    (rows, n) each): the normal of the least spread (the smallest principal axis, as an SVD of
    the centred points gives it up to its sign), (rows, 2), and c (rows,)."""
    w = keep.astype(np.float64)
    count = np.maximum(w.sum(axis=1), 1.0)
    cx, cy = (px * w).sum(axis=1) / count, (py * w).sum(axis=1) / count
    dx, dy = (px - cx[:, None]) * w, (py - cy[:, None]) * w
    sxx, syy, sxy = (dx * dx).sum(axis=1), (dy * dy).sum(axis=1), (dx * dy).sum(axis=1)
    theta = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)  # the direction of the most spread
    nx, ny = -np.sin(theta), np.cos(theta)
    return np.stack([nx, ny], axis=1), nx * cx + ny * cy


def _enough(keep: np.ndarray) -> np.ndarray:
    """Per marker (keep: (4m, n)): whether each of its four edges kept enough points, (m,)."""
    return (keep.sum(axis=1) >= SAMPLES_PER_EDGE // 2).reshape(-1, 4).all(axis=1)


def _fit_lines(points: np.ndarray, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Total least squares lines n.x = c through each row of (4m, n, 2) points where keep
    holds, refitted without the points that lie off them (something dark in the quiet zone
    along part of an edge); and per marker whether every one of its lines kept enough points
    (m,), its lines being meaningless where not."""
    px, py = np.ascontiguousarray(points[..., 0]), np.ascontiguousarray(points[..., 1])
    valid, ok = keep, _enough(keep)
    n, c = _line_normals(px, py, keep)
    for _ in range(2):
        dev = px * n[:, 0, None] + py * n[:, 1, None] - c[:, None]
        spread = np.abs(dev - _median(dev, keep)[:, None])
        mad = _median(spread, keep)
        kept = valid & (np.abs(dev) <= np.maximum(3.0 * 1.4826 * mad, OUTLIER_FLOOR)[:, None])
        ok &= _enough(kept)
        if np.array_equal(kept, keep):  # nothing dropped: the refit would be this fit
            break
        keep = kept
        n, c = _line_normals(px, py, keep)
    return n, c, ok


def _corners_from_edges(
    gray: np.ndarray, c: np.ndarray, K: np.ndarray, dist: np.ndarray, reach_px: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The corners (m, 4, 2) of m markers from their edges, and which markers gave them (m,)."""
    m = len(c)
    points_px, keep = _edge_points(gray, c, c[:, _NEXT], reach_px)
    ok = _enough(keep)
    points = np.zeros_like(points_px)
    points[keep] = _normalised(points_px[keep], K, dist)
    n, cs, fitted = _fit_lines(points, keep)
    ok &= fitted
    n, cs = n.reshape(m, 4, 2), cs.reshape(m, 4)
    A = np.stack([n[:, _PREVIOUS], n], axis=2)  # corner i: edges i - 1 and i, (m, 4, 2, 2)
    ok &= np.all(np.abs(np.linalg.det(A)) >= 1e-12, axis=1)
    A[~ok] = np.eye(2)  # solvable; those markers' corners are dropped
    rhs = np.stack([cs[:, _PREVIOUS], cs], axis=2)
    corners = np.linalg.solve(A, rhs[..., None])[..., 0]
    return _distort(corners.reshape(-1, 2), K, dist).reshape(m, 4, 2), ok


def _reach_px(c: np.ndarray, module_count: int) -> np.ndarray:
    """How far each marker's profiles reach either side of its edges, px (m,): inside the black
    border and the white quiet zone, a module wide each."""
    side_px = np.linalg.norm(c - c[:, _NEXT], axis=2).mean(axis=1)
    return np.clip(0.8 * side_px / module_count, 1.0, MAX_REACH_PX)


def refine_many(
    gray: np.ndarray,
    corners_px: np.ndarray,
    K: np.ndarray,
    dist: np.ndarray,
    module_count: int = 8,
    passes: int = 2,
) -> tuple[np.ndarray, np.ndarray]:
    """The corners (m, 4, 2) of m markers refined from their four outer edges, and which were
    (m,); a marker whose edges fail keeps its input corners. All in one set of array operations
    a pass (about the cost of one marker).

    module_count: modules across the marker, its bits and the black border (8 for 6x6).

    A second pass re-centres the profiles on the edges found by the first: a profile that sits
    off-centre on a blurred edge sees one plateau less well than the other.
    """
    c = np.asarray(corners_px, dtype=np.float64).reshape(-1, 4, 2)
    reach = _reach_px(c, module_count)
    current, ok = c.copy(), np.ones(len(c), dtype=bool)
    for _ in range(passes):
        idx = np.flatnonzero(ok)
        if len(idx) == 0:
            break
        found, good = _corners_from_edges(gray, current[idx], K, dist, reach[idx])
        good &= np.linalg.norm(found - c[idx], axis=2).max(axis=1) <= 2.0
        ok[idx] = good
        current[idx[good]] = found[good]
    current[~ok] = c[~ok]
    return current, ok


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
    out, _ = refine_many(gray, corners_px, K, dist, module_count, passes)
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
    corners, refined = refine_many(
        gray, np.stack([d.corners_px for d in dets]), K, dist, module_count
    )
    return [
        Detection(d.marker_id, c, refined=True) if ok else d
        for d, c, ok in zip(dets, corners, refined, strict=True)
    ]


def refine_detection(
    gray: np.ndarray, det: Detection, K: np.ndarray, dist: np.ndarray, module_count: int = 8
) -> Detection:
    """The detection with edge-fitted corners, marked refined; unchanged when refining fails."""
    return refine_detections(gray, [det], K, dist, module_count)[0]
