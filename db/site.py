"""The site: one installation's cones, marker pairs and cameras (docs/site.md).

The model only; the TOML file it is read from and written to is db/sitefile.py.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from db.errors import TopsideError

AXES = ("x", "y", "z")
DEFAULT_PORT = 5600
SITE_ENV = "TOPSIDE_SITE"  # the site file of `topside worker` and `topside hub` (systemd sets it)
# Set-down windows (console/tracking/predict.py): the relative heave speed a cone may land at,
# and how long the motion must stay within the limits to lower through the cones' travel.
DEFAULT_HEAVE_SPEED_LIMIT_MPS = 0.5
DEFAULT_WINDOW_MIN_S = 5.0


class UnknownCameraError(TopsideError, KeyError):
    """A camera id the site does not have (a KeyError, as a lookup; printed without quotes)."""

    __str__ = Exception.__str__


@dataclass(frozen=True)
class Cone:
    """A stabbing cone: its nominal position in the topside frame, its diameters, the length
    of its conical part and the horizontal tolerance of its bucket (m)."""

    name: str
    x_m: float
    y_m: float
    z_m: float
    d_max_m: float
    d_min_m: float
    s_m: float
    tolerance_m: float = 0.150


@dataclass(frozen=True)
class Pair:
    """A marker pair: the jacket's and the topside's marker (or board) of one cone, their size
    and the vertical distance h between their centres at set-down (m)."""

    id: str
    cone: str
    jacket_marker: int
    topside_marker: int
    marker_size_m: float
    h_m: float
    # A target may be a board of rows x cols markers (ids counting up from the first, row by
    # row from the top left), board_gap_m apart; 1 x 1 is a single marker. h_m is then between
    # the board centres.
    board_rows: int = 1
    board_cols: int = 1
    board_gap_m: float = 0.0
    # Where the topside target's centre is from its cone's axis, horizontally, in the topside
    # frame (m). When the topside yaws by psi the target moves (R(psi) - I) lever further than
    # the cone; the tracker takes it off. 0, 0: the target is on the cone's axis.
    lever_x_m: float = 0.0
    lever_y_m: float = 0.0

    @property
    def board_size(self) -> int:
        """Markers on each side's target."""
        return self.board_rows * self.board_cols

    @property
    def jacket_ids(self) -> tuple[int, ...]:
        """The jacket target's marker ids."""
        return tuple(range(self.jacket_marker, self.jacket_marker + self.board_size))

    @property
    def topside_ids(self) -> tuple[int, ...]:
        """The topside target's marker ids."""
        return tuple(range(self.topside_marker, self.topside_marker + self.board_size))

    @property
    def marker_ids(self) -> tuple[int, ...]:
        """Every marker id of the pair, jacket's first."""
        return self.jacket_ids + self.topside_ids


@dataclass(frozen=True)
class Single:
    """A marker tracked alone, relative to a fixed camera with a known pose (thesis F.2)."""

    id: str
    marker: int
    marker_size_m: float


@dataclass(frozen=True)
class CameraPose:
    """A camera's pose in vessel axes: position, and yaw/pitch/roll of its view."""

    x_m: float
    y_m: float
    z_m: float
    yaw_deg: float
    pitch_deg: float = 0.0
    roll_deg: float = 0.0


@dataclass(frozen=True)
class Camera:
    """A camera: its source, calibration, the pairs it watches, its yaw from vessel x and the
    vessel axes it measures well; where its worker publishes."""

    id: str
    source: str
    calibration: str | None
    pairs: tuple[str, ...]
    yaw_deg: float
    axes: tuple[str, ...]
    singles: tuple[str, ...] = ()
    pose: CameraPose | None = None
    # Where its worker publishes (ZeroMQ); None: tcp://127.0.0.1 at DEFAULT_PORT + its index.
    endpoint: str | None = None
    flight_min: float | None = None  # a drone's camera: its flight time on one battery
    # Its measurements also as UDP datagrams to the hub: for a lossy radio link (worker/datagram.py)
    datagrams: bool = False
    # The rate of its link to the hub, where it is slow (a radio): snapshots are kept small
    link_kbps: float | None = None

    def calibration_path(self, site: Site) -> Path | None:
        """Its calibration file, relative paths taken from the site file's folder."""
        if self.calibration is None:
            return None
        path = Path(self.calibration)
        return path if path.is_absolute() else site.path.parent / path


@dataclass(frozen=True)
class Site:
    """One installation: its cones, marker pairs, single markers and cameras."""

    name: str
    dictionary: str
    path: Path
    cones: tuple[Cone, ...]
    pairs: tuple[Pair, ...]
    cameras: tuple[Camera, ...]
    singles: tuple[Single, ...] = ()
    heave_speed_limit_mps: float = DEFAULT_HEAVE_SPEED_LIMIT_MPS
    window_min_s: float = DEFAULT_WINDOW_MIN_S

    def cone(self, name: str) -> Cone:
        """The cone of that name (the parser has made sure it exists)."""
        return next(c for c in self.cones if c.name == name)

    def pair(self, pair_id: str) -> Pair:
        """The pair of that id."""
        return next(p for p in self.pairs if p.id == pair_id)

    def single(self, single_id: str) -> Single:
        """The single marker of that id."""
        return next(s for s in self.singles if s.id == single_id)

    def camera(self, camera_id: str) -> Camera:
        """The camera of that id; UnknownCameraError (naming the known ones) when none is."""
        for c in self.cameras:
            if c.id == camera_id:
                return c
        known = ", ".join(c.id for c in self.cameras) or "none"
        raise UnknownCameraError(
            f"{self.path}: no camera '{camera_id}' in the site (cameras: {known})"
        )


def dictionary_id(name: str) -> int:
    """The OpenCV predefined dictionary constant for a name such as 'DICT_ARUCO_MIP_36h12'."""
    import cv2  # here, not at the top: the store and the session reader need no OpenCV

    key = name if name.startswith("DICT_") else f"DICT_{name}"
    value = getattr(cv2.aruco, key, None)
    if not isinstance(value, int):
        raise ValueError(f"unknown ArUco dictionary '{name}'")
    return value


def dictionary_size(name: str) -> int:
    """How many markers the named dictionary holds."""
    import cv2

    return cv2.aruco.getPredefinedDictionary(dictionary_id(name)).bytesList.shape[0]


def camera_endpoint(site: Site, camera: Camera) -> str:
    """Where the camera's worker publishes: its own endpoint, or one on this host."""
    if camera.endpoint:
        return camera.endpoint
    index = [c.id for c in site.cameras].index(camera.id)
    return f"tcp://127.0.0.1:{DEFAULT_PORT + 1 + index}"


def dictionary_modules(name: str) -> int:
    """A marker's width in modules, its one-module black border included on each side."""
    import cv2

    return cv2.aruco.getPredefinedDictionary(dictionary_id(name)).markerSize + 2


# ---------------------------------------------------------------- checks of untrusted text

MAX_ID_CHARS = 64
# Characters that reorder the text around them: a name holding one reads differently on the
# screen from what it is ("cam\u202e1" shows as "cam1" reversed).
BIDI_CONTROLS = frozenset(
    "\u061c\u200e\u200f\u202a\u202b\u202c\u202d\u202e\u2066\u2067\u2068\u2069"
)


def id_problem(name: object) -> str | None:
    """Why `name` cannot name a camera, pair, single, cone or operator, or None when it can.

    Ids become file names (keys, snapshots) and words on the crew's screen: printable, no path
    separator, no NUL or bidirectional control, no surrounding spaces, at most MAX_ID_CHARS.
    """
    if not isinstance(name, str):
        return f"must be a string, got {type(name).__name__}"
    if not name:
        return "must not be empty"
    if len(name) > MAX_ID_CHARS:
        return f"longer than {MAX_ID_CHARS} characters"
    if name in (".", ".."):
        return "is a folder, not a name"
    for ch in name:
        if ch in "/\\":
            return f"holds a path separator {ch!r}"
        if ch == "\0":
            return "holds a NUL character"
        if ch in BIDI_CONTROLS:
            return f"holds a bidirectional control U+{ord(ch):04X}"
        if not ch.isprintable():
            return f"holds an unprintable character U+{ord(ch):04X}"
    if name != name.strip():
        return "starts or ends with a space"
    return None


_SPECIAL = re.compile(r"[\"'#\[\]{}\n\\.=,]")


def nesting_line(text: str, limit: int, *, toml: bool) -> int | None:
    """The line on which `text` opens more than `limit` [ and { at once, or None; in TOML also
    a dotted key of more than `limit` parts (a.b.c = 1 nests tables too).

    Strings (and TOML's comments) are skipped. One pass, so tomllib and json, which recurse once
    per level (and tomllib takes time quadratic in a dotted key's parts), are never handed 50,000
    levels. toml: TOML's strings, comments and keys, else JSON's strings.
    """
    depth, dots, line, pos, n = 0, 0, 1, 0, len(text)
    state = ""  # "", a string's opening quote(s), or "#" in a comment
    while (m := _SPECIAL.search(text, pos)) is not None:
        p = m.start()
        c = text[p]
        pos = p + 1
        if c == "\n":
            line += 1
            dots = 0
            if state in ('"', "'", "#"):
                state = ""  # a one-line string or comment ends here (or the parser says why)
        elif state == "":
            if c in "=,[{":
                dots = 0  # a key's parts are counted from here (a number has one dot at most)
            if c == ".":
                dots += 1
                if toml and dots >= limit:
                    return line
            elif c in "[{":
                depth += 1
                if depth > limit:
                    return line
            elif c in "]}":
                depth = max(depth - 1, 0)
            elif toml and c == "#":
                state = "#"
            elif c == '"' or (toml and c == "'"):
                triple = toml and text.startswith(c * 3, p)
                state = c * 3 if triple else c
                pos = p + 3 if triple else p + 1
        elif state == "#":
            continue
        elif c == "\\":
            if state[0] == '"' and text[p + 1 : p + 2] != "\n":
                pos = p + 2  # the escaped character is the string's
        elif c == state:
            state = ""
        elif len(state) == 3 and text.startswith(state, p):
            q = p
            while q < n and q - p < 5 and text[q] == c:
                q += 1  # up to two quotes before the closing three are the string's
            pos, state = q, ""
    return None
