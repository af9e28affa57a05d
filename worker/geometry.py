"""The kinematic model and its frames: pure numpy, no I/O.

Frames:
- C, a camera: x right, y down, z along the optical axis (OpenCV).
- W, the jacket marker; S, the topside marker: x right, y up, z out of the marker face, towards
  the camera (OpenCV's ArUco object frame, corners TL, TR, BR, BL).
- the camera's local pair frame: x' = W x (in-plane, horizontal), y' = -W z (away from the camera,
  the depth axis), z' = W y (up). Right-handed, z up.
- vessel axes: x to port, y astern, z up. A camera's yaw is the angle from vessel x to its x',
  counter-clockwise seen from above; thesis eq. 5.8 is yaw = -45 degrees.
"""

from __future__ import annotations

import math

import cv2
import numpy as np


def rotation_matrix(rvec: np.ndarray) -> np.ndarray:
    """Rodrigues' formula (thesis eqs 3.14-3.15): rotation vector -> 3x3 matrix."""
    R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))
    return R


def relative_position(R_CW: np.ndarray, t_CW: np.ndarray, t_CS: np.ndarray) -> np.ndarray:
    """The topside marker S in the jacket marker's frame W (thesis eqs 3.18-3.22).

    W_t_S = W_R_C C_t_S + W_t_C with W_R_C = C_R_W^T and W_t_C = -W_R_C C_t_W.
    """
    R_WC = np.asarray(R_CW, dtype=np.float64).T
    t_WC = R_WC @ -np.asarray(t_CW, dtype=np.float64).reshape(3)
    return R_WC @ np.asarray(t_CS, dtype=np.float64).reshape(3) + t_WC


def relative_rotation(R_CW: np.ndarray, R_CS: np.ndarray) -> np.ndarray:
    """The topside marker's orientation in W: W_R_S = C_R_W^T C_R_S.

    Thesis eq. 3.20 writes the inverse of this product; its examples are identities, where the two
    agree. This is the rotation that maps S coordinates to W coordinates.
    """
    return np.asarray(R_CW, dtype=np.float64).T @ np.asarray(R_CS, dtype=np.float64)


def yaw_matrix(yaw_deg: float) -> np.ndarray:
    """Rotation about vertical z by yaw (counter-clockwise seen from above), 3x3."""
    a = math.radians(yaw_deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def marker_to_local(w_t_s: np.ndarray, h_m: float) -> np.ndarray:
    """W_t_S (marker frame) -> the camera's local pair frame (x', y', z'), minus h on the vertical.

    At set-down W_t_S = (0, h, 0), so the result is the offset from the set-down position.
    """
    w = np.asarray(w_t_s, dtype=np.float64).reshape(3)
    return np.array([w[0], -w[2], w[1] - h_m])


# The same change of axes as a matrix, for covariances: local = MARKER_TO_LOCAL @ W.
MARKER_TO_LOCAL = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def local_to_vessel(local: np.ndarray, yaw_deg: float) -> np.ndarray:
    """Local pair-frame vector -> vessel axes, rotating by the camera's yaw (thesis eq. 5.8)."""
    return yaw_matrix(yaw_deg) @ np.asarray(local, dtype=np.float64).reshape(3)


def covariance_to_vessel(cov_local: np.ndarray, yaw_deg: float) -> np.ndarray:
    R = yaw_matrix(yaw_deg)
    return R @ np.asarray(cov_local, dtype=np.float64) @ R.T


def marker_size_px(
    marker_m: float, focal_mm: float, distance_m: float, sensor_mm: float, sensor_px: float
) -> float:
    """Marker size in the image (thesis eq. 4.1): h_px = h_m f_mm / (l_m s_mm) s_px."""
    return marker_m * focal_mm / (distance_m * sensor_mm) * sensor_px


def camera_rotation(yaw_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
    """R_VC, camera axes in vessel axes, for a camera with the given view.

    At yaw 0 the camera looks astern (+y) with its right hand to port (+x); yaw turns the view
    counter-clockwise as seen from above, pitch tilts it down, roll turns the image clockwise.
    """
    # Columns: camera x (right), y (down), z (forward) for yaw = pitch = roll = 0.
    base = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    p, r = math.radians(pitch_deg), math.radians(roll_deg)
    # Pitch down about camera x: forward turns towards camera +y (down).
    R_pitch = np.array(
        [[1.0, 0.0, 0.0], [0.0, math.cos(p), math.sin(p)], [0.0, -math.sin(p), math.cos(p)]]
    )
    R_roll = np.array(
        [[math.cos(r), -math.sin(r), 0.0], [math.sin(r), math.cos(r), 0.0], [0.0, 0.0, 1.0]]
    )
    return yaw_matrix(yaw_deg) @ base @ R_pitch @ R_roll


def marker_object_points(size_m: float) -> np.ndarray:
    """The four corners of a square marker in its own frame, ArUco order TL, TR, BR, BL (4x3)."""
    a = size_m / 2.0
    return np.array([[-a, a, 0.0], [a, a, 0.0], [a, -a, 0.0], [-a, -a, 0.0]])


def angle_between_deg(a: np.ndarray, b: np.ndarray) -> float:
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    c = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def is_symmetric(C: np.ndarray) -> bool:
    """np.allclose(C, C.T) (the same tolerances) without its overhead: the hub checks every
    measurement's covariance, twice (profiled at 10x the live load of 8 cameras: allclose was
    the hub's largest cost)."""
    return bool(np.all(np.abs(C - C.T) <= 1e-8 + 1e-5 * np.abs(C.T)))
