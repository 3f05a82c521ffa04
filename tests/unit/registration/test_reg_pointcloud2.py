"""PointCloud2 decoding of messages written and read back with the MCAP ROS 2 library."""

from __future__ import annotations

import io
from types import SimpleNamespace

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.writer import Writer

from dlfo.registration.errors import PointCloud2Error
from dlfo.registration.filtering import drop_nonfinite
from dlfo.registration.pointcloud2 import decode_pointcloud2

# sensor_msgs/msg/PointCloud2 with its dependencies, in ROS 2 .msg concatenated form.
POINTCLOUD2_MSGDEF = """\
std_msgs/Header header
uint32 height
uint32 width
PointField[] fields
bool    is_bigendian
uint32  point_step
uint32  row_step
uint8[] data
bool is_dense
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
================================================================================
MSG: sensor_msgs/PointField
uint8 INT8    = 1
uint8 UINT8   = 2
uint8 INT16   = 3
uint8 UINT16  = 4
uint8 INT32   = 5
uint8 UINT32  = 6
uint8 FLOAT32 = 7
uint8 FLOAT64 = 8
string name
uint32 offset
uint8  datatype
uint32 count
"""

FLOAT32, FLOAT64, UINT16, UINT8 = 7, 8, 4, 2
_NP = {FLOAT32: "f4", FLOAT64: "f8", UINT16: "u2", UINT8: "u1"}


def _layout(fields, point_step, big_endian=False):
    """numpy structured dtype for a PointField list [(name, offset, datatype, count)]."""
    o = ">" if big_endian else "<"
    return np.dtype(
        {
            "names": [f[0] for f in fields],
            "formats": [(o + _NP[f[2]], (f[3],)) if f[3] > 1 else o + _NP[f[2]] for f in fields],
            "offsets": [f[1] for f in fields],
            "itemsize": point_step,
        }
    )


def _payload(values, fields, point_step, height, width, row_pad=0, big_endian=False):
    """Point bytes for `values` (dict name -> (height*width,) array), rows padded by row_pad."""
    arr = np.zeros(height * width, dtype=_layout(fields, point_step, big_endian))
    for k, v in values.items():
        arr[k] = v
    rows = arr.tobytes()
    row_len = width * point_step
    out = b"".join(rows[i * row_len : (i + 1) * row_len] + b"\xab" * row_pad for i in range(height))
    return out, row_len + row_pad


def _roundtrip(msgs):
    """Write PointCloud2 dicts with mcap_ros2.writer.Writer and read them back decoded."""
    buf = io.BytesIO()
    writer = Writer(buf)
    schema = writer.register_msgdef("sensor_msgs/msg/PointCloud2", POINTCLOUD2_MSGDEF)
    for i, m in enumerate(msgs):
        writer.write_message("/lidar/points", schema, m, log_time=i, publish_time=i)
    writer.finish()
    buf.seek(0)
    reader = make_reader(buf, decoder_factories=[DecoderFactory()])
    return [decoded for _, _, _, decoded in reader.iter_decoded_messages()]


def _message(values, fields, point_step, height, width, row_pad=0, big_endian=False, dense=True):
    data, row_step = _payload(values, fields, point_step, height, width, row_pad, big_endian)
    return {
        "header": {"stamp": {"sec": 12, "nanosec": 345}, "frame_id": "lidar"},
        "height": height,
        "width": width,
        "fields": [{"name": n, "offset": o, "datatype": d, "count": c} for n, o, d, c in fields],
        "is_bigendian": big_endian,
        "point_step": point_step,
        "row_step": row_step,
        "data": data,
        "is_dense": dense,
    }


def _xyz(n, seed=0):
    return np.random.default_rng(seed).uniform(-20, 20, size=(n, 3))


def test_xyz_float32_unorganised():
    xyz = _xyz(100)
    fields = [("x", 0, FLOAT32, 1), ("y", 4, FLOAT32, 1), ("z", 8, FLOAT32, 1)]
    (msg,) = _roundtrip(
        [_message({"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]}, fields, 12, 1, 100)]
    )
    cloud = decode_pointcloud2(msg)
    assert cloud.xyz.shape == (100, 3) and cloud.xyz.dtype == np.float32
    np.testing.assert_array_equal(cloud.xyz, xyz.astype(np.float32))
    assert (cloud.height, cloud.width, cloud.frame_id) == (1, 100, "lidar")
    assert cloud.stamp_ns == 12 * 10**9 + 345


def test_xyz_float64_with_padding_and_float64_output():
    xyz = _xyz(64, 1)
    # x, y, z float64 with 8 bytes of padding between y and z and at the end
    fields = [("x", 0, FLOAT64, 1), ("y", 8, FLOAT64, 1), ("z", 24, FLOAT64, 1)]
    (msg,) = _roundtrip(
        [_message({"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]}, fields, 40, 1, 64)]
    )
    cloud = decode_pointcloud2(msg, dtype=np.float64)
    np.testing.assert_array_equal(cloud.xyz, xyz)


def test_organised_with_extra_fields_row_padding_and_nan():
    h, w = 4, 32  # 4 rings
    xyz = _xyz(h * w, 2)
    xyz[5] = np.nan  # invalid returns
    xyz[77] = np.nan
    intensity = np.arange(h * w, dtype=np.float32) * 0.5
    ring = np.repeat(np.arange(h, dtype=np.uint16), w)
    # Ouster-like: x y z, 4 pad bytes, intensity f32, ring u16, 2 pad bytes -> 24 bytes
    fields = [
        ("x", 0, FLOAT32, 1),
        ("y", 4, FLOAT32, 1),
        ("z", 8, FLOAT32, 1),
        ("intensity", 16, FLOAT32, 1),
        ("ring", 20, UINT16, 1),
    ]
    values = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "intensity": intensity, "ring": ring}
    (msg,) = _roundtrip([_message(values, fields, 24, h, w, row_pad=8, dense=False)])
    assert msg.row_step == w * 24 + 8
    cloud = decode_pointcloud2(msg, extra_fields=("intensity", "ring"))
    assert cloud.xyz.shape == (h * w, 3) and (cloud.height, cloud.width) == (h, w)
    assert not cloud.is_dense
    np.testing.assert_array_equal(cloud.xyz, xyz.astype(np.float32))  # NaN in place
    assert cloud.finite_mask.sum() == h * w - 2
    np.testing.assert_array_equal(cloud.fields["intensity"], intensity)
    np.testing.assert_array_equal(cloud.fields["ring"], ring)
    assert cloud.fields["ring"].dtype == np.uint16
    assert drop_nonfinite(cloud.xyz).shape == (h * w - 2, 3)
    # organised: reshape to (rings, columns, 3)
    np.testing.assert_array_equal(
        cloud.xyz.reshape(h, w, 3)[2, :, :], xyz[2 * w : 3 * w].astype(np.float32)
    )


def test_big_endian_and_multi_count_field():
    xyz = _xyz(10, 3)
    rgb = np.arange(30, dtype=np.uint8).reshape(10, 3)
    fields = [
        ("x", 0, FLOAT32, 1),
        ("y", 4, FLOAT32, 1),
        ("z", 8, FLOAT32, 1),
        ("rgb", 12, UINT8, 3),
    ]
    values = {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "rgb": rgb}
    (msg,) = _roundtrip([_message(values, fields, 16, 1, 10, big_endian=True)])
    cloud = decode_pointcloud2(msg, extra_fields=("rgb",))
    np.testing.assert_array_equal(cloud.xyz, xyz.astype(np.float32))
    np.testing.assert_array_equal(cloud.fields["rgb"], rgb)


def test_empty_cloud_decodes_to_zero_points():
    fields = [("x", 0, FLOAT32, 1), ("y", 4, FLOAT32, 1), ("z", 8, FLOAT32, 1)]
    (msg,) = _roundtrip([_message({}, fields, 12, 1, 0)])
    assert decode_pointcloud2(msg).xyz.shape == (0, 3)


def _base(**over):
    fields = [
        SimpleNamespace(name=n, offset=o, datatype=FLOAT32, count=1)
        for n, o in (("x", 0), ("y", 4), ("z", 8))
    ]
    m = dict(
        height=1,
        width=4,
        fields=fields,
        is_bigendian=False,
        point_step=12,
        row_step=48,
        data=bytes(48),
        is_dense=True,
    )
    m.update(over)
    return SimpleNamespace(**m)


@pytest.mark.parametrize(
    "over, match",
    [
        ({"data": bytes(40)}, "data has 40 bytes"),
        ({"row_step": 40}, "row_step"),
        ({"point_step": 8}, "overruns point_step"),
        ({"point_step": 0}, "point_step is 0"),
        ({"fields": []}, "no field 'x'"),
        ({"width": -1}, "width"),
        (
            {"fields": [SimpleNamespace(name="x", offset=0, datatype=9, count=1)]},
            "unknown datatype 9",
        ),
        (
            {
                "fields": [
                    SimpleNamespace(name=n, offset=0, datatype=FLOAT32, count=1) for n in "xxz"
                ]
            },
            "appears twice",
        ),
        ({"data": 12345}, "not a byte buffer"),
    ],
)
def test_malformed_messages_raise_typed_errors(over, match):
    with pytest.raises(PointCloud2Error, match=match):
        decode_pointcloud2(_base(**over))


def test_missing_attribute_and_missing_extra_field():
    msg = _base()
    del msg.row_step
    with pytest.raises(PointCloud2Error, match="row_step"):
        decode_pointcloud2(msg)
    with pytest.raises(PointCloud2Error, match="intensity"):
        decode_pointcloud2(_base(), extra_fields=("intensity",))


def test_malformed_message_through_mcap():
    fields = [("x", 0, FLOAT32, 1), ("y", 4, FLOAT32, 1), ("z", 8, FLOAT32, 1)]
    m = _message({"x": np.ones(8), "y": np.ones(8), "z": np.ones(8)}, fields, 12, 2, 4)
    m["data"] = m["data"][:-5]  # truncated buffer
    (msg,) = _roundtrip([m])
    with pytest.raises(PointCloud2Error, match="layout needs"):
        decode_pointcloud2(msg)
