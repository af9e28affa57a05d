"""A target: the marker or board of markers on one side of a pair, as object points.

A pair's jacket and topside targets are either one marker or a board of rows x cols markers of
marker_size_m, board_gap_m apart (db.site.Pair). The target frame is that of a single marker:
origin at the centre of the board, x right, y up, z out of the face. Marker ids count up from
the pair's first id row by row, starting at the top left, as seen facing the target.
"""

from __future__ import annotations

import numpy as np

from db.site import Pair
from worker.geometry import marker_object_points


def board_corners_m(rows: int, cols: int, marker_size_m: float, gap_m: float) -> np.ndarray:
    """Corners of every marker of a board in the target frame: (rows*cols, 4, 3), each marker's
    corners in ArUco order TL, TR, BR, BL."""
    pitch = marker_size_m + gap_m
    square = marker_object_points(marker_size_m)
    out = np.empty((rows * cols, 4, 3))
    for r in range(rows):
        for c in range(cols):
            centre = np.array([(c - (cols - 1) / 2) * pitch, ((rows - 1) / 2 - r) * pitch, 0.0])
            out[r * cols + c] = square + centre
    return out


def pair_target_corners_m(pair: Pair) -> dict[int, np.ndarray]:
    """marker id -> its 4x3 corners in its target's frame, for both targets of the pair."""
    corners = board_corners_m(
        pair.board_rows, pair.board_cols, pair.marker_size_m, pair.board_gap_m
    )
    out = {}
    for ids in (pair.jacket_ids, pair.topside_ids):
        out.update(zip(ids, corners, strict=True))
    return out


def target_side_m(pair: Pair) -> float:
    """Side of a whole target's black area (the board's extent), m."""
    n = max(pair.board_rows, pair.board_cols)
    return n * pair.marker_size_m + (n - 1) * pair.board_gap_m
