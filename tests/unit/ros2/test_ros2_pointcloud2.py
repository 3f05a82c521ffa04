"""PointCloud2 <-> dlfo cloud on real sensor_msgs objects: the Velodyne and Ouster driver
layouts, organised clouds with NaN (no return) points, big-endian clouds, and refusals."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from dlfo.wire import ros2


def _cloud(n_rings=4, width=32, seed=0):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-20, 20, (n_rings * width, 3)).astype(np.float32)
    pts[rng.random(len(pts)) < 0.2] = np.nan  # no return: an organised cloud keeps the slot
    ring = np.repeat(np.arange(n_rings, dtype=np.uint16), width)
    intensity = rng.uniform(0, 255, len(pts)).astype(np.float32)
    return pts, ring, intensity


def _message(ros, enc, stamp_ns=1_700_000_000_123_456_789, frame="lidar3d_0_laser"):
    return ros2.fill_pointcloud2(ros.PointCloud2(), enc, ros.PointField, stamp_ns=stamp_ns, frame_id=frame)


@pytest.mark.parametrize("layout", ["velodyne", "ouster", "xyz"])
@pytest.mark.parametrize("big_endian", [False, True])
def test_round_trip_keeps_points_nan_slots_intensity_stamp_and_frame(ros, layout, big_endian):
    pts, ring, intensity = _cloud()
    values = {"ring": ring, "intensity": intensity} if layout != "xyz" else {}
    enc = ros2.encode_cloud(pts, layout=layout, height=4, values=values, big_endian=big_endian)
    msg = _message(ros, enc)
    assert msg.height == 4 and msg.width == 32 and msg.is_bigendian == big_endian and not msg.is_dense
    assert [f.name for f in msg.fields][:3] == ["x", "y", "z"]
    T = np.eye(4)
    T[:3, 3] = (0.1, 0.0, 0.3)
    cloud = ros2.cloud_from_pointcloud2(msg, T)
    assert cloud.stamp_ns == 1_700_000_000_123_456_789 and cloud.frame_id == "lidar3d_0_laser"
    assert cloud.points.shape == pts.shape and cloud.points.dtype == np.float32
    nan = np.isnan(pts).any(axis=1)
    assert np.array_equal(np.isnan(cloud.points).any(axis=1), nan)  # the same slots, in order
    assert np.array_equal(cloud.points[~nan], pts[~nan])
    assert np.array_equal(cloud.extrinsic, T)
    if layout == "xyz":
        assert cloud.intensity.size == 0
    else:
        assert np.array_equal(cloud.intensity, intensity)


def test_a_velodyne_cloud_packed_by_hand_big_endian_decodes(ros):
    """Bytes written field by field as a big-endian Velodyne driver would, not by our encoder:
    x y z intensity (float32), ring (uint16), time (float32), 22 bytes a point."""
    rows = [(1.0, 2.0, 3.0, 7.0, 5, -0.01), (float("nan"), float("nan"), float("nan"), 0.0, 5, -0.005),
            (-4.5, 0.25, 1.0, 200.0, 6, 0.0)]
    data = b"".join(struct.pack(">ffffHf", *r) for r in rows)
    msg = ros.PointCloud2()
    msg.height, msg.width = 1, 3
    msg.fields = [ros.PointField(name=n, offset=o, datatype=d, count=1) for n, o, d in (
        ("x", 0, 7), ("y", 4, 7), ("z", 8, 7), ("intensity", 12, 7), ("ring", 16, 4), ("time", 18, 7))]
    msg.is_bigendian, msg.point_step, msg.row_step, msg.is_dense = True, 22, 66, False
    msg.data = data
    cloud = ros2.cloud_from_pointcloud2(msg, np.eye(4))
    assert cloud.points[0].tolist() == [1.0, 2.0, 3.0]
    assert np.isnan(cloud.points[1]).all()
    assert cloud.points[2].tolist() == [-4.5, 0.25, 1.0]
    assert cloud.intensity.tolist() == [7.0, 0.0, 200.0]


def test_row_padding_of_an_organised_cloud_is_skipped(ros):
    pts, ring, intensity = _cloud(n_rings=2, width=5)
    enc = ros2.encode_cloud(pts, layout="velodyne", height=2, values={"ring": ring, "intensity": intensity})
    row = enc.width * enc.point_step
    padded = b"".join(enc.data[i * row:(i + 1) * row] + b"\xee" * 6 for i in range(2))
    enc.data, enc.row_step = padded, row + 6
    cloud = ros2.cloud_from_pointcloud2(_message(ros, enc), np.eye(4))
    nan = np.isnan(pts).any(axis=1)
    assert np.array_equal(cloud.points[~nan], pts[~nan])


@pytest.mark.parametrize("breakage, words", [
    (lambda msg: setattr(msg, "fields", [f for f in msg.fields if f.name != "z"]), "no field 'z'"),
    (lambda msg: setattr(msg, "data", bytes(msg.data)[:-5]), "bytes"),
    (lambda msg: setattr(msg, "point_step", 8), "overruns point_step"),
])
def test_a_malformed_cloud_is_refused_naming_the_topic_and_problem(ros, breakage, words):
    pts, ring, intensity = _cloud()
    msg = _message(ros, ros2.encode_cloud(pts, layout="velodyne", height=4, values={"ring": ring}))
    breakage(msg)
    with pytest.raises(ros2.Ros2MessageError) as err:
        ros2.cloud_from_pointcloud2(msg, np.eye(4), topic="/j100_0000/sensors/lidar3d_0/points")
    assert "/j100_0000/sensors/lidar3d_0/points" in str(err.value) and words in str(err.value)

