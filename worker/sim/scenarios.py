"""Ground-truth scenes: the site geometry of configurations 1 and 2 and the DP moves of
procedures 5-7 (thesis 4.3, 5.3, Table 5.2). Pure data and numpy; nothing here renders.

World frame: vessel axes (x port, y astern, z up) fixed to the jacket, origin at the topside's
reference point when set down, z = 0 at the top of the jacket legs. During procedures 5-7 the
vessel only translates, so vessel axes and world axes stay parallel. A camera on the vessel stern
moves with the vessel (and so with the topside, apart from the crane's hoist dz); a drone holds
its position over the jacket.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import cache
from typing import Literal

import numpy as np

from db.site import Cone
from worker.geometry import camera_rotation, marker_object_points, yaw_matrix

DICTIONARY = "DICT_ARUCO_MIP_36h12"
MARKER_BITS = 6  # data modules per side of an ARUCO_MIP_36h12 marker
QUIET_MODULES = 1  # white margin around the black border, part of the plate, not of the size

TOPSIDE_X_M = 30.0
TOPSIDE_Y_M = 24.0
CONE_D_MAX_M = 1.2
CONE_D_MIN_M = 0.4
CONE_S_M = 1.0
TOLERANCE_M = 0.150
LEG_RADIUS_M = 1.5  # half-width of the drawn leg and topside column
PLATE_STANDOFF_M = 1.65  # marker plate face in front of the leg axis, towards its camera
H_M = 2.5  # vertical distance between the marker centres at set-down
H_UPPER_M = 1.5  # topside marker centre above the leg top at set-down
HOLD_DZ_M = 1.5  # the topside's height above set-down during the horizontal procedures

DP_SPEED_MPS = 0.5
RAMP_S = 4.0  # cosine acceleration (and deceleration) time of each leg
HOLD_S = 1.0

IMAGE_MARGIN_PX = 40.0  # every plate corner stays this far inside an HD image (13 px at 640x360)
HD_SIZE_PX = (1920, 1080)
THESIS_SIZE_PX = (936, 594)
THESIS_K = np.array([[1258.27, 0.0, 468.746], [0.0, 1259.0, 296.561], [0.0, 0.0, 1.0]])
HD_DIST = np.array([-0.05, 0.01, 0.0, 0.0, 0.0])

Mount = Literal["vessel", "drone"]


# ---------------------------------------------------------------- trajectories


@dataclass(frozen=True)
class Trajectory:
    """Straight DP legs between waypoints, each with cosine acceleration and deceleration."""

    waypoints_m: np.ndarray  # (n, 2) float64, (dx, dy) of the topside from set-down
    speed_mps: float = DP_SPEED_MPS
    ramp_s: float = RAMP_S
    hold_s: float = HOLD_S
    dz_m: float = HOLD_DZ_M

    def __post_init__(self) -> None:
        if self.speed_mps <= 0 or self.ramp_s <= 0 or self.hold_s < 0:
            raise ValueError("a trajectory needs speed_mps > 0, ramp_s > 0 and hold_s >= 0")

    def leg_durations_s(self) -> np.ndarray:
        lengths = np.linalg.norm(np.diff(self.waypoints_m, axis=0), axis=1)
        cruise = lengths / self.speed_mps
        return cruise + np.minimum(self.ramp_s, cruise)

    def waypoint_times_s(self) -> np.ndarray:
        """When the topside is at each waypoint: (n,) float64."""
        return self.hold_s + np.concatenate([[0.0], np.cumsum(self.leg_durations_s())])

    @property
    def duration_s(self) -> float:
        return float(self.waypoint_times_s()[-1] + self.hold_s)

    def truth_array(self, t_s: np.ndarray) -> np.ndarray:
        """(dx_m, dy_m, dz_m) of the topside from set-down at each time: (n,) -> (n, 3)."""
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        out = np.empty((t.size, 3))
        out[:, :2] = self.waypoints_m[0]
        out[:, 2] = self.dz_m
        starts = self.waypoint_times_s()
        for leg, duration in enumerate(self.leg_durations_s()):
            a, b = self.waypoints_m[leg], self.waypoints_m[leg + 1]
            length = float(np.linalg.norm(b - a))
            tau = np.clip(t - starts[leg], 0.0, duration)
            ramp_s = min(self.ramp_s, length / self.speed_mps)
            s = _leg_distance_m(tau, length, self.speed_mps, ramp_s)
            moving = t >= starts[leg]
            out[moving, :2] = a + np.outer(s[moving] / length, b - a)
        return out

    def truth(self, t_s: float) -> tuple[float, float, float]:
        dx, dy, dz = self.truth_array(np.array([t_s]))[0]
        return float(dx), float(dy), float(dz)


def _leg_distance_m(tau_s: np.ndarray, length_m: float, v_mps: float, ramp_s: float) -> np.ndarray:
    """Distance along a leg: v/2 (1 - cos(pi t / ramp)) up to speed v, cruise, and back down."""

    def ramp(t: np.ndarray) -> np.ndarray:
        return 0.5 * v_mps * (t - ramp_s / math.pi * np.sin(math.pi * t / ramp_s))

    duration = length_m / v_mps + ramp_s
    up = ramp(np.minimum(tau_s, ramp_s))
    cruise = v_mps * np.clip(tau_s - ramp_s, 0.0, duration - 2 * ramp_s)
    down = np.where(tau_s > duration - ramp_s, ramp(ramp_s) - ramp(duration - tau_s), 0.0)
    return np.minimum(up + cruise + down, length_m)


PROCEDURE_WAYPOINTS_M: dict[int, tuple[tuple[float, float], ...]] = {
    5: ((0.0, -5.0), (0.0, 0.0)),
    6: ((0.0, 0.0), (5.0, 0.0), (0.0, 0.0)),
    7: ((0.0, 0.0), (0.0, -3.0), (3.0, -3.0), (3.0, 0.0), (0.0, 0.0)),
}
PROCEDURE_TEXT = {
    5: "start 5 m ahead, move 5 m astern to the final position",
    6: "from above the jacket 5 m to port and back",
    7: "3 m square: ahead, port, astern, starboard",
}


# ---------------------------------------------------------------- site geometry


@dataclass(frozen=True)
class PairSpec:
    """A marker pair on one face of a leg; its plates face their camera horizontally."""

    id: str
    cone: str
    jacket_marker: int
    topside_marker: int
    yaw_deg: float  # the jacket marker's x axis from vessel x, as a camera yaw
    marker_size_m: float
    h_m: float

    @property
    def marker_axes(self) -> np.ndarray:
        """R_VM of both markers: x = camera x', y up, z towards the camera, in vessel axes (3x3)."""
        return yaw_matrix(self.yaw_deg) @ np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])

    def plate_size_m(self) -> float:
        module = self.marker_size_m / (MARKER_BITS + 2)
        return self.marker_size_m + 2 * QUIET_MODULES * module


@dataclass(frozen=True)
class CameraSpec:
    id: str
    pair: str
    mount: Mount
    yaw_deg: float
    pitch_deg: float
    range_m: float  # horizontal distance from the camera to its pair's plates at set-down
    axes: tuple[str, ...]
    position_m: np.ndarray = field(default_factory=lambda: np.zeros(3))  # at set-down, world
    focal_hd_px: float = 0.0  # the HD lens, fitted so the pair stays in view

    @property
    def camera_axes(self) -> np.ndarray:
        """R_VC: the camera's x right, y down, z forward in vessel axes (3x3)."""
        return camera_rotation(self.yaw_deg, self.pitch_deg)


@dataclass(frozen=True)
class Layout:
    """One configuration: the topside's cones, the marker pairs and the cameras watching them."""

    configuration: int
    description: str
    cones: tuple[Cone, ...]
    pairs: tuple[PairSpec, ...]
    cameras: tuple[CameraSpec, ...]

    def cone(self, name: str) -> Cone:
        return next(c for c in self.cones if c.name == name)

    def pair(self, pair_id: str) -> PairSpec:
        return next(p for p in self.pairs if p.id == pair_id)

    def monitored_cones(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(p.cone for p in self.pairs))


def topside_cones() -> tuple[Cone, ...]:
    """A and B nearest the vessel (thesis 4.3.1), A and D the diagonal primary pair."""
    hx, hy = TOPSIDE_X_M / 2, TOPSIDE_Y_M / 2
    corners = {"A": (hx, -hy), "B": (-hx, -hy), "C": (hx, hy), "D": (-hx, hy)}
    return tuple(
        Cone(n, x, y, 0.0, CONE_D_MAX_M, CONE_D_MIN_M, CONE_S_M, TOLERANCE_M)
        for n, (x, y) in corners.items()
    )


def _view_horizontal(yaw_deg: float) -> np.ndarray:
    return yaw_matrix(yaw_deg) @ np.array([0.0, 1.0, 0.0])


def marker_centre_m(cone: Cone, pair: PairSpec, which: Literal["jacket", "topside"]) -> np.ndarray:
    """A marker centre in world at set-down: on its leg face, towards its camera (3,)."""
    face = np.array([cone.x_m, cone.y_m, 0.0]) - PLATE_STANDOFF_M * _view_horizontal(pair.yaw_deg)
    z = H_UPPER_M if which == "topside" else H_UPPER_M - pair.h_m
    return face + np.array([0.0, 0.0, z])


def offset_m(dxyz_m: np.ndarray, mount: Mount, which: Literal["jacket", "topside"]) -> np.ndarray:
    """How far a scene part has moved relative to a camera on `mount` for a topside offset."""
    d = np.asarray(dxyz_m, dtype=np.float64).reshape(3)
    if mount == "drone":
        return d if which == "topside" else np.zeros(3)
    return np.array([0.0, 0.0, d[2]]) if which == "topside" else np.array([-d[0], -d[1], 0.0])


def plate_corners_m(centre_m: np.ndarray, pair: PairSpec) -> np.ndarray:
    """The four plate corners (quiet zone included) in world, TL TR BR BL (4x3)."""
    return centre_m + marker_object_points(pair.plate_size_m()) @ pair.marker_axes.T


def _envelope_offsets_m() -> np.ndarray:
    """Every waypoint of procedures 5-7 at the hold height: the extremes of any projection."""
    pts = {p for wps in PROCEDURE_WAYPOINTS_M.values() for p in wps}
    return np.array([(x, y, HOLD_DZ_M) for x, y in sorted(pts)])


def _relative_corners_m(cone: Cone, pair: PairSpec, mount: Mount) -> np.ndarray:
    """Plate corners of both markers over the envelope, in the camera's still frame (n, 3)."""
    out = []
    for d in _envelope_offsets_m():
        for which in ("jacket", "topside"):
            centre = marker_centre_m(cone, pair, which) + offset_m(d, mount, which)
            out.append(plate_corners_m(centre, pair))
    return np.concatenate(out)


def _normalised(points_m: np.ndarray, position_m: np.ndarray, R_VC: np.ndarray) -> np.ndarray:
    p = (points_m - position_m) @ R_VC
    return p[:, :2] / p[:, 2:3]


def place_camera(cone: Cone, pair: PairSpec, cam: CameraSpec) -> np.ndarray:
    """The camera position (3,) that centres its pair's whole motion envelope in the image.

    The yaw and pitch are given; the lateral offset and height are solved so the extreme plate
    corners sit symmetrically about the optical axis, which maximises the usable focal length.
    """
    corners = _relative_corners_m(cone, pair, cam.mount)
    R = cam.camera_axes
    forward = _view_horizontal(cam.yaw_deg)
    right = yaw_matrix(cam.yaw_deg) @ np.array([1.0, 0.0, 0.0])
    face = np.array([cone.x_m, cone.y_m, 0.0]) - PLATE_STANDOFF_M * forward
    base = face - cam.range_m * forward
    z0 = float(np.mean(corners[:, 2])) + cam.range_m * math.tan(math.radians(cam.pitch_deg))
    lateral, height = 0.0, z0
    for _ in range(3):
        lateral = _bisect(lambda s, z=height: _spread(corners, base + s * right, z, R, 0), -15, 15)
        xy = base + lateral * right
        height = _bisect(lambda z, xy=xy: -_spread(corners, xy, z, R, 1), z0 - 8.0, z0 + 8.0)
    return base + lateral * right + np.array([0.0, 0.0, height])


def _spread(corners: np.ndarray, xy: np.ndarray, z: float, R: np.ndarray, axis: int) -> float:
    """max + min of the normalised image coordinate: 0 when the envelope is centred."""
    n = _normalised(corners, np.array([xy[0], xy[1], z]), R)[:, axis]
    return float(n.max() + n.min())


def _bisect(f, lo: float, hi: float, steps: int = 60) -> float:
    """Root of a decreasing function on [lo, hi]."""
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if f(mid) > 0 else (lo, mid)
    return 0.5 * (lo + hi)


def fit_focal_px(cone: Cone, pair: PairSpec, cam: CameraSpec, size_px: tuple[int, int]) -> float:
    """The longest focal length (10 px steps) keeping the envelope inside the image margin."""
    corners = _relative_corners_m(cone, pair, cam.mount)
    n = np.abs(_normalised(corners, cam.position_m, cam.camera_axes))
    w, h = size_px
    limit_x = (w / 2 - IMAGE_MARGIN_PX) / n[:, 0].max()
    limit = min(limit_x, (h / 2 - IMAGE_MARGIN_PX) / n[:, 1].max())
    return float(math.floor(limit / 10.0) * 10.0)


def _axes(yaw_deg: float) -> tuple[str, ...]:
    quarter = round(yaw_deg / 90.0) * 90.0
    if abs(yaw_deg - quarter) > 1e-6:
        return ("x", "y", "z")
    return ("x", "z") if quarter % 180 == 0 else ("y", "z")


# (camera id, pair id, cone, mount, yaw_deg, pitch_deg, range_m)
_CAMERA_TABLE: dict[int, tuple[tuple[str, str, str, Mount, float, float, float], ...]] = {
    1: (
        ("stern-a1", "a1", "A", "vessel", -45.0, 12.0, 20.0),
        ("stern-a2", "a2", "A", "vessel", 45.0, 12.0, 20.0),
        ("stern-b1", "b1", "B", "vessel", -45.0, 12.0, 20.0),
        ("stern-b2", "b2", "B", "vessel", 45.0, 12.0, 20.0),
    ),
    2: (
        ("stern-a", "a1", "A", "vessel", 0.0, 10.0, 18.0),
        ("drone-a", "a2", "A", "drone", 90.0, 0.0, 15.0),
        ("drone-d1", "d1", "D", "drone", -90.0, 0.0, 12.0),
        ("drone-d2", "d2", "D", "drone", 180.0, 0.0, 12.0),
    ),
}
_DESCRIPTIONS = {
    1: "four fixed stern cameras at 45 degrees watch cones A and B, nearest the vessel",
    2: "drones watch the primary cones A and D; a stern camera and a drone on A, two drones on D",
}


@cache
def build_layout(configuration: int, marker_size_m: float = 1.0, h_m: float = H_M) -> Layout:
    cones = topside_cones()
    by_name = {c.name: c for c in cones}
    pairs, cameras = [], []
    for k, (cam_id, pair_id, cone, mount, yaw, pitch, range_m) in enumerate(
        _CAMERA_TABLE[configuration]
    ):
        pair = PairSpec(pair_id, cone, 10 + 2 * k, 11 + 2 * k, yaw, marker_size_m, h_m)
        cam = CameraSpec(cam_id, pair_id, mount, yaw, pitch, range_m, _axes(yaw))
        cam = replace(cam, position_m=place_camera(by_name[cone], pair, cam))
        cam = replace(cam, focal_hd_px=fit_focal_px(by_name[cone], pair, cam, HD_SIZE_PX))
        pairs.append(pair)
        cameras.append(cam)
    return Layout(configuration, _DESCRIPTIONS[configuration], cones, tuple(pairs), tuple(cameras))


# ---------------------------------------------------------------- scenarios


@dataclass(frozen=True)
class ScenarioSpec:
    name: str
    configuration: int
    procedure: int
    description: str

    @property
    def layout(self) -> Layout:
        return build_layout(self.configuration)

    def trajectory(
        self, speed_mps: float = DP_SPEED_MPS, *, ramp_s: float = RAMP_S, hold_s: float = HOLD_S
    ) -> Trajectory:
        waypoints = np.array(PROCEDURE_WAYPOINTS_M[self.procedure], dtype=np.float64)
        return Trajectory(waypoints, speed_mps, ramp_s, hold_s, HOLD_DZ_M)


SCENARIOS: dict[str, ScenarioSpec] = {
    f"c{c}-p{p}": ScenarioSpec(
        f"c{c}-p{p}", c, p, f"configuration {c}, procedure {p}: {PROCEDURE_TEXT[p]}"
    )
    for c in (1, 2)
    for p in (5, 6, 7)
}


# ---------------------------------------------------------------- camera models


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics for every camera of a scene: a name, image size, K and distortion."""

    name: str
    width_px: int
    height_px: int
    K: np.ndarray | None = None  # None: each camera's fitted HD lens, scaled to this size
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))

    def intrinsics(self, cam: CameraSpec) -> tuple[np.ndarray, np.ndarray]:
        """(K 3x3, dist (5,)) of this model for one camera."""
        if self.K is not None:
            return np.array(self.K, dtype=np.float64), np.array(self.dist, dtype=np.float64)
        scale = self.width_px / HD_SIZE_PX[0]
        f = cam.focal_hd_px * scale
        cx, cy = (self.width_px - 1) / 2.0, (self.height_px - 1) / 2.0
        K = np.array([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
        return K, np.array(self.dist, dtype=np.float64)


CAMERA_MODELS: dict[str, CameraModel] = {
    "hd": CameraModel("hd", *HD_SIZE_PX, dist=HD_DIST),
    "thesis": CameraModel("thesis", *THESIS_SIZE_PX, K=THESIS_K),
}


def scaled_hd(width_px: int, height_px: int) -> CameraModel:
    """The HD lenses on a smaller sensor of the same aspect (fast tests)."""
    return CameraModel(f"hd-{width_px}x{height_px}", width_px, height_px, dist=HD_DIST)
