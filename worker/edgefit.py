"""worker.edges' arithmetic, compiled (numba): the profile grid, the step positions along each
profile, and the robust lines and their corners. OpenCV does the rest (remap for the profiles,
undistortPoints and projectPoints for the lens). One pass over a frame's markers had cost about a
millisecond of numpy's per-call overhead whatever the number of markers; the figures are the
same to rounding (tests/test_edges.py)."""

from __future__ import annotations

import math

import numpy as np

from worker.jit import jit

# A profile whose ends stray from its plateau levels by more than this fraction of the step
# has something in its quiet zone or border and is left out (edge_points).
MAX_STRAY = 0.4


@jit
def profile_grid(
    corners: np.ndarray, reach_px: np.ndarray, along: np.ndarray, across: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For m markers' corners (m, 4, 2) and each edge's reach (4m,): the sample grid of every
    profile, x and y apart as remap takes them ((4m * n, steps) float32 each), the profiles'
    middles on the corners' edges (4m, n, 2) and each edge's unit normal (4m, 2). Edge
    e = 4 i + j runs from corner j of marker i to corner j + 1; along: where the n profiles sit
    on it (fractions), across: a profile's samples in reaches."""
    m, n, steps = corners.shape[0], along.shape[0], across.shape[0]
    map_x = np.empty((4 * m * n, steps), dtype=np.float32)
    map_y = np.empty((4 * m * n, steps), dtype=np.float32)
    base = np.empty((4 * m, n, 2))
    normal = np.empty((4 * m, 2))
    for i in range(m):
        for j in range(4):
            e = 4 * i + j
            ax, ay = corners[i, j, 0], corners[i, j, 1]
            vx, vy = corners[i, (j + 1) % 4, 0] - ax, corners[i, (j + 1) % 4, 1] - ay
            length = math.sqrt(vx * vx + vy * vy)
            nx, ny = -vy / length, vx / length
            normal[e, 0], normal[e, 1] = nx, ny
            for k in range(n):
                bx, by = ax + along[k] * vx, ay + along[k] * vy
                base[e, k, 0], base[e, k, 1] = bx, by
                row = e * n + k
                for s in range(steps):
                    o = reach_px[e] * across[s]
                    map_x[row, s] = bx + o * nx
                    map_y[row, s] = by + o * ny
    return map_x, map_y, base, normal


@jit
def _median(values: np.ndarray, keep: np.ndarray) -> float:
    """np.median of values where keep holds; nan if none does."""
    picked = values[keep]
    count = picked.shape[0]
    if count == 0:
        return np.nan
    ordered = np.sort(picked)
    return 0.5 * (ordered[(count - 1) // 2] + ordered[count // 2])


@jit
def median_rows(values: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """_median row by row, (rows,)."""
    out = np.empty(values.shape[0])
    for r in range(values.shape[0]):
        out[r] = _median(values[r], keep[r])
    return out


@jit
def _plateaus(row: np.ndarray, ends: int, half: int) -> tuple[float, float, float]:
    """The dark and bright levels either side of a profile's edge, in the profile's order
    (its first end's level, its last end's).

    Each is the mean of the `ends` most extreme samples of its half (the darkest of the dark
    half, the brightest of the bright), not of the samples at the profile's ends: on a small
    marker the profile spans about a module either side, and under blur its ends already see
    what lies beyond the black border (the data bits) and beyond the white quiet zone (the
    background, mostly darker): the ends read the white low and the black high, and the area
    put the edge inside the marker by up to 0.1 px on 35-50 px markers (a 0.2-0.3 % small
    marker, 50-100 mm of range at 20-30 m). A plateau's extreme samples are those farthest
    from both neighbours. Third: how far the ends' own means stray from those levels, as a
    fraction of the step."""
    steps = row.shape[0]
    first = np.sort(row[:half])
    last = np.sort(row[steps - half :])
    a_mean, b_mean = 0.0, 0.0
    for s in range(ends):
        a_mean += row[s]
        b_mean += row[steps - ends + s]
    a, b = 0.0, 0.0
    if a_mean <= b_mean:  # dark first: its darkest samples, the last half's brightest
        for s in range(ends):
            a += first[s]
            b += last[half - 1 - s]
    else:
        for s in range(ends):
            a += first[half - 1 - s]
            b += last[s]
    a, b = a / ends, b / ends
    # How far the ends stray from those levels, as a fraction of the step: a plateau that is
    # not one (something dark in the quiet zone, a cable, a shadow) is told by it.
    contrast = max(abs(b - a), 1e-9)
    stray = max(abs(a_mean / ends - a), abs(b_mean / ends - b)) / contrast
    return a, b, stray


@jit
def edge_points(
    profile: np.ndarray, base: np.ndarray, normal: np.ndarray, reach_px: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Where each profile ((4m * n, steps), remap's; edge e reaching reach_px[e], (4m,)) crosses
    its step edge, as image points (4m, n, 2), which are kept (4m, n): enough contrast (over
    half the edge's median) and the edge well inside the profile; and how wide each edge is,
    px (4m,): the median over its profiles of one over the steepest slope of q, the profile
    between its plateaus, over a pixel: a step box-blurred over L px gives L, a sharp one
    1-1.5. Under a blur longer than the profile (about two modules) it reads about the
    profile's length.

    The step's position from its area: with the two plateau levels of the profile (_plateaus),
    the normalised profile integrates to the distance from one end to the edge. Unlike the
    steepest point, this is free of pixel locking and of any symmetric blur."""
    edges, n = base.shape[0], base.shape[1]
    steps = profile.shape[1]
    ends = max(2, steps // 6)
    half = steps // 2
    points = np.empty((edges, n, 2))
    keep = np.zeros((edges, n), dtype=np.bool_)
    width = np.empty(edges)
    pos = np.empty(n)
    spread = np.empty(n)
    strength = np.empty(n)
    q = np.empty(steps)
    for e in range(edges):
        reach = reach_px[e]
        step_px = 2.0 * reach / (steps - 1)
        span = max(1, round(0.5 / step_px))  # samples either side: a slope over a pixel
        for k in range(n):
            row = profile[e * n + k]
            lo, hi, stray = _plateaus(row, ends, half)
            contrast = hi - lo
            scale = contrast if abs(contrast) >= 1e-9 else 1.0
            total = 0.0
            for s in range(steps):
                q[s] = min(max((row[s] - lo) / scale, -0.2), 1.2)
                total += q[s]
            area = (total - 0.5 * (q[0] + q[steps - 1])) * step_px  # the trapezoid rule
            pos[k] = reach - area
            steepest = 0.0
            for s in range(span, steps - span):
                steepest = max(steepest, abs(q[s + span] - q[s - span]))
            spread[k] = 2.0 * span * step_px / max(steepest, 1e-3)
            strength[k] = abs(contrast) if stray <= MAX_STRAY else 0.0
        middle = _median(strength, np.ones(n, dtype=np.bool_))
        for k in range(n):
            keep[e, k] = strength[k] > 0.5 * middle and abs(pos[k]) < 0.8 * reach
            points[e, k, 0] = base[e, k, 0] + pos[k] * normal[e, 0]
            points[e, k, 1] = base[e, k, 1] + pos[k] * normal[e, 1]
        width[e] = _median(spread, keep[e]) if keep[e].any() else np.nan
    return points, keep, width


@jit
def _line(px: np.ndarray, py: np.ndarray, keep: np.ndarray) -> tuple[float, float, float]:
    """The total least squares line n.x = c through the kept points: (nx, ny, c), the normal
    that of the least spread."""
    count, sx, sy = 0.0, 0.0, 0.0
    for k in range(px.shape[0]):
        if keep[k]:
            count += 1.0
            sx += px[k]
            sy += py[k]
    count = max(count, 1.0)
    cx, cy = sx / count, sy / count
    sxx, syy, sxy = 0.0, 0.0, 0.0
    for k in range(px.shape[0]):
        if keep[k]:
            dx, dy = px[k] - cx, py[k] - cy
            sxx += dx * dx
            syy += dy * dy
            sxy += dx * dy
    theta = 0.5 * math.atan2(2.0 * sxy, sxx - syy)  # the direction of the most spread
    nx, ny = -math.sin(theta), math.cos(theta)
    return nx, ny, nx * cx + ny * cy


@jit
def fit_corners(
    points: np.ndarray, keep: np.ndarray, min_points: int, outlier_floor: float
) -> tuple[np.ndarray, np.ndarray]:
    """The corners (m, 4, 2) where adjacent edge lines meet, and which markers gave them (m,):
    each edge's line (points (4m, n, 2) where keep holds) refitted twice without the points that
    lie more than 3 robust sigmas (at least outlier_floor) off it (something dark in the quiet
    zone along part of an edge), every edge keeping min_points, the lines meeting properly."""
    edges, n = points.shape[0], points.shape[1]
    m = edges // 4
    lines = np.empty((edges, 3))
    ok = np.ones(m, dtype=np.bool_)
    dev = np.empty(n)
    spread = np.empty(n)
    for e in range(edges):
        px, py = points[e, :, 0].copy(), points[e, :, 1].copy()
        valid = keep[e].copy()
        current = valid.copy()
        enough = current.sum() >= min_points
        nx, ny, c = _line(px, py, current)
        for _ in range(2):
            for k in range(n):
                dev[k] = px[k] * nx + py[k] * ny - c
            middle = _median(dev, current)
            for k in range(n):
                spread[k] = abs(dev[k] - middle)
            limit = max(3.0 * 1.4826 * _median(spread, current), outlier_floor)
            kept = valid & (np.abs(dev) <= limit)
            enough = enough and kept.sum() >= min_points
            if np.array_equal(kept, current):  # nothing dropped: the refit would be this fit
                break
            current = kept
            nx, ny, c = _line(px, py, current)
        lines[e, 0], lines[e, 1], lines[e, 2] = nx, ny, c
        if not enough:
            ok[e // 4] = False
    corners = np.zeros((m, 4, 2))
    for i in range(m):
        for j in range(4):  # corner j: edges j - 1 and j
            a, b = lines[4 * i + (j + 3) % 4], lines[4 * i + j]
            det = a[0] * b[1] - a[1] * b[0]
            if abs(det) < 1e-12:
                ok[i] = False
                continue
            corners[i, j, 0] = (a[2] * b[1] - a[1] * b[2]) / det
            corners[i, j, 1] = (a[0] * b[2] - a[2] * b[0]) / det
    return corners, ok
