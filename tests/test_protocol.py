"""The wire format: what is encoded decodes to the same; garbage, truncation, oversize and wrong
versions raise ProtocolError with one line, never anything else."""

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from worker import protocol
from worker.protocol import ProtocolError
from worker.snapshot import encode_jpeg


def meas_body(**over) -> dict:
    body = {
        "camera": "cam1",
        "seq": 3,
        "frame": 7,
        "t_s": 1.7e9,
        "pairs": [
            {
                "pair": "a1",
                "cone": "A",
                "offset_m": np.array([0.1, -0.2, 1.5]),
                "cov_m2": (np.eye(3) * 1e-6).reshape(9),
                "reproj_px": 0.1,
                "jacket_px": 80.0,
                "topside_px": 81.0,
            }
        ],
    }
    body.update(over)
    return body


def test_a_measurement_round_trips():
    msg = protocol.decode(protocol.encode("meas", "cam1", meas_body()))
    assert (msg.kind, msg.name) == ("meas", "cam1")
    (m,) = protocol.measurements(msg)
    assert m.camera == "cam1" and m.frame == 7 and m.t_s == 1.7e9
    assert np.allclose(m.offset_m, [0.1, -0.2, 1.5]) and m.cov_m2.shape == (3, 3)


@pytest.mark.parametrize(
    "frames, words",
    [
        ([b"meas.cam1"], "expected 2 frames"),
        ([b"meas.cam1", b"x", b"y"], "expected 2 frames"),
        ([b"nope.cam1", msgpack.packb({"v": 1})], "unknown topic"),
        ([b"meas.cam1", b"\xc1\xc1"], "not msgpack"),
        ([b"meas.cam1", msgpack.packb([1, 2])], "not a map"),
        ([b"meas.cam1", msgpack.packb({"v": 99})], "schema version 99"),
        ([b"meas.cam1", b"\x00" * (protocol.MAX_MESSAGE_BYTES + 1)], "at most"),
        ([b"m" * 200, b""], "topic of 200 bytes"),
    ],
)
def test_bad_envelopes_are_named(frames, words):
    with pytest.raises(ProtocolError, match=words):
        protocol.decode(frames)


@pytest.mark.parametrize(
    "body, words",
    [
        (meas_body(seq="3"), "field seq is a str"),
        (meas_body(t_s=float("nan")), "field t_s is nan"),
        (meas_body(pairs=[{"pair": "a1"}]), r"pairs\[0\]: field cone missing"),
        (meas_body(pairs=[5]), r"pairs\[0\] is not a map"),
    ],
)
def test_bad_fields_are_named(body, words):
    frames = protocol.encode("meas", "cam1", body)
    with pytest.raises(ProtocolError, match=words):
        protocol.decode(frames)


def test_a_short_offset_vector_is_refused():
    body = meas_body()
    body["pairs"][0]["offset_m"] = [0.1, 0.2]
    with pytest.raises(ProtocolError, match="offset_m must be 3 numbers"):
        protocol.decode(protocol.encode("meas", "cam1", body))


@settings(max_examples=400, deadline=None)
@given(topic=st.binary(max_size=40), body=st.binary(max_size=300))
def test_random_bytes_never_raise_anything_but_protocol_errors(topic, body):
    try:
        protocol.decode([topic, body])
    except ProtocolError as exc:
        assert "\n" not in str(exc)


@settings(max_examples=300, deadline=None)
@given(cut=st.integers(min_value=0, max_value=400), flip=st.integers(min_value=0, max_value=400))
def test_truncated_or_flipped_messages_are_refused_cleanly(cut, flip):
    topic, payload = protocol.encode("meas", "cam1", meas_body())
    damaged = bytearray(payload[: min(cut, len(payload))] if cut < len(payload) else payload)
    if damaged and flip < len(damaged):
        damaged[flip] ^= 0xFF
    try:
        msg = protocol.decode([topic, bytes(damaged)])
    except ProtocolError:
        return
    protocol.measurements(msg)  # what passes the checks is usable


def _pair_with(**over) -> dict:
    body = meas_body()
    body["pairs"][0].update(over)
    return body


@pytest.mark.parametrize(
    "body, words",
    [
        (_pair_with(cov_m2=[0.0] * 9), "cov_m2 is not positive definite"),
        (_pair_with(cov_m2=[1e-6, 0, 0, 0, -1e-6, 0, 0, 0, 1e-6]), "not positive definite"),
        (_pair_with(cov_m2=[1e-6, 1e-7, 0, 0, 1e-6, 0, 0, 0, 1e-6]), "not symmetric"),
        (_pair_with(offset_m=[1e300, 0.0, 0.0]), "offset_m beyond"),
        (meas_body(seq=2**64 - 1), "field seq is out of range"),
        (meas_body(frame=2**63), "field frame is out of range"),
    ],
)
def test_values_the_hub_cannot_fuse_or_store_are_refused(body, words):
    """A singular covariance made the hub's fusion raise; a seq beyond 64-bit signed made every
    store flush raise OverflowError (not sqlite3.Error) and so stopped the hub."""
    with pytest.raises(ProtocolError, match=words):
        protocol.decode(protocol.encode("meas", "cam1", body))


def snap_body(**over) -> dict:
    jpeg = encode_jpeg(np.full((36, 64, 3), 90, np.uint8))
    body = {"camera": "cam1", "seq": 0, "t_s": 1.7e9, "frame": 12, "width_px": 64,
            "height_px": 36, "jpeg": jpeg}  # fmt: skip
    body.update(over)
    return body


def test_a_snapshot_round_trips_with_its_jpeg_as_bytes():
    msg = protocol.decode(protocol.encode("snap", "cam1", snap_body()))
    assert (msg.kind, msg.name) == ("snap", "cam1")
    assert isinstance(msg.body["jpeg"], bytes) and msg.body["jpeg"] == snap_body()["jpeg"]


@pytest.mark.parametrize(
    "body, words",
    [
        (snap_body(jpeg="not bytes"), "field jpeg is a str"),
        (
            snap_body(jpeg=b"\x89PNG\r\n\x1a\n"),
            r"field jpeg is not a JPEG \(no start-of-image marker FF D8\)",
        ),
        (snap_body(jpeg=b"\xff\xd8" + bytes(protocol.MAX_SNAP_BYTES)), "field jpeg of .* bytes"),
        (snap_body(width_px=0), "field width_px is 0"),
        (snap_body(height_px=100_000), "field height_px is 100000"),
        (snap_body(frame=1.5), "field frame is a float"),
        ({k: v for k, v in snap_body().items() if k != "t_s"}, "field t_s missing"),
    ],
)
def test_bad_snapshots_are_named(body, words):
    with pytest.raises(ProtocolError, match=rf"snap\.cam1: {words}"):
        protocol.decode(protocol.encode("snap", "cam1", body))


# ---------------------------------------------------------------- any multipart message

SCALARS = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**63), 2**64 - 1), st.floats(),
    st.text(max_size=12), st.binary(max_size=12),
)  # fmt: skip
VALUES = st.recursive(
    SCALARS,
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=12,
)
FIELDS = sorted(
    {*protocol.MEAS_SCHEMA, *protocol.HEALTH_SCHEMA, *protocol.SNAP_SCHEMA,
     *protocol.OPTIONAL["meas"], *protocol.OPTIONAL["health"]}
)  # fmt: skip
TOPICS = [protocol.topic(k, "cam1") for k in protocol.KINDS] + [b"meas.", b"x.cam1", b"\xff.cam1"]


def well_formed(kind: str) -> dict:
    """A body of the kind that decodes, to damage field by field."""
    if kind == "meas":
        return protocol.encode("meas", "cam1", meas_body())
    if kind == "snap":
        return protocol.encode("snap", "cam1", snap_body())
    return protocol.encode(
        "health", "cam1", {"camera": "cam1", "seq": 1, "t_s": 1.7e9, "state": "live", "fps": 30.0}
    )


@st.composite
def multipart(draw) -> list[bytes]:
    """Garbage frames, a real message with fields replaced by any msgpack value (the schema's
    version too), cut short, with frames added or taken away, or grown beyond the limits."""
    how = draw(st.sampled_from(["frames", "fields", "cut", "extra", "oversized"]))
    if how == "frames":
        return draw(st.lists(st.binary(max_size=64), max_size=5))
    kind = draw(st.sampled_from(["meas", "health", "snap"]))
    topic, payload = well_formed(kind)
    body = msgpack.unpackb(payload)
    if how == "fields":
        if kind == "meas" and draw(st.booleans()):
            pair = body["pairs"][0]
            pair.update(draw(st.dictionaries(st.sampled_from(sorted(pair)), VALUES, max_size=3)))
        body.update(draw(st.dictionaries(st.sampled_from([*FIELDS, "v"]), VALUES, max_size=4)))
        return [draw(st.sampled_from([topic, *TOPICS])), msgpack.packb(body, use_bin_type=True)]
    if how == "cut":
        return [topic, payload[: draw(st.integers(0, len(payload)))]]
    if how == "extra":
        frames = [topic, payload, *draw(st.lists(st.binary(max_size=8), min_size=1, max_size=3))]
        return frames if draw(st.booleans()) else frames[draw(st.integers(0, 1)) :][:1]
    return [topic, payload + b"\x00" * (protocol.MAX_MESSAGE_BYTES + 1 - len(payload))]


@settings(max_examples=600, deadline=None)
@given(frames=multipart())
def test_any_multipart_message_decodes_or_raises_one_protocol_error_of_one_line(frames):
    """Whatever comes: a ProtocolError with one line, or a message whose every field the hub
    reads is of its kind (the hub died on a list of strings as unknown_ids, and every tick
    after a heartbeat with lists in markers_seen)."""
    try:
        msg = protocol.decode(frames)
    except ProtocolError as exc:
        assert "\n" not in str(exc) and 0 < len(str(exc)) < 300
        return
    if msg.kind == "meas":
        protocol.measurements(msg)
        for key in ("unknown_ids", "foreign_ids", "duplicate_ids"):
            assert all(isinstance(int(i), int) for i in msg.body.get(key) or [])
    if msg.kind == "health":
        assert msg.body["state"] in protocol.HEALTH_STATES
        set(msg.body.get("markers_seen") or [])  # hashable ids, as the rules take them


@settings(max_examples=200, deadline=None)
@given(version=VALUES.filter(lambda v: not (type(v) is int and v == protocol.SCHEMA_VERSION)))
def test_any_other_schema_version_is_refused_by_name(version):
    """True and 1.0 too: they are == 1 in Python, and were taken for version 1."""
    topic, payload = protocol.encode("meas", "cam1", meas_body())
    body = {**msgpack.unpackb(payload), "v": version}
    with pytest.raises(ProtocolError, match=r"^meas\.cam1: schema version .*, this build reads 1$"):
        protocol.decode([topic, msgpack.packb(body, use_bin_type=True)])
