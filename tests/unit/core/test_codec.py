"""Codec round trips and the refusal of every kind of bad payload."""

from __future__ import annotations

import hashlib
import json
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from dlfo.wire import codec
from dlfo.wire import messages as m

finite32 = st.floats(-1e6, 1e6, allow_nan=False, width=32)


@settings(max_examples=40, deadline=None)
@given(pts=hnp.arrays("<f4", st.tuples(st.integers(0, 300), st.just(3)), elements=finite32),
       seq=st.integers(0, 2**40), stamp=st.integers(0, 2**62))
def test_pointcloud_roundtrip(pts, seq, stamp):
    msg = m.PointCloud(points=pts, seq=seq, stamp_ns=stamp, intensity=np.ones(len(pts), "<f4"))
    out = codec.decode(codec.encode(msg), m.PointCloud)
    assert codec.roundtrip_equal(msg, out)
    assert out.points.dtype == np.dtype("<f4") and out.points.shape == pts.shape


@settings(max_examples=40, deadline=None)
@given(left=st.floats(-50, 50), right=st.floats(-50, 50), version=st.text(max_size=20))
def test_command_roundtrip(left, right, version):
    msg = m.WheelCommand(left=left, right=right, model_version=version)
    out = codec.decode(codec.encode(msg), m.WheelCommand)
    assert (out.left, out.right, out.model_version) == (left, right, version)


@settings(max_examples=20, deadline=None)
@given(blob=st.binary(min_size=0, max_size=5000), version=st.integers(0, 1000))
def test_weights_roundtrip(blob, version):
    arr = np.frombuffer(blob, np.uint8)
    msg = m.ModelWeights(version=version, sha256=hashlib.sha256(blob).hexdigest(), architecture="a", blob=arr,
                         metrics={"loss": 0.5})
    out = codec.decode(codec.encode(msg))
    assert bytes(out.blob) == blob and out.metrics == {"loss": 0.5}


def test_nested_message_with_arrays_roundtrip():
    state = m.RobotState(position=[1.0, 2.0, 3.0], orientation=[1.0, 0, 0, 0], linear_velocity=[0.5, 0, 0])
    ev = m.TrajectoryEvent(event="start", index=3, initial_state=state)
    out = codec.decode(codec.encode(ev), m.TrajectoryEvent)
    assert codec.roundtrip_equal(ev, out)


def test_every_message_type_has_an_encoding():
    for cls in m.MESSAGE_TYPES.values():
        name, version = codec.parse_encoding(codec.encoding_for(cls))
        assert name == cls.__name__ and version == cls.schema_version


def test_decode_is_zero_copy_and_readonly():
    msg = m.PointCloud(points=np.arange(30, dtype="<f4").reshape(10, 3))
    payload = codec.encode(msg)
    out = codec.decode(payload, m.PointCloud)
    assert not out.points.flags.writeable
    assert np.shares_memory(out.points, np.frombuffer(payload, np.uint8))


def _cloud_payload() -> bytes:
    return codec.encode(m.PointCloud(points=np.ones((50, 3), "<f4")))


def _header(payload: bytes) -> tuple[dict, int]:
    """The header and the data start (where array offsets count from)."""
    (hlen,) = struct.unpack_from("<I", payload, 8)
    end = 12 + hlen
    return json.loads(payload[12:end]), end + (-end) % 8


def _format1(msg: m.Message) -> bytes:
    """A payload as the first codec format wrote it: array offsets from the payload start."""
    arrays = {name: np.ascontiguousarray(getattr(msg, name)) for name in codec.array_specs(type(msg))}
    fields = msg.model_dump(mode="json", exclude=set(arrays))
    table = [[name, a.dtype.str, list(a.shape), 0, a.nbytes] for name, a in arrays.items()]
    header = {"t": type(msg).__name__, "v": 1, "f": fields, "a": table}
    for _ in range(3):  # offsets change the header's length: iterate to a fixed point
        start = 12 + len(json.dumps(header, separators=(",", ":")))
        offset = start + (-start) % 8
        for row in table:
            row[3] = offset
            offset += row[4] + (-row[4]) % 8
    hbytes = json.dumps(header, separators=(",", ":")).encode()
    out = bytearray(struct.pack("<4sHHI", b"DLFO", 1, 0, len(hbytes)) + hbytes)
    for row, a in zip(table, arrays.values(), strict=False):
        out += bytes(row[3] - len(out)) + a.tobytes()
    return bytes(out)


def test_format1_payloads_still_decode():
    msg = m.PointCloud(points=np.arange(30, dtype="<f4").reshape(10, 3), intensity=np.ones(10, "<f4"))
    payload = _format1(msg)
    assert payload[4] == 1
    assert codec.roundtrip_equal(codec.decode(payload, m.PointCloud), msg)


def test_noncontiguous_arrays_are_packed():
    pts = np.arange(60, dtype="<f4").reshape(10, 6)[:, ::2]
    assert not pts.flags.c_contiguous
    out = codec.decode(codec.encode(m.Scan(points=pts)), m.Scan)
    assert np.array_equal(out.points, pts)


def test_negative_offset_is_refused():
    payload = _cloud_payload()
    edited = payload.replace(b'[50,3],0,600]', b'[50,3],-8,600]')
    assert edited != payload
    fixed = bytearray(edited)
    struct.pack_into("<I", fixed, 8, struct.unpack_from("<I", payload, 8)[0] + 1)
    with pytest.raises(codec.DecodeError, match="outside the payload"):
        codec.decode(bytes(fixed))



@pytest.mark.parametrize("cut", [0, 5, 11, 12, 40, 200, -1, -600])
def test_truncated_payload_is_refused(cut):
    payload = _cloud_payload()
    with pytest.raises(codec.DecodeError, match="shorter|truncated|JSON"):
        codec.decode(payload[:cut])


@pytest.mark.parametrize("garbage", [b"hello world, not a message", bytes(range(256)) * 4, b"DLFO" + b"\xff" * 40])
def test_garbage_is_refused(garbage):
    with pytest.raises(codec.DecodeError):
        codec.decode(garbage)


def test_wrong_type_is_refused():
    payload = codec.encode(m.WheelCommand(left=1, right=1))
    with pytest.raises(codec.DecodeError, match="expected a PointCloud message, got WheelCommand"):
        codec.decode(payload, m.PointCloud)


def test_nan_in_points_is_refused():
    payload = bytearray(codec.encode(m.Scan(points=np.ones((50, 3), "<f4"))))
    header, base = _header(bytes(payload))
    offset = base + next(row[3] for row in header["a"] if row[0] == "points")
    struct.pack_into("<f", payload, offset + 4 * 7, float("nan"))
    with pytest.raises(codec.DecodeError, match="points.*NaN"):
        codec.decode(bytes(payload), m.Scan)


def test_raw_clouds_may_carry_nan_rows():
    pts = np.ones((5, 3), "<f4")
    pts[2] = np.nan
    out = codec.decode(codec.encode(m.PointCloud(points=pts)), m.PointCloud)
    assert np.isnan(out.points[2]).all() and np.isfinite(out.points[[0, 1, 3, 4]]).all()


@pytest.mark.parametrize("literal", [b"NaN", b"Infinity", b"1e400"])
def test_nonfinite_scalar_in_header_is_refused(literal):
    payload = codec.encode(m.WheelCommand(left=1.0, right=2.0))
    text = payload.replace(b'"left":1.0', b'"left":' + literal)
    assert text != payload
    with pytest.raises(codec.DecodeError, match="not valid JSON"):
        codec.decode(text, m.WheelCommand)


def test_out_of_range_scalar_names_the_field():
    payload = codec.encode(m.PointCloud(points=np.ones((3, 3), "<f4"), scan_index=17))
    edited = payload.replace(b'"scan_index":17', b'"scan_index":-7')
    assert edited != payload
    with pytest.raises(codec.DecodeError, match="scan_index"):
        codec.decode(edited, m.PointCloud)


def test_nonfinite_scalar_is_sent_as_null_and_refused_by_name():
    # JSON has no NaN: like pydantic's JSON mode the encoder writes null, and the receiver
    # refuses the message naming the field instead of reading a wrong number.
    state = m.RobotState(position=[0, 0, 0], orientation=[1, 0, 0, 0], sim_time_s=float("nan"))
    payload = codec.encode(state)
    assert b'"sim_time_s":null' in payload
    with pytest.raises(codec.DecodeError, match="sim_time_s"):
        codec.decode(payload, m.RobotState)


def test_inconsistent_shape_is_refused():
    payload = _cloud_payload()
    header, _ = _header(payload)
    for row in header["a"]:
        if row[0] == "points":
            row[2] = [51, 3]
    edited = payload.replace(b"[50,3]", b"[51,3]")
    assert edited != payload
    with pytest.raises(codec.DecodeError, match="shape"):
        codec.decode(edited, m.PointCloud)


def test_wrong_schema_version_and_unknown_type_are_refused():
    payload = codec.encode(m.WheelCommand(left=1, right=1))
    with pytest.raises(codec.DecodeError, match="schema version"):
        codec.decode(payload.replace(b'"v":1', b'"v":9'))
    with pytest.raises(codec.DecodeError, match="unknown message type"):
        codec.decode(payload.replace(b'"t":"WheelCommand"', b'"t":"WheelCommanX"'))


def test_wrong_dtype_is_refused():
    payload = _cloud_payload()
    edited = payload.replace(b'"points","<f4"', b'"points","<i4"')
    assert edited != payload
    with pytest.raises(codec.DecodeError, match="dtype"):
        codec.decode(edited, m.PointCloud)


def test_encoding_parse_errors():
    with pytest.raises(codec.DecodeError):
        codec.parse_encoding("application/json")
    with pytest.raises(codec.DecodeError):
        codec.parse_encoding("application/vnd.dlfo;Scan@x")


def test_message_validation_names_the_field():
    with pytest.raises(ValueError, match="points"):
        m.PointCloud(points=np.zeros((4, 2), "<f4"))
    with pytest.raises(ValueError, match="NaN"):
        m.RobotState(position=[np.nan, 0, 0], orientation=[1, 0, 0, 0])
