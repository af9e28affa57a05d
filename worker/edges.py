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


def _edge_points(gray: np.ndarray, a: np.ndarray, b: np.ndarray, reach_px: float) -> np.ndarray:
    """Sub-pixel points of the step edge between corners a and b (image px), (n, 2)."""
    along = b - a
    length = float(np.linalg.norm(along))
    u = along / length
    normal = np.array([-u[1], u[0]])
    s = np.linspace(END_MARGIN, 1 - END_MARGIN, SAMPLES_PER_EDGE)
    offsets = np.arange(-reach_px, reach_px + 1e-9, STEP_PX)
    base = a + np.outer(s, along)  # (n, 2)
    grid = base[:, None, :] + offsets[None, :, None] * normal  # (n, m, 2)
    map_x = grid[..., 0].astype(np.float32)
    map_y = grid[..., 1].astype(np.float32)
    profile = cv2.remap(gray, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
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
    pos = offsets[-1] - area
    # Keep only clean steps: enough contrast, and the edge well inside the profile.
    keep = (np.abs(contrast) > 0.5 * np.median(np.abs(contrast))) & (np.abs(pos) < 0.8 * reach_px)
    return base[keep] + np.outer(pos[keep], normal)


def _fit_line(points: np.ndarray) -> tuple[np.ndarray, float] | None:
    """Total least squares line n.x = c through (n, 2) points, refitted without the points
    that lie off it (something dark in the quiet zone along part of an edge); None when too
    few points are left."""
    keep = np.ones(len(points), bool)
    for _ in range(2):
        centre = points[keep].mean(axis=0)
        _, _, vt = np.linalg.svd(points[keep] - centre)
        n = vt[1]
        c = float(n @ centre)
        dev = points @ n - c
        mad = float(np.median(np.abs(dev[keep] - np.median(dev[keep]))))
        keep = np.abs(dev) <= max(3.0 * 1.4826 * mad, OUTLIER_FLOOR)
        if keep.sum() < SAMPLES_PER_EDGE // 2:
            return None
    centre = points[keep].mean(axis=0)
    _, _, vt = np.linalg.svd(points[keep] - centre)
    return vt[1], float(vt[1] @ centre)


def _corners_from_edges(
    gray: np.ndarray, c: np.ndarray, K: np.ndarray, dist: np.ndarray, reach_px: float
) -> np.ndarray | None:
    lines = []
    for i in range(4):
        pts = _edge_points(gray, c[i], c[(i + 1) % 4], reach_px)
        if len(pts) < SAMPLES_PER_EDGE // 2:
            return None
        line = _fit_line(_normalised(pts, K, dist))
        if line is None:
            return None
        lines.append(line)
    out = np.empty((4, 2))
    for i in range(4):
        (n1, c1), (n2, c2) = lines[i - 1], lines[i]
        A = np.array([n1, n2])
        if abs(np.linalg.det(A)) < 1e-12:
            return None
        out[i] = np.linalg.solve(A, [c1, c2])
    return _distort(out, K, dist)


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
