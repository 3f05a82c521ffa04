"""`dlfo train` on a ROS 2 bag: PointCloud2 sweeps and wheel commands written with the
mcap ROS 2 library, registered offline, trained, written out with metrics and plots."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest
from mcap_ros2.writer import Writer

from dlfo.sim import SimParams, SimRobot
from tests.conftest import dlfo_argv
from tests.unit.registration.test_reg_pointcloud2 import POINTCLOUD2_MSGDEF

pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]

FLOAT64_MULTIARRAY = """\
std_msgs/MultiArrayLayout layout
float64[] data
================================================================================
MSG: std_msgs/MultiArrayLayout
MultiArrayDimension[] dim
uint32 data_offset
================================================================================
MSG: std_msgs/MultiArrayDimension
string label
uint32 size
uint32 stride
"""


def _cloud_msg(points: np.ndarray, stamp_ns: int) -> dict:
    pts = np.ascontiguousarray(points, dtype="<f4")
    return {
        "header": {"stamp": {"sec": stamp_ns // 10**9, "nanosec": stamp_ns % 10**9}, "frame_id": "lidar"},
        "height": 1, "width": len(pts),
        "fields": [{"name": n, "offset": 4 * i, "datatype": 7, "count": 1} for i, n in enumerate("xyz")],
        "is_bigendian": False, "point_step": 12, "row_step": 12 * len(pts), "data": pts.tobytes(), "is_dense": True,
    }


def _write_bag(path, runs=3, steps=60):
    robot = SimRobot(SimParams(), world="room", seed=4)
    rng = np.random.default_rng(4)
    with open(path, "wb") as f:
        w = Writer(f)
        cloud_schema = w.register_msgdef("sensor_msgs/msg/PointCloud2", POINTCLOUD2_MSGDEF)
        cmd_schema = w.register_msgdef("std_msgs/msg/Float64MultiArray", FLOAT64_MULTIARRAY)
        t = 10**9
        for _run in range(runs):
            robot.reset(*robot.sample_start_pose(rng, clearance=2.5))
            c = d = 0.0
            for _k in range(steps + 1):
                scan = robot.scan()
                w.write_message("/points", cloud_schema, _cloud_msg(scan.points, t), log_time=t, publish_time=t)
                c = 0.9 * c + 0.1 * rng.normal(3.0, 1.0)
                d = 0.9 * d + 0.1 * rng.normal(0.0, 1.2)
                u = [c - d, c + d]
                w.write_message("/cmd", cmd_schema, {"layout": {"dim": [], "data_offset": 0}, "data": u},
                                log_time=t, publish_time=t)
                robot.step(np.array(u))
                t += 50_000_000
            t += 5 * 10**9  # a pause between runs
        w.finish()
    robot.close()


def test_train_from_a_ros2_bag(tmp_path):
    bag = tmp_path / "robot.mcap"
    _write_bag(bag)
    out = tmp_path / "train"
    proc = subprocess.run(dlfo_argv("train", "--mcap", str(bag), "-o", str(out),
                                    "--set", "learner.ros2_cloud_topic=/points",
                                    "--set", "learner.ros2_command_topic=/cmd",
                                    "--set", "learner.iterations=30", "--set", "learner.held_out=1"),
                          capture_output=True, text=True, timeout=280)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "read 183 clouds and 183 commands" in proc.stdout
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["data"]["trajectories"] == 3 and metrics["data"]["pairs_used"] >= 0.9 * 3 * 60
    assert np.isfinite(metrics["final_loss"]) and not metrics["diverged"]
    for name in ("model.safetensors", "loss.png", "so3_drift.png", "terms.png", "config.yaml"):
        assert (out / name).stat().st_size > 0
    # the written model loads, and is the one the metrics describe
    from dlfo.model import fingerprint, load_weights

    model = load_weights((out / "model.safetensors").read_bytes(), expected_sha256=metrics["sha256"])
    assert fingerprint(model) == metrics["architecture"]
