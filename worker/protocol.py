"""The wire format between workers, the hub and consoles (docs/protocol.md).

Every message is a ZeroMQ multipart message of two frames: the topic (ASCII, e.g.
b"meas.stern-a") and the body, a msgpack map with the schema version under "v". Never pickle:
a message is data, and a decoder that meets garbage raises ProtocolError with one line saying
what was wrong, so the hub can count it and carry on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from db.errors import TopsideError
from db.site import DEFAULT_PORT
from worker.geometry import is_symmetric

SCHEMA_VERSION = 1

# What the wire's timing means, each defined once: workers, the hub and consoles agree on them.
HEARTBEAT_S = 0.5  # a worker's heartbeat: twice the 1 Hz asked for, so a late one still makes 1 Hz
CAMERA_LOST_S = 2.0  # no heartbeat for this long: the hub reports the camera lost
DEFAULT_HUB = (
    f"tcp://127.0.0.1:{DEFAULT_PORT}"  # a hub publishes here; its control socket: port + 1
)

# Alarm priorities as alarm messages carry them (1 the most urgent, as ISA-18.2 ranks them).
HIGH, MEDIUM, LOW, INFO = 1, 2, 3, 4
PRIORITY_WORDS = {HIGH: "high", MEDIUM: "medium", LOW: "low", INFO: "info"}
MAX_MESSAGE_BYTES = 4 * 1024 * 1024  # a snapshot JPEG fits; anything larger is refused
MAX_TOPIC_BYTES = 128
MAX_ITEMS = 256  # pairs, ids, ... in one message
MAX_REPLAY = 1000  # meas bodies in one replay message (a worker sends 200 at most)
MAX_INT = 2**63 - 1  # what SQLite's INTEGER holds; msgpack carries up to 2**64 - 1
MAX_OFFSET_M = 1000.0  # an offset from set-down beyond this is garbage, not a measurement
MAX_SNAP_BYTES = 1024 * 1024  # a snapshot's JPEG (the worker's: 960 px wide, about 40 kB)
MAX_SNAP_PX = 4096  # its width and height
JPEG_SOI = b"\xff\xd8"  # every JPEG starts with the start-of-image marker

# resend: a hub asks a worker for meas seqs again; replay: the worker's answer (worker/spool.py).
# dgram: a hub asks a worker for its measurements as datagrams too; dkey: the worker's answer,
# the key they are signed under (worker/datagram.py).
KINDS = (
    "meas", "health", "snap", "cone", "alarm", "event", "session", "resend", "replay", "window",
    "dgram", "dkey",
)  # fmt: skip
SOURCE_STATES = ("opening", "live", "stalled", "reconnecting", "failed", "ended")
HEALTH_STATES = (*SOURCE_STATES, "lost")  # lost: the hub's word for a camera gone silent


class ProtocolError(TopsideError, ValueError):
    pass


def topic(kind: str, name: str) -> bytes:
    return f"{kind}.{name}".encode("ascii")


def encode(kind: str, name: str, body: dict[str, Any]) -> list[bytes]:
    """The two frames of one message; numpy arrays and scalars become lists and numbers."""
    payload = msgpack.packb({"v": SCHEMA_VERSION, **body}, default=_plain, use_bin_type=True)
    return [topic(kind, name), payload]


def _plain(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(f"cannot encode {type(o).__name__}")


@dataclass(frozen=True)
class Message:
    kind: str
    name: str  # the camera, cone, ... the topic names
    body: dict[str, Any]


def decode(frames: list[bytes]) -> Message:
    """Checks the envelope and the schema of the kinds with one; raises ProtocolError."""
    if len(frames) != 2:
        raise ProtocolError(f"expected 2 frames (topic, body), got {len(frames)}")
    raw_topic, payload = frames
    if len(raw_topic) > MAX_TOPIC_BYTES:
        raise ProtocolError(f"topic of {len(raw_topic)} bytes (at most {MAX_TOPIC_BYTES})")
    if len(payload) > MAX_MESSAGE_BYTES:
        raise ProtocolError(f"message of {len(payload)} bytes (at most {MAX_MESSAGE_BYTES})")
    try:
        kind, _, name = raw_topic.decode("ascii").partition(".")
    except UnicodeDecodeError:
        raise ProtocolError("topic is not ASCII") from None
    if kind not in KINDS or not name:
        raise ProtocolError(f"unknown topic {raw_topic[:40]!r} (kinds: {', '.join(KINDS)})")
    try:
        body = msgpack.unpackb(
            payload,
            raw=False,
            strict_map_key=True,
            max_bin_len=MAX_MESSAGE_BYTES,
            max_str_len=64 * 1024,
            max_array_len=4096,
            max_map_len=4096,
        )
    except Exception as exc:  # msgpack raises several types for malformed input
        raise ProtocolError(f"{kind}.{name}: body is not msgpack ({type(exc).__name__})") from None
    if not isinstance(body, dict):
        raise ProtocolError(f"{kind}.{name}: body is a {type(body).__name__}, not a map")
    v = body.get("v")
    if type(v) is not int or v != SCHEMA_VERSION:  # True and 1.0 are == 1 too
        raise ProtocolError(
            f"{kind}.{name}: schema version {repr(v)[:40]}, this build reads {SCHEMA_VERSION}"
        )
    schema = SCHEMAS.get(kind)
    if schema is not None:
        _check(body, schema, f"{kind}.{name}")
        _optional(body, OPTIONAL.get(kind, {}), f"{kind}.{name}")
        if kind == "health" and body["state"] not in HEALTH_STATES:
            raise ProtocolError(
                f"{kind}.{name}: field state is {body['state'][:40]!r} ({', '.join(HEALTH_STATES)})"
            )
        if kind == "meas":
            if len(body["pairs"]) > MAX_ITEMS:
                raise ProtocolError(f"{kind}.{name}: {len(body['pairs'])} pairs")
            for i, p in enumerate(body["pairs"]):
                if not isinstance(p, dict):
                    raise ProtocolError(f"{kind}.{name}: pairs[{i}] is not a map")
                _check(p, PAIR_SCHEMA, f"{kind}.{name}: pairs[{i}]")
                _optional(p, PAIR_OPTIONAL, f"{kind}.{name}: pairs[{i}]")
                _vector(p, "offset_m", 3, f"{kind}.{name}: pairs[{i}]")
                _vector(p, "cov_m2", 9, f"{kind}.{name}: pairs[{i}]")
                _offset_and_covariance(p, f"{kind}.{name}: pairs[{i}]")
        elif kind == "snap":
            _snapshot(body, f"{kind}.{name}")
        elif kind == "replay":
            _replay(body, f"{kind}.{name}")
        elif kind == "dgram" and not 0 < body["port"] < 65536:
            raise ProtocolError(f"{kind}.{name}: field port is {body['port']} (1 to 65535)")
        elif kind == "dgram" and len(body["nonce"]) != DGRAM_NONCE_BYTES:
            raise ProtocolError(f"{kind}.{name}: field nonce of {len(body['nonce'])} bytes, not 16")
        elif kind == "dkey" and len(body["key"]) != DKEY_BYTES:
            raise ProtocolError(f"{kind}.{name}: field key of {len(body['key'])} bytes, not 32")
    return Message(kind, name, body)


NUMBER = (int, float)
MEAS_SCHEMA = {"camera": str, "seq": int, "frame": int, "t_s": NUMBER, "pairs": list}
PAIR_SCHEMA = {
    "pair": str,
    "cone": str,
    "offset_m": list,
    "cov_m2": list,
    "reproj_px": NUMBER,
    "jacket_px": NUMBER,
    "topside_px": NUMBER,
}
HEALTH_SCHEMA = {"camera": str, "seq": int, "t_s": NUMBER, "state": str, "fps": NUMBER}
SNAP_SCHEMA = {
    "camera": str,
    "seq": int,
    "t_s": NUMBER,
    "frame": int,
    "width_px": int,
    "height_px": int,
    "jpeg": bytes,
}
RESEND_SCHEMA = {"camera": str, "from_seq": int, "to_seq": int}
REPLAY_SCHEMA = {"camera": str, "from_seq": int, "next_seq": int, "bodies": list}
DGRAM_SCHEMA = {"camera": str, "port": int, "nonce": bytes}
DKEY_SCHEMA = {"camera": str, "key": bytes, "pid": int, "started_s": NUMBER}
DKEY_BYTES = 32
DGRAM_NONCE_BYTES = 16
SCHEMAS = {
    "meas": MEAS_SCHEMA,
    "health": HEALTH_SCHEMA,
    "snap": SNAP_SCHEMA,
    "resend": RESEND_SCHEMA,
    "replay": REPLAY_SCHEMA,
    "dgram": DGRAM_SCHEMA,
    "dkey": DKEY_SCHEMA,
}

# Fields a body may leave out (or send as nil) but that the hub and its rules use when there:
# the kind of value each must be. A field not named here is carried, never looked into.
MAX_MARKER_ID = 1 << 20  # far above any ArUco dictionary's size
IDS, STR, NUM, INT, SIZE, PX_MAP, VEC3 = "ids", "str", "num", "int", "size", "px", "vec3"
OPTIONAL = {
    "meas": {"unknown_ids": IDS, "foreign_ids": IDS, "duplicate_ids": IDS},
    "health": {
        "source": STR, "proc_ms_p50": NUM, "proc_ms_p99": NUM, "frames": INT, "dropped": INT,
        "bad_frames": INT, "reconnects": INT, "snapshots": INT, "snap_ms": NUM,
        "markers_seen": IDS, "markers_expected": IDS, "marker_px": PX_MAP, "reproj_px": NUM,
        "last_error": STR, "last_frame_s": NUM, "frame_size": SIZE, "calib_size": SIZE,
        "host": STR, "pid": INT, "started_s": NUM, "version": STR,
        "spool_messages": INT, "spool_s": NUM, "spool_bytes": INT, "spool_oldest_seq": INT,
        "spool_evicted": INT, "datagram_hubs": INT, "datagrams_sent": INT,
    },
    "replay": {"oldest_seq": INT, "newest_seq": INT},
}  # fmt: skip
PAIR_OPTIONAL = {"local_m": VEC3, "solution": STR, "method": STR}


def _number(x) -> bool:
    return isinstance(x, NUMBER) and not isinstance(x, bool) and math.isfinite(x)


def _optional(body: dict, fields: dict, where: str) -> None:
    for key, kind in fields.items():
        value = body.get(key)
        if value is None:
            continue
        if kind == IDS:
            ok = (
                isinstance(value, list)
                and len(value) <= MAX_ITEMS
                and all(isinstance(i, int) and not isinstance(i, bool) for i in value)
                and all(0 <= i < MAX_MARKER_ID for i in value)
            )
            what = f"at most {MAX_ITEMS} marker ids (0 to {MAX_MARKER_ID - 1})"
        elif kind == STR:
            ok, what = isinstance(value, str), "a string"
        elif kind == NUM:
            ok, what = _number(value), "a finite number"
        elif kind == INT:
            ok = isinstance(value, int) and not isinstance(value, bool)
            ok = ok and -MAX_INT - 1 <= value <= MAX_INT
            what = "a 64-bit integer"
        elif kind == SIZE:
            ok = isinstance(value, list) and len(value) == 2
            ok = ok and all(isinstance(v, int) and 0 <= v <= 1 << 16 for v in value)
            what = "[width, height] in px"
        elif kind == PX_MAP:
            ok = isinstance(value, dict) and len(value) <= MAX_ITEMS
            ok = ok and all(k.isdigit() and _number(v) for k, v in value.items())
            what = "a map of marker id to px"
        else:
            ok = isinstance(value, list) and len(value) == 3 and all(map(_number, value))
            what = "3 finite numbers"
        if not ok:
            raise ProtocolError(f"{where}: field {key} must be {what}")


def _check(body: dict, schema: dict, where: str) -> None:
    for key, kind in schema.items():
        if key not in body:
            raise ProtocolError(f"{where}: field {key} missing")
        value = body[key]
        if isinstance(value, bool) or not isinstance(value, kind):
            raise ProtocolError(f"{where}: field {key} is a {type(value).__name__}")
        if isinstance(value, float) and not math.isfinite(value):
            raise ProtocolError(f"{where}: field {key} is {value}")
        if isinstance(value, int) and not -MAX_INT - 1 <= value <= MAX_INT:
            raise ProtocolError(f"{where}: field {key} is out of range")


def _vector(body: dict, key: str, n: int, where: str) -> None:
    v = body[key]
    if len(v) != n or not all(isinstance(x, NUMBER) and not isinstance(x, bool) for x in v):
        raise ProtocolError(f"{where}: field {key} must be {n} numbers")
    if not all(math.isfinite(x) for x in v):
        raise ProtocolError(f"{where}: field {key} is not finite")


def _snapshot(body: dict, where: str) -> None:
    for key in ("width_px", "height_px"):
        if not 1 <= body[key] <= MAX_SNAP_PX:
            raise ProtocolError(f"{where}: field {key} is {body[key]} (1 to {MAX_SNAP_PX})")
    jpeg = body["jpeg"]
    if len(jpeg) > MAX_SNAP_BYTES:
        raise ProtocolError(f"{where}: field jpeg of {len(jpeg)} bytes (at most {MAX_SNAP_BYTES})")
    if not jpeg.startswith(JPEG_SOI):
        raise ProtocolError(f"{where}: field jpeg is not a JPEG (no start-of-image marker FF D8)")


def _replay(body: dict, where: str) -> None:
    bodies = body["bodies"]
    if len(bodies) > MAX_REPLAY:
        raise ProtocolError(f"{where}: {len(bodies)} bodies (at most {MAX_REPLAY})")
    if not all(isinstance(b, bytes) for b in bodies):
        raise ProtocolError(f"{where}: field bodies must hold msgpack bytes")
    if body["next_seq"] < body["from_seq"]:
        raise ProtocolError(f"{where}: next_seq {body['next_seq']} before {body['from_seq']}")


def _offset_and_covariance(p: dict, where: str) -> None:
    """An offset within MAX_OFFSET_M; a covariance symmetric and positive definite (a zero or
    singular one would make the hub's fusion fail)."""
    if max(abs(float(x)) for x in p["offset_m"]) > MAX_OFFSET_M:
        raise ProtocolError(f"{where}: field offset_m beyond {MAX_OFFSET_M:g} m")
    C = np.array(p["cov_m2"], dtype=np.float64).reshape(3, 3)
    if not is_symmetric(C):
        raise ProtocolError(f"{where}: field cov_m2 is not symmetric")
    try:
        np.linalg.cholesky(C)
    except np.linalg.LinAlgError:
        raise ProtocolError(f"{where}: field cov_m2 is not positive definite") from None


# ---------------------------------------------------------------- bodies


def pair_body(m) -> dict[str, Any]:
    """One worker.measure.PairMeasurement as a map of the meas message."""
    return {
        "pair": m.pair,
        "cone": m.cone,
        "offset_m": [float(x) for x in m.offset_m],
        "cov_m2": [float(x) for x in np.asarray(m.cov_m2).reshape(9)],
        "local_m": [float(x) for x in m.local_m],
        "jacket_px": float(m.jacket_px),
        "topside_px": float(m.topside_px),
        "reproj_px": float(m.reproj_px),
        "solution": m.solution,
        "method": m.method,
        "roll_deg": float(m.roll_deg),
    }


@dataclass(frozen=True)
class WireMeasurement:
    """A pair measurement as the hub receives it: what the cone tracker and the store need."""

    t_s: float
    frame: int
    camera: str
    pair: str
    cone: str
    offset_m: np.ndarray
    cov_m2: np.ndarray
    reproj_px: float
    jacket_px: float
    topside_px: float
    solution: str
    roll_deg: float = 0.0  # the topside target turned in its plane against the jacket's


def _finite(value: Any) -> float:
    """An optional number of a message (older workers leave it out): 0 when absent or bad."""
    ok = isinstance(value, NUMBER) and not isinstance(value, bool) and math.isfinite(value)
    return float(value) if ok else 0.0


def measurements(msg: Message) -> list[WireMeasurement]:
    """The pair measurements of a decoded meas message."""
    b = msg.body
    return [
        WireMeasurement(
            t_s=float(b["t_s"]),
            frame=int(b["frame"]),
            camera=b["camera"],
            pair=p["pair"],
            cone=p["cone"],
            offset_m=np.array(p["offset_m"], dtype=np.float64),
            cov_m2=np.array(p["cov_m2"], dtype=np.float64).reshape(3, 3),
            reproj_px=float(p["reproj_px"]),
            jacket_px=float(p["jacket_px"]),
            topside_px=float(p["topside_px"]),
            solution=str(p.get("solution", "")),
            roll_deg=_finite(p.get("roll_deg", 0.0)),
        )
        for p in b["pairs"]
    ]


def resend_body(camera: str, from_seq: int, to_seq: int) -> dict[str, Any]:
    """A hub's request to a camera's worker: its meas seqs from_seq..to_seq again."""
    return {"camera": camera, "from_seq": int(from_seq), "to_seq": int(to_seq)}


def replay_body(camera: str, answer) -> dict[str, Any]:
    """A worker's answer (worker.spool.Answer) to a resend request."""
    return {
        "camera": camera,
        "from_seq": answer.from_seq,
        "next_seq": answer.next_seq,
        "oldest_seq": answer.oldest_seq,
        "newest_seq": answer.newest_seq,
        "bodies": answer.bodies,
    }


def replayed(msg: Message) -> list[Message]:
    """The meas messages a decoded replay message carries, each decoded and checked as a live
    one is; raises ProtocolError for the first that is not a meas message of that camera."""
    out = []
    for i, payload in enumerate(msg.body["bodies"]):
        try:
            inner = decode([topic("meas", msg.name), payload])
        except ProtocolError as exc:
            raise ProtocolError(f"replay.{msg.name}: bodies[{i}]: {exc}") from None
        if inner.body["camera"] != msg.name:
            raise ProtocolError(f"replay.{msg.name}: bodies[{i}] is of {inner.body['camera']!r}")
        out.append(inner)
    return out
