"""ROS 2 bags as a Jackal team records them: what works (Twist commands, joint names in any
order, the LiDAR period from the stamps, /tf_static) and what fails with a clear error."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from mcap_ros2.writer import Writer

from dlfo.learning.dataset import BagError, bag_dt, read_ros2_mcap
from tests.unit.registration.test_reg_pointcloud2 import POINTCLOUD2_MSGDEF

HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
TIME = "int32 sec\nuint32 nanosec\n"
JOINT_STATE = ("std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n"
               "================================================================================\n"
               f"MSG: std_msgs/Header\n{HEADER}"
               "================================================================================\n"
               f"MSG: builtin_interfaces/Time\n{TIME}")
VECTOR3 = "float64 x\nfloat64 y\nfloat64 z\n"
TWIST = ("Vector3 linear\nVector3 angular\n"
         "================================================================================\n"
         f"MSG: geometry_msgs/Vector3\n{VECTOR3}")
TWIST_STAMPED = ("std_msgs/Header header\nTwist twist\n"
                 "================================================================================\n"
                 f"MSG: std_msgs/Header\n{HEADER}"
                 "================================================================================\n"
                 f"MSG: builtin_interfaces/Time\n{TIME}"
                 "================================================================================\n"
                 "MSG: geometry_msgs/Twist\nVector3 linear\nVector3 angular\n"
                 "================================================================================\n"
                 f"MSG: geometry_msgs/Vector3\n{VECTOR3}")
NAMES = ["rear_right_wheel_joint", "front_left_wheel_joint", "front_right_wheel_joint", "rear_left_wheel_joint"]


def _stamp(t):
    return {"sec": t // 10**9, "nanosec": t % 10**9}


def _cloud(t):
    pts = np.random.default_rng(t % 1000).uniform(-5, 5, (50, 3)).astype("<f4")
    return {"header": {"stamp": _stamp(t), "frame_id": "lidar"}, "height": 1, "width": 50,
            "fields": [{"name": n, "offset": 4 * i, "datatype": 7, "count": 1} for i, n in enumerate("xyz")],
            "is_bigendian": False, "point_step": 12, "row_step": 600, "data": pts.tobytes(), "is_dense": True}


def _bag(path, *, period_ns=100_000_000, n=12, twist="TwistStamped", cmd_topic="/j100_0000/cmd_vel"):
    """Clouds, joint states (names in a shuffled order) and twists, as a Jackal records them."""
    with open(path, "wb") as f:
        w = Writer(f)
        sc = w.register_msgdef("sensor_msgs/msg/PointCloud2", POINTCLOUD2_MSGDEF)
        sj = w.register_msgdef("sensor_msgs/msg/JointState", JOINT_STATE)
        st = w.register_msgdef(f"geometry_msgs/msg/{twist}", TWIST_STAMPED if twist == "TwistStamped" else TWIST)
        for k in range(n):
            t = 10**9 + k * period_ns
            w.write_message("/j100_0000/sensors/lidar3d_0/points", sc, _cloud(t), log_time=t, publish_time=t)
            w.write_message("/j100_0000/platform/joint_states", sj, {
                "header": {"stamp": _stamp(t), "frame_id": ""}, "name": NAMES, "position": [0.0] * 4,
                "velocity": [4.0, 1.0, 4.0, 1.0], "effort": [0.0] * 4}, log_time=t, publish_time=t)
            tw = {"linear": {"x": 0.5, "y": 0.0, "z": 0.0}, "angular": {"x": 0.0, "y": 0.0, "z": 0.2}}
            msg = ({"header": {"stamp": _stamp(t + 1000), "frame_id": "base_link"}, "twist": tw}
                   if twist == "TwistStamped" else tw)
            w.write_message(cmd_topic, st, msg, log_time=t + 1000, publish_time=t + 1000)
        w.finish()
    return path


def _read(path, **kw):
    args = dict(cloud_topic="/j100_0000/sensors/lidar3d_0/points", command_topic="/j100_0000/cmd_vel",
                command_mode="velocity", joint_states_topic="/j100_0000/platform/joint_states")
    args.update(kw)
    return read_ros2_mcap([path], **args)


@pytest.mark.parametrize("twist", ["TwistStamped", "Twist"])
def test_twist_commands_become_delta_omega_against_the_wheels_matched_by_name(tmp_path, twist):
    rec = _read(_bag(tmp_path / "b.mcap", twist=twist))
    assert len(rec.clouds) == 12 and len(rec.commands) == 12
    r, b = 0.098, 0.31
    set_l, set_r = (0.5 - 0.2 * b / 2) / r, (0.5 + 0.2 * b / 2) / r
    c = rec.commands[0]
    # measured: left joints (front_left, rear_left) 1.0, right joints 4.0, whatever their order
    assert c.mode == "velocity" and (c.left, c.right) == pytest.approx((set_l - 1.0, set_r - 4.0))
    assert bag_dt(rec) == pytest.approx(0.1)  # a 10 Hz LiDAR, from the stamps


def test_what_does_not_fit_fails_naming_the_topic_field_or_setting(tmp_path):
    bag = _bag(tmp_path / "b.mcap")
    with pytest.raises(BagError, match=r"learner.ros2_command_topic='/cmd_wheels' is not in the bag; its topics: "
                                       r".*/j100_0000/cmd_vel \(geometry_msgs/msg/TwistStamped\)"):
        _read(bag, command_topic="/cmd_wheels")
    with pytest.raises(BagError, match="holds wheel-speed set-points, not torques: set sim.input.mode=velocity"):
        _read(bag, command_mode="torque")
    with pytest.raises(BagError, match="joint_states_topic='/joint_states' is not in the bag"):
        _read(bag, joint_states_topic="/joint_states")
    with pytest.raises(BagError, match="ros2_command_field must be effort"):
        _read(bag, command_topic="/j100_0000/platform/joint_states", command_field="data")
    with pytest.raises(BagError, match="no left wheel joint"):
        _read(bag, left_joints=["left_wheel"])
    with pytest.raises(BagError, match="no such file|cannot read"):
        _read(tmp_path / "absent.mcap")


def test_train_on_a_missing_file_says_so_in_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "dlfo.apps.cli", "train", "--mcap",
                           str(tmp_path / "nonexistent.mcap")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
    assert proc.stderr.strip() == f"dlfo train: {tmp_path / 'nonexistent.mcap'}: no such file"


def test_a_bag_with_no_usable_pairs_writes_no_model(tmp_path):
    """Random clouds register nowhere: the trainer stops before fitting, with the reason."""
    bag = _bag(tmp_path / "b.mcap", n=8)
    out = tmp_path / "train"
    proc = subprocess.run([sys.executable, "-m", "dlfo.apps.cli", "train", "--mcap", str(bag), "-o", str(out),
                           "--set", "learner.ros2_cloud_topic=/j100_0000/sensors/lidar3d_0/points",
                           "--set", "learner.ros2_command_topic=/j100_0000/cmd_vel", "--set", "sim.input.mode=velocity",
                           "--set", "lidar_ingest.min_points=10"], capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0 and "Traceback" not in proc.stderr, proc.stderr[-1500:]
    assert "the LiDAR period in the bag is 0.1 s" in proc.stdout
    assert "no model written" in proc.stderr or "trajector" in proc.stderr
    assert not (out / "model.safetensors").exists()


def test_a_10hz_lidar_lowers_the_damping_bound_to_what_rk4_integrates():
    from dlfo.config import load_config
    from dlfo.learning.train import _rk4_safe_damping
    from dlfo.model.hamiltonian import RK4_STABILITY_LIMIT

    cfg = _rk4_safe_damping(load_config(None, ["collect.dt_s=0.1"]))
    bound = cfg.learner.model_options.max_damping_rate
    assert bound * 0.1 < RK4_STABILITY_LIMIT and bound == pytest.approx(0.9 * RK4_STABILITY_LIMIT / 0.1, rel=1e-3)
    same = load_config(None, ["collect.dt_s=0.05"])
    assert _rk4_safe_damping(same) is same  # 50 1/s is within the limit at 20 Hz


def test_a_continuous_bag_is_cut_into_trajectories_and_one_with_pauses_is_not():
    from dlfo.learning.dataset import Recording, split_continuous
    from dlfo.wire import messages as m

    def rec_of(stamps):
        r = Recording()
        r.clouds = [m.PointCloud(stamp_ns=int(t), points=np.zeros((1, 3), np.float32)) for t in stamps]
        return r

    period = 50_000_000
    continuous = rec_of(np.arange(351) * period)
    assert split_continuous(continuous, dt=0.05, steps=100, min_trajectories=3) == 3
    assert [(e.event, e.index, e.steps, e.stamp_ns) for e in continuous.events] == [
        ("start", i, 100, i * 100 * period) for i in range(3)]
    runs = np.concatenate([np.arange(101) * period + i * 20 * 10**9 for i in range(3)])  # 3 s pauses and more
    paused = rec_of(runs)
    assert split_continuous(paused, dt=0.05, steps=100, min_trajectories=3) == 0 and not paused.events
