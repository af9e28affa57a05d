"""The site file: one installation described in TOML (docs/site.md), read and written.

Parsing collects every problem it finds, each with file, line and field, so an engineer fixes a
site file in one pass instead of one error at a time.
"""

from __future__ import annotations

import math
import re
import reprlib
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from db.calibration import Calibration, CalibrationError
from db.errors import TopsideError
from db.site import (
    AXES,
    DEFAULT_HEAVE_SPEED_LIMIT_MPS,
    DEFAULT_WINDOW_MIN_S,
    Camera,
    CameraPose,
    Cone,
    Pair,
    Single,
    Site,
    dictionary_modules,
    dictionary_size,
    id_problem,
    nesting_line,
)

MAX_SITE_BYTES = 1_000_000
# A real installation has a handful of each; no ArUco dictionary has more than 1024 markers, so
# no site has more pairs or singles than that, nor more cones or cameras.
MAX_ENTRIES = 1024
MAX_NESTING = 8  # a site file needs 2 ([[cone]]; pose = { ... } and axes = [ ... ] 1)
MAX_BOARD_SIDE = 10  # markers along a target board's side: a 10 x 10 board is 100 ids a target
MAX_PATH_CHARS = 4096  # a calibration's path (PATH_MAX)
MAX_SHOWN = 10  # known names listed in a problem


def _show(value: object) -> str:
    """A value as one short line, whatever it holds (repr escapes newlines and controls)."""
    return _REPR.repr(value)


_REPR = reprlib.Repr()
_REPR.maxstring = _REPR.maxother = 60
_REPR.maxlevel = 2


def _label(key: str) -> str:
    """A key as a field name: as written when it is a bare TOML key, else quoted, no spaces."""
    if re.fullmatch(r"[A-Za-z0-9_\-]{1,64}", key):
        return key
    return _show(key).replace(" ", "\\x20")


def _names(names: set) -> str:
    shown = sorted(str(n) for n in names)
    more = f", ... {len(shown) - MAX_SHOWN} more" if len(shown) > MAX_SHOWN else ""
    return ", ".join(_show(n).strip("'") for n in shown[:MAX_SHOWN]) + more or "none"


@dataclass(frozen=True)
class Problem:
    """One thing wrong in a site file: where (file, line, field) and what."""

    file: str
    line: int
    field: str
    message: str

    def __str__(self) -> str:
        return f"{self.file}:{self.line}: {self.field}: {self.message}"


class SiteError(TopsideError, ValueError):
    """A site file with one or more problems; str() lists them one per line."""

    def __init__(self, problems: list[Problem]):
        self.problems = problems
        super().__init__("\n".join(str(p) for p in problems))


class _Locator:
    """Finds the line of a table entry or key in TOML text (tomllib gives no positions)."""

    _header = re.compile(r"^\s*\[(\[)?\s*([A-Za-z0-9_.\-]+)\s*\]?\]\s*(#.*)?$")
    _key = re.compile(r"^\s*([A-Za-z0-9_\-]+)\s*=")

    def __init__(self, text: str):
        # (table, index) -> (line, key -> line): one look-up per problem, however many entries
        self.sections: dict[tuple[str, int], tuple[int, dict[str, int]]] = {}
        counts: dict[str, int] = {}
        keys: dict[str, int] = {}
        self.sections[("", 0)] = (1, keys)
        for number, line in enumerate(text.splitlines(), start=1):
            if m := self._header.match(line):
                name = m.group(2)
                index = counts.get(name, 0)
                counts[name] = index + 1
                keys = {}
                self.sections.setdefault((name, index), (number, keys))
            elif m := self._key.match(line):
                keys.setdefault(m.group(1), number)

    def line(self, table: str, index: int = 0, key: str | None = None) -> int:
        line, keys = self.sections.get((table, index), (1, {}))
        return keys.get(key, line) if key else line


_CONE_FIELDS = {
    "name": str,
    "x_m": float,
    "y_m": float,
    "z_m": float,
    "d_max_m": float,
    "d_min_m": float,
    "s_m": float,
    "tolerance_m": float,
}
_PAIR_FIELDS = {
    "id": str,
    "cone": str,
    "jacket_marker": int,
    "topside_marker": int,
    "marker_size_m": float,
    "h_m": float,
    "board_rows": int,
    "board_cols": int,
    "board_gap_m": float,
    "lever_x_m": float,
    "lever_y_m": float,
}
_SINGLE_FIELDS = {"id": str, "marker": int, "marker_size_m": float}
_CAMERA_FIELDS = {
    "id": str,
    "source": str,
    "calibration": str,
    "pairs": list,
    "singles": list,
    "yaw_deg": float,
    "axes": list,
    "pose": dict,
    "endpoint": str,
    "flight_min": float,
    "datagrams": bool,
    "link_kbps": float,
}
_POSE_FIELDS = {
    "x_m": float,
    "y_m": float,
    "z_m": float,
    "yaw_deg": float,
    "pitch_deg": float,
    "roll_deg": float,
}
_SITE_FIELDS = {
    "name": str,
    "dictionary": str,
    "heave_speed_limit_mps": float,
    "window_min_s": float,
}
_OPTIONAL = {
    "tolerance_m",
    "heave_speed_limit_mps",
    "window_min_s",
    "calibration",
    "pairs",
    "singles",
    "pose",
    "pitch_deg",
    "roll_deg",
    "dictionary",
    "board_rows",
    "board_cols",
    "board_gap_m",
    "endpoint",
    "flight_min",
    "datagrams",
    "link_kbps",
    "lever_x_m",
    "lever_y_m",
}


_ENDPOINT = re.compile(r"(tcp://[A-Za-z0-9.\-\[\]:*]+:\d{1,5}|ipc://\S+)")


class _Reader:
    def __init__(self, path: Path, text: str):
        self.file = str(path)
        self.where = _Locator(text)
        self.problems: list[Problem] = []

    def problem(self, table: str, index: int, key: str | None, label: str, message: str) -> None:
        line = self.where.line(table, index, key)
        self.problems.append(Problem(self.file, line, label, message))

    def fields(
        self,
        table: str,
        index: int,
        raw: object,
        spec: dict[str, type],
        inline: tuple[str, int, str] | None = None,
    ) -> dict | None:
        """Type-checks one table entry against spec; None when it is unusable.

        inline: (table, index, key) of an inline table such as a camera's `pose = { ... }`,
        whose problems are reported at that key's line and under that key's name.
        """
        label = f"{table}[{index}]" if table != "site" else table
        if inline is not None:
            label = f"{inline[0]}[{inline[1]}].{inline[2]}"

        def say(key: str | None, field_label: str, message: str) -> None:
            if inline is not None:
                self.problem(inline[0], inline[1], inline[2], field_label, message)
            else:
                self.problem(table, index, key, field_label, message)

        if not isinstance(raw, dict):
            say(None, label, f"must be a table, not {type(raw).__name__}")
            return None
        out: dict = {}
        for key in raw:
            if key not in spec:
                known = ", ".join(spec)
                say(key, f"{label}.{_label(key)}", f"unknown field (known: {known})")
        for key, kind in spec.items():
            if key not in raw:
                if key not in _OPTIONAL:
                    say(None, f"{label}.{key}", "missing")
                continue
            value = raw[key]
            ok = isinstance(value, kind) and (kind is bool or not isinstance(value, bool))
            if kind is float and isinstance(value, int) and not isinstance(value, bool):
                value, ok = float(value), True
            if kind is float and ok and not math.isfinite(value):
                ok = False
            if not ok:
                say(key, f"{label}.{key}", f"must be {kind.__name__}, got {_show(value)}")
                continue
            if kind is list and len(value) > MAX_ENTRIES:
                say(key, f"{label}.{key}", f"more than {MAX_ENTRIES} entries")
                continue
            is_id = key == "id" or (table == "cone" and key == "name")
            if is_id and (why := id_problem(value)):
                say(key, f"{label}.{key}", f"{_show(value)} {why}")
                continue
            out[key] = value
        return out

    def positive(self, table: str, index: int, entry: dict, key: str, label: str) -> None:
        if key in entry and entry[key] <= 0:
            self.problem(table, index, key, f"{label}.{key}", f"must be > 0, got {entry[key]}")

    def board_side(self, index: int, entry: dict, key: str, label: str) -> None:
        """A board's rows or columns: 1 to MAX_BOARD_SIDE (dropped from entry otherwise)."""
        if key in entry and not 0 < entry[key] <= MAX_BOARD_SIDE:
            self.problem(
                "pair", index, key, f"{label}.{key}",
                f"must be 1 to {MAX_BOARD_SIDE} markers, got {_show(entry.pop(key))}",
            )  # fmt: skip


def _is_str(raw: dict, key: str) -> bool:
    return isinstance(raw.get(key), str)


def parse_site(path: str | Path, *, check_files: bool = True) -> Site:
    """Reads and validates a site file; raises SiteError listing every problem found."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:  # never more than the limit into memory (/dev/zero...)
            data_bytes = fh.read(MAX_SITE_BYTES + 1)
    except OSError as exc:
        raise SiteError([Problem(str(path), 0, "file", f"cannot read: {exc.strerror}")]) from None
    if len(data_bytes) > MAX_SITE_BYTES:
        raise SiteError(
            [Problem(str(path), 0, "file", f"larger than {MAX_SITE_BYTES} bytes; not a site file")]
        )
    deep = f"nested deeper than {MAX_NESTING} levels ([, {{ or a dotted key): not a site file"
    try:
        text = data_bytes.decode("utf-8")
        if (line := nesting_line(text, MAX_NESTING, toml=True)) is not None:
            raise SiteError([Problem(str(path), line, "toml", deep)])
        data = tomllib.loads(text)
    except UnicodeDecodeError as exc:
        line = data_bytes.count(b"\n", 0, exc.start) + 1
        raise SiteError([Problem(str(path), line, "file", "not UTF-8 text")]) from None
    except tomllib.TOMLDecodeError as exc:
        m = re.search(r"line (\d+)", str(exc))
        line = int(m.group(1)) if m else 1
        raise SiteError([Problem(str(path), line, "toml", f"syntax error: {exc}")]) from None
    except RecursionError:  # what the scan above missed, should it miss any
        raise SiteError([Problem(str(path), 1, "toml", deep)]) from None

    r = _Reader(path, text)
    for key in data:
        if key not in ("site", "cone", "pair", "camera", "single"):
            r.problem(
                key, 0, None, _label(key),
                "unknown table (known: site, cone, pair, camera, single)",
            )  # fmt: skip

    head = r.fields("site", 0, data.get("site", {}), _SITE_FIELDS) or {}
    for key in ("heave_speed_limit_mps", "window_min_s"):
        r.positive("site", 0, head, key, "site")
    dictionary = head.get("dictionary", "DICT_ARUCO_MIP_36h12")
    n_ids, modules = 0, 8
    try:
        n_ids = dictionary_size(dictionary)
        modules = dictionary_modules(dictionary)
    except ValueError as exc:
        r.problem("site", 0, "dictionary", "site.dictionary", str(exc))

    def entries(table: str) -> list:
        raw = data.get(table, [])
        if not isinstance(raw, list):
            r.problem(table, 0, None, table, f"write it as [[{table}]] entries")
            return []
        if len(raw) > MAX_ENTRIES:
            raise SiteError(
                [Problem(r.file, r.where.line(table, MAX_ENTRIES), table,
                         f"more than {MAX_ENTRIES} [[{table}]] entries: not a real site")]
            )  # fmt: skip
        return raw

    cones: list[Cone] = []
    seen_cones: set[str] = set()
    for i, raw in enumerate(entries("cone")):
        e = r.fields("cone", i, raw, _CONE_FIELDS)
        if e is None:
            continue
        label = f"cone[{i}]"
        for key in ("d_max_m", "d_min_m", "s_m", "tolerance_m"):
            r.positive("cone", i, e, key, label)
        if e.get("d_min_m", 0) > e.get("d_max_m", math.inf):
            r.problem("cone", i, "d_min_m", f"{label}.d_min_m", "larger than d_max_m")
        if "name" in e and e["name"] in seen_cones:
            r.problem("cone", i, "name", f"{label}.name", f"cone {_show(e['name'])} defined twice")
        elif len(e) >= len(_CONE_FIELDS) - 1 and all(
            k in e for k in _CONE_FIELDS if k not in _OPTIONAL
        ):
            cones.append(Cone(**e))
            seen_cones.add(e["name"])
    cone_names = {c.name for c in cones} | {
        raw["name"] for raw in entries("cone") if isinstance(raw, dict) and _is_str(raw, "name")
    }

    pairs: list[Pair] = []
    seen_pairs: set[str] = set()
    marker_owner: dict[int, tuple[str, int]] = {}

    def claim_marker(table: str, i: int, key: str, label: str, marker: int, n: int = 1) -> None:
        """Claims ids marker .. marker + n - 1 (a board's), each once in the site."""
        if n_ids and not (marker >= 0 and marker + n <= n_ids):
            ids = f"marker id {marker}" if n == 1 else f"marker ids {marker}..{marker + n - 1}"
            r.problem(table, i, key, label, f"{ids} not in {dictionary} (0..{n_ids - 1})")
            return
        for k in range(n):
            claim_one(table, i, key, label, marker + k)

    def claim_one(table: str, i: int, key: str, label: str, marker: int) -> None:
        if marker in marker_owner:
            other, line = marker_owner[marker]
            r.problem(
                table, i, key, label, f"marker id {marker} used twice (also {other}, line {line})"
            )
        else:
            marker_owner[marker] = (label, r.where.line(table, i, key))

    for i, raw in enumerate(entries("pair")):
        e = r.fields("pair", i, raw, _PAIR_FIELDS)
        if e is None:
            continue
        label = f"pair[{i}]"
        r.positive("pair", i, e, "marker_size_m", label)
        r.positive("pair", i, e, "h_m", label)
        if "cone" in e and e["cone"] not in cone_names:
            r.problem(
                "pair", i, "cone", f"{label}.cone",
                f"unknown cone {_show(e['cone'])} (cones: {_names(cone_names)})",
            )  # fmt: skip
        for key in ("board_rows", "board_cols"):
            r.board_side(i, e, key, label)
        n_board = max(e.get("board_rows", 1), 1) * max(e.get("board_cols", 1), 1)
        gap = e.get("board_gap_m", 0.0)
        if n_board > 1 and "marker_size_m" in e:
            least = 2 * e["marker_size_m"] / modules  # both markers' white quiet zones
            if gap < least - 1e-9:
                r.problem(
                    "pair", i, "board_gap_m", f"{label}.board_gap_m",
                    f"{gap} m is under two modules ({least:.3f} m): the markers' quiet zones "
                    "would overlap and they would not be detected",
                )  # fmt: skip
        for key in ("jacket_marker", "topside_marker"):
            if key in e:
                claim_marker("pair", i, key, f"{label}.{key}", e[key], n_board)
        if "id" in e and e["id"] in seen_pairs:
            r.problem("pair", i, "id", f"{label}.id", f"pair {_show(e['id'])} defined twice")
        elif all(k in e for k in _PAIR_FIELDS if k not in _OPTIONAL):
            pairs.append(Pair(**e))
            seen_pairs.add(e["id"])
    # Entries with problems of their own still count as known, so no error cascades from them.
    pair_ids = {
        raw["id"] for raw in entries("pair") if isinstance(raw, dict) and _is_str(raw, "id")
    }

    singles: list[Single] = []
    for i, raw in enumerate(entries("single")):
        e = r.fields("single", i, raw, _SINGLE_FIELDS)
        if e is None:
            continue
        r.positive("single", i, e, "marker_size_m", f"single[{i}]")
        if "marker" in e:
            claim_marker("single", i, "marker", f"single[{i}].marker", e["marker"])
        if all(k in e for k in _SINGLE_FIELDS):
            singles.append(Single(**e))
    single_ids = {
        raw["id"] for raw in entries("single") if isinstance(raw, dict) and _is_str(raw, "id")
    }

    cameras: list[Camera] = []
    seen_cameras: set[str | None] = set()
    for i, raw in enumerate(entries("camera")):
        e = r.fields("camera", i, raw, _CAMERA_FIELDS)
        if e is None:
            continue
        label = f"camera[{i}]"
        name = e.get("id", f"#{i}")
        if "id" in e and e["id"] in seen_cameras:
            r.problem("camera", i, "id", f"{label}.id", f"camera {_show(e['id'])} defined twice")
        seen_cameras.add(e.get("id"))
        calib = e.get("calibration")
        if not calib:
            r.problem(
                "camera", i, None, f"{label}.calibration", f"camera '{name}' has no calibration"
            )
        elif len(calib) > MAX_PATH_CHARS or "\0" in calib:
            r.problem(
                "camera", i, "calibration", f"{label}.calibration",
                f"{_show(calib)} is not a path (a NUL, or more than {MAX_PATH_CHARS} characters)",
            )  # fmt: skip
        elif check_files:
            cpath = Path(calib) if Path(calib).is_absolute() else path.parent / calib
            if not _is_file(cpath):
                r.problem("camera", i, "calibration", f"{label}.calibration", f"no file {cpath}")
            else:
                try:
                    Calibration.load(cpath)
                except CalibrationError as exc:
                    r.problem("camera", i, "calibration", f"{label}.calibration", str(exc))
        for key in ("pairs", "singles", "axes"):
            if key in e and not all(isinstance(v, str) for v in e[key]):
                r.problem("camera", i, key, f"{label}.{key}", "must be a list of names (strings)")
                e[key] = [v for v in e[key] if isinstance(v, str)]
        for p in e.get("pairs", []):
            if p not in pair_ids:
                r.problem("camera", i, "pairs", f"{label}.pairs", f"unknown pair {_show(p)}")
        for s in e.get("singles", []):
            if s not in single_ids:
                r.problem("camera", i, "singles", f"{label}.singles", f"unknown single {_show(s)}")
        axes = e.get("axes", [])
        if not axes or any(a not in AXES for a in axes) or len(set(axes)) != len(axes):
            r.problem(
                "camera",
                i,
                "axes",
                f"{label}.axes",
                f"must list vessel axes from x, y, z, got {_show(axes)}",
            )
        if not e.get("pairs") and not e.get("singles"):
            r.problem(
                "camera", i, None, f"{label}.pairs", f"camera '{name}' sees no pair or single"
            )
        endpoint = e.get("endpoint")
        if endpoint is not None and not _ENDPOINT.fullmatch(endpoint):
            r.problem(
                "camera", i, "endpoint", f"{label}.endpoint",
                f"{_show(endpoint)} is not a ZeroMQ endpoint like tcp://192.168.1.20:5601",
            )  # fmt: skip
        flight = e.get("flight_min")
        if flight is not None and not 0 < flight <= 600:
            r.problem(
                "camera", i, "flight_min", f"{label}.flight_min",
                f"a drone's flight time of {flight:g} min: give 1 to 600",
            )  # fmt: skip
        link_kbps = e.get("link_kbps")
        if link_kbps is not None and not 1 <= link_kbps <= 10_000_000:
            r.problem(
                "camera", i, "link_kbps", f"{label}.link_kbps",
                f"a link of {link_kbps:g} kbit/s: give 1 to 10000000",
            )  # fmt: skip
        pose = None
        if "pose" in e:
            p = r.fields("pose", 0, e["pose"], _POSE_FIELDS, inline=("camera", i, "pose"))
            if p is not None and all(k in p for k in ("x_m", "y_m", "z_m", "yaw_deg")):
                pose = CameraPose(**p)
        if e.get("singles") and pose is None:
            r.problem("camera", i, None, f"{label}.pose", "a camera tracking singles needs a pose")
        if all(k in e for k in ("id", "source", "yaw_deg", "axes")):
            cameras.append(
                Camera(
                    id=e["id"],
                    source=e["source"],
                    calibration=calib,
                    pairs=tuple(e.get("pairs", [])),
                    yaw_deg=e["yaw_deg"],
                    axes=tuple(axes),
                    singles=tuple(e.get("singles", [])),
                    pose=pose,
                    endpoint=e.get("endpoint"),
                    flight_min=flight,
                    datagrams=e.get("datagrams", False),
                    link_kbps=link_kbps,
                )
            )
    if not cones:
        r.problem("cone", 0, None, "cone", "no [[cone]] entries")
    if not cameras:
        r.problem("camera", 0, None, "camera", "no [[camera]] entries")
    if r.problems:
        raise SiteError(sorted(r.problems, key=lambda p: p.line))
    return Site(
        name=head["name"],
        dictionary=dictionary,
        path=path,
        cones=tuple(cones),
        pairs=tuple(pairs),
        cameras=tuple(cameras),
        singles=tuple(singles),
        heave_speed_limit_mps=head.get("heave_speed_limit_mps", DEFAULT_HEAVE_SPEED_LIMIT_MPS),
        window_min_s=head.get("window_min_s", DEFAULT_WINDOW_MIN_S),
    )


def _is_file(path: Path) -> bool:
    try:
        return path.is_file()
    except (OSError, ValueError):  # a name too long for the file system
        return False


@dataclass
class SiteWriter:
    """Writes a Site back to TOML (the renderer writes the site of every bundle)."""

    lines: list[str] = field(default_factory=list)

    @staticmethod
    def _value(v: object) -> str:
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(SiteWriter._value(x) for x in v) + "]"
        if isinstance(v, float):
            return repr(round(v, 9))
        return str(v)

    def table(self, header: str, values: dict) -> None:
        """One TOML table: its header, then a line per value set."""
        self.lines.append(header)
        for k, v in values.items():
            if v is None or (isinstance(v, tuple) and not v and k in _OPTIONAL):
                continue
            if isinstance(v, dict):
                inner = ", ".join(f"{ik} = {self._value(iv)}" for ik, iv in v.items())
                self.lines.append(f"{k} = {{ {inner} }}")
            else:
                self.lines.append(f"{k} = {self._value(v)}")
        self.lines.append("")


def site_to_toml(site: Site) -> str:
    """The site as a site file that parse_site reads back to the same Site."""
    from dataclasses import asdict

    w = SiteWriter()
    head: dict = {"name": site.name, "dictionary": site.dictionary}
    if site.heave_speed_limit_mps != DEFAULT_HEAVE_SPEED_LIMIT_MPS:
        head["heave_speed_limit_mps"] = site.heave_speed_limit_mps
    if site.window_min_s != DEFAULT_WINDOW_MIN_S:
        head["window_min_s"] = site.window_min_s
    w.table("[site]", head)
    for c in site.cones:
        w.table("[[cone]]", asdict(c))
    for p in site.pairs:
        values = asdict(p)
        if p.board_size == 1:
            for key in ("board_rows", "board_cols", "board_gap_m"):
                values.pop(key)
        if p.lever_x_m == 0.0 and p.lever_y_m == 0.0:
            values.pop("lever_x_m")
            values.pop("lever_y_m")
        w.table("[[pair]]", values)
    for s in site.singles:
        w.table("[[single]]", asdict(s))
    for cam in site.cameras:
        values = asdict(cam)
        if cam.pose is None:
            values.pop("pose")
        if not cam.datagrams:
            values.pop("datagrams")
        w.table("[[camera]]", values)
    return "\n".join(w.lines)
