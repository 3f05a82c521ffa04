"""deploy/profiles/robot.yaml drives a J100 as it is: its services (bridge, ingest,
registration, controller on the LiDAR odometry, recorder), with only the bus moved off TLS
onto a loopback router, against the stand-in J100 (a J100's drive kinematics and command
timeout, a skid-steered true robot, a 10 Hz motion-skewed Velodyne sweep with per-point
time); the nominal controller takes the robot to a pose 1 m ahead and holds it there."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
import uuid

import numpy as np
import pytest
import yaml

from dlfo.config import load_config
from dlfo.runtime.bus import Bus
from dlfo.runtime.launcher import load_profile
from dlfo.wire import messages as m
from dlfo.wire import topics
from tests.conftest import REPO, dlfo_argv, free_port, set_args, stop_process, wait_for, wait_port
from tests.integration.test_ros2_bridge import ros2_test_env

pytestmark = [pytest.mark.integration, pytest.mark.slow]

GOAL_M = 1.0
#: How near the goal the robot comes to rest [m]: the nominal model has no dry friction, and
#: its controller no integral action, so the simulated J100 stops short of it (measured:
#: 0.02 to 0.10 m short).
GOAL_TOL_M = 0.2
#: From activation to the robot at rest near the goal [s] (measured on two busy cores: 23 to
#: 35 s, with an overshoot on the way).
SETTLE_S = 75.0
#: At rest near the goal for this long [s].
HOLD_S = 3.0


def _off_tls(sets: list[str]) -> list[str]:
    return [s for s in sets if not s.split("=", 1)[0].startswith("bus.")]


class Truth:
    """The platform's true pose (its ``sim/ground_truth`` odometry), read over ROS 2."""

    def __init__(self, domain: int):
        from dlfo.wire import ros2

        ros = ros2.load_ros2()
        rclpy = ros.rclpy
        self.ctx = rclpy.context.Context()
        rclpy.init(context=self.ctx, domain_id=domain, signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
        self.node = rclpy.create_node("truth_probe", context=self.ctx)
        self.states: list[m.RobotState] = []
        self.node.create_subscription(ros.Odometry, "/j100_0000/sim/ground_truth",
                                      lambda msg: self.states.append(ros2.state_from_odometry(msg, frame="world")),
                                      ros2.qos_profile(ros, "reliable", 10))
        self.executor = rclpy.executors.SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self):
        try:
            self.executor.spin()
        except Exception:  # noqa: BLE001 - shutdown wakes the executor with an error
            pass

    def close(self):
        from dlfo.wire.ros2 import shutdown_node

        shutdown_node(self.executor, self.thread, self.node, self.ctx)


@pytest.mark.timeout(300)
@pytest.mark.exclusive  # a real-time loop on LiDAR odometry: its settling time is a wall-clock bound
def test_the_robot_profile_drives_a_j100_to_a_goal_on_lidar_odometry(tmp_path, monkeypatch):
    prof = load_profile(REPO / "deploy" / "profiles" / "robot.yaml")
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    bus_sets = [f"bus.connect=[{endpoint}]", "bus.mode=client", f"bus.robot_id=j{uuid.uuid4().hex[:7]}",
                "bus.status_period_s=0.3"]
    platform = [sys.executable, "-m", "dlfo_services.ros2_bridge.standin",
                # the VLP-16 where the profile's extrinsic says it is
                "--set", "sim.lidar.translation_m=[0.0,0.0,0.2217]", "--twist-log", str(tmp_path / "twists.jsonl")]
    services = [{"name": "j100", "command": platform, "restart": "never"}]
    for spec in prof.services:
        services.append({**spec.model_dump(exclude_defaults=True), "set": _off_tls(spec.set)})
    profile = {"router": {"listen": [endpoint]}, "set": _off_tls(prof.set), "services": services}
    (tmp_path / "profile.yaml").write_text(yaml.safe_dump(profile))
    env = ros2_test_env()
    launcher = subprocess_launch(tmp_path, bus_sets, env)
    cfg = load_config(None, [*prof.set, *bus_sets])
    assert cfg.sim.input.mode == "velocity" and cfg.controller.state_source == "lidar_odom"
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    truth = Truth(int(env["ROS_DOMAIN_ID"]))
    try:
        wait_port(port, 30)
        with Bus(cfg.bus, "j100-test") as bus:
            odom, refused, status = [], [], []
            bus.subscribe(topics.STATE_LIDAR_ODOM, odom.append)
            bus.subscribe(topics.CONTROLLER_STATUS, status.append)
            bus.subscribe(topics.DIAGNOSTICS, lambda d: refused.append(d) if d.code.startswith("command_") else None)
            from dlfo.runtime.introspect import wait_ready

            wait_ready(bus, ["ros2_bridge", "lidar_ingest", "registration", "controller"], timeout_s=120)
            wait_for(lambda: len(odom) > 20 and truth.states, 90, what="LiDAR odometry of the J100 and its truth")
            start_truth, start_odom = truth.states[-1].position.copy(), odom[-1].position.copy()
            assert np.linalg.norm(start_odom[:2]) < 0.05, "the LiDAR odometry drifts with the robot at rest"
            # as a team does it from a shell: dlfo control goal / activate
            ctl_sets = set_args([*_off_tls(prof.set), *bus_sets])
            for action in (["goal", f"{start_odom[0] + GOAL_M:.4f}", f"{start_odom[1]:.4f}", "0"], ["activate"]):
                done = subprocess.run(dlfo_argv("control", *action, *ctl_sets), capture_output=True, text=True,
                                      timeout=60, env=env)
                assert done.returncode == 0 and "sent " + action[0] in done.stdout, done.stdout + done.stderr
            activated = time.monotonic()

            def at_goal() -> bool:
                s = truth.states[-1]
                return (abs(s.position[0] - start_truth[0] - GOAL_M) < GOAL_TOL_M
                        and abs(s.position[1] - start_truth[1]) < 0.1
                        and np.linalg.norm(s.linear_velocity[:2]) < 0.03 and abs(s.angular_velocity[2]) < 0.05)

            since = [None]  # when at_goal last became true

            def held_at_goal() -> bool:  # for HOLD_S on end, not at the turn of an overshoot
                if not at_goal():
                    since[0] = None
                    return False
                since[0] = since[0] or time.monotonic()
                return time.monotonic() - since[0] >= HOLD_S

            wait_for(held_at_goal, SETTLE_S, period_s=0.1, what="the J100 at rest at the goal 1 m ahead")
            settled_s = since[0] - activated
            # the LiDAR odometry the controller drove on agrees with where the robot went
            moved_truth, moved_odom = truth.states[-1].position - start_truth, odom[-1].position - start_odom
            assert np.linalg.norm(moved_truth[:2] - moved_odom[:2]) < 0.05, (moved_truth, moved_odom)
            assert status and status[-1].position_error_m < GOAL_TOL_M
            wrong = [d for d in refused if d.code in ("command_wrong_mode", "command_out_of_range")]
            assert not wrong, wrong[:3]
            print(f"at rest {moved_truth[0]:.3f} m ahead, {settled_s:.1f} s after activation")
    finally:
        stop_process(launcher, 20)
        truth.close()
    log = (tmp_path / "launch.log").read_text()
    assert "exited with" not in log and "restarting" not in log, log[-4000:]


def subprocess_launch(tmp_path, sets, env):
    return subprocess.Popen(dlfo_argv("launch", str(tmp_path / "profile.yaml"), *set_args(sets)), cwd=tmp_path,
                            stdout=open(tmp_path / "launch.log", "w"), stderr=subprocess.STDOUT,
                            start_new_session=True, env=env)
