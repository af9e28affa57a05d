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
STEP_PX = 0.25
# Edge points off the fitted line by more than 3 robust sigmas are dropped; in normalised image
# coordinates, so this floor (about 0.05 px at f = 1000 px) keeps clean edges whole.
OUTLIER_FLOOR = 5e-5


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
    gray: np.ndarray, a: np.ndarray, b: np.ndarray, reach_px: float
) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel points of the step edges from corners a to b (image px, (4, 2) each), all four
    edges in one go: points (4, SAMPLES_PER_EDGE, 2) and which of them are kept (4, n)."""
    along = b - a
    u = along / np.linalg.norm(along, axis=1, keepdims=True)
    normal = np.stack([-u[:, 1], u[:, 0]], axis=1)  # (4, 2)
    s = np.linspace(END_MARGIN, 1 - END_MARGIN, SAMPLES_PER_EDGE)
    offsets = np.arange(-reach_px, reach_px + 1e-9, STEP_PX)
    base = a[:, None, :] + s[None, :, None] * along[:, None, :]  # (4, n, 2)
    grid = base[:, :, None, :] + offsets[None, None, :, None] * normal[:, None, None, :]
    grid = grid.reshape(4 * SAMPLES_PER_EDGE, len(offsets), 2).astype(np.float32)
    profile = cv2.remap(
        gray, grid[..., 0], grid[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    )
    profile = profile.astype(np.float64)
    # The step's position from its area: with the two plateau levels at the ends of the profile,
    # the normalised profile integrates to the distance from one end to the edge. Unlike the
    # steepest point, this is free of pixel locking and of any symmetric blur.
    ends = max(2, len(offsets) // 6)
    lo_side = profile[:, :ends].mean(axis=1)
    hi_side = profile[:, -ends:].mean(axis=1)
    contrast = hi_side - lo_side
    q = (profile - lo_side[:, None]) / np.where(np.abs(contrast) < 1e-9, 1.0, contrast)[:, None]
    area = np.trapezoid(np.clip(q, -0.2, 1.2), dx=STEP_PX, axis=1)
    pos = (offsets[-1] - area).reshape(4, SAMPLES_PER_EDGE)
    strength = np.abs(contrast).reshape(4, SAMPLES_PER_EDGE)
    every = np.ones_like(strength, dtype=bool)
    # Keep only clean steps: enough contrast, and the edge well inside the profile.
    keep = (strength > 0.5 * _median(strength, every)[:, None]) & (np.abs(pos) < 0.8 * reach_px)
    return base + pos[..., None] * normal[:, None, :], keep


def _line_normals(points: np.ndarray, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Total least squares lines n.x = c through each row's kept points: the normal of the
    least spread (the smallest principal axis, as an SVD of the centred points gives it up to
    its sign), (rows, 2), and c (rows,)."""
    w = keep[..., None].astype(np.float64)
    centre = (points * w).sum(axis=1) / np.maximum(w.sum(axis=1), 1.0)
    d = (points - centre[:, None, :]) * w
    sxx, syy = (d[..., 0] ** 2).sum(axis=1), (d[..., 1] ** 2).sum(axis=1)
    sxy = (d[..., 0] * d[..., 1]).sum(axis=1)
    theta = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)  # the direction of the most spread
    n = np.stack([-np.sin(theta), np.cos(theta)], axis=1)
    return n, (n * centre).sum(axis=1)


def _fit_lines(points: np.ndarray, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Total least squares lines n.x = c through each row of (rows, n, 2) points where keep
    holds, refitted without the points that lie off them (something dark in the quiet zone
    along part of an edge); None when any line has too few points left."""
    valid = keep
    for _ in range(2):
        n, c = _line_normals(points, keep)
        dev = (points * n[:, None, :]).sum(axis=2) - c[:, None]
        spread = np.abs(dev - _median(dev, keep)[:, None])
        mad = _median(spread, keep)
        keep = valid & (np.abs(dev) <= np.maximum(3.0 * 1.4826 * mad, OUTLIER_FLOOR)[:, None])
        if np.any(keep.sum(axis=1) < SAMPLES_PER_EDGE // 2):
            return None
    return _line_normals(points, keep)


def _corners_from_edges(
    gray: np.ndarray, c: np.ndarray, K: np.ndarray, dist: np.ndarray, reach_px: float
) -> np.ndarray | None:
    points_px, keep = _edge_points(gray, c, np.roll(c, -1, axis=0), reach_px)
    if np.any(keep.sum(axis=1) < SAMPLES_PER_EDGE // 2):
        return None
    points = np.zeros_like(points_px)
    points[keep] = _normalised(points_px[keep], K, dist)
    lines = _fit_lines(points, keep)
    if lines is None:
        return None
    n, cs = lines
    A = np.stack([np.roll(n, 1, axis=0), n], axis=1)  # corner i: edges i - 1 and i
    if np.any(np.abs(np.linalg.det(A)) < 1e-12):
        return None
    rhs = np.stack([np.roll(cs, 1), cs], axis=1)
    return _distort(np.linalg.solve(A, rhs[..., None])[..., 0], K, dist)


def refine_corners(
    gray: np.ndarray,
    corners_px: np.ndarray,
    K: np.ndarray,
    dist: np.ndarray,
    module_count: int = 8,
    passes: int = 2,
) -> np.ndarray:
    """Corners (4, 2) refined from the four outer edges; the input corners if any edge fails.

    module_count: modules across the marker, its bits and the black border (8 for 6x6).

    A second pass re-centres the profiles on the edges found by the first: a profile that sits
    off-centre on a blurred edge sees one plateau less well than the other.
    """
    c = np.asarray(corners_px, dtype=np.float64).reshape(4, 2)
    side_px = float(np.mean(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)))
    module_px = side_px / module_count
    # The black border and the white quiet zone are a module wide each: stay inside both.
    reach_px = float(np.clip(0.8 * module_px, 1.0, 6.0))
    refined = c
    for _ in range(passes):
        found = _corners_from_edges(gray, refined, K, dist, reach_px)
        if found is None or np.max(np.linalg.norm(found - c, axis=1)) > 2.0:
            return c
        refined = found
    return refined


def refine_detection(
    gray: np.ndarray, det: Detection, K: np.ndarray, dist: np.ndarray, module_count: int = 8
) -> Detection:
    """The detection with edge-fitted corners, marked refined; unchanged when refining fails."""
    corners = refine_corners(gray, det.corners_px, K, dist, module_count)
    if np.array_equal(corners, det.corners_px):
        return det
    return Detection(det.marker_id, corners, refined=True)
