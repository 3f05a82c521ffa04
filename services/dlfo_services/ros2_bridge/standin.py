"""A stand-in Clearpath Jackal (J100) on ROS 2: the MuJoCo simulator behind a J100's ROS 2 topics.

Run it (ROS 2's rclpy needed, as for the bridge)::

    python -m dlfo_services.ros2_bridge.standin                    # real time, /j100_0000
    python -m dlfo_services.ros2_bridge.standin --set sim.clock=lockstep --twist-log twists.jsonl

It is a plain rclpy node, not a dlfo bus client: everything it does goes through ROS 2,
with the topic names, types and QoS of the ``ros2_bridge`` section (Clearpath's Jazzy
names by default), so the bridge sees what it would see on a robot:

- publishes ``sensors/lidar3d_0/points`` once per LiDAR revolution (``--lidar-hz``, 10 by
  default, as a J100's VLP-16 or OS1 spins): an organised 16 x 1024 PointCloud2, NaN where a
  beam has no return, sensor-data QoS, each column taken from the pose of its own instant
  while the robot moves, with per-point time and the header stamp as the driver writes
  them (``--layout velodyne``: ``time`` float32 [s] from the stamp, which marks the last
  packet; ``--layout ouster``: ``t`` uint32 [ns] from the stamp, the scan's first column);
  every control period ``platform/joint_states`` (the four wheel joints: position,
  velocity, effort), ``platform/odom`` and ``platform/odom/filtered`` (Odometry; the true
  pose: no drift) and ``platform/emergency_stop`` (Bool, sensor-data QoS; SIGUSR1 toggles
  it); and once, latched, ``tf_static`` under the namespace (base_link -> the LiDAR frame,
  as Clearpath's robot_state_publisher remaps it; needs tf2_msgs);
- drives the simulator from ``cmd_vel`` (TwistStamped or Twist) the way a J100's platform
  does (Clearpath's j100 control.yaml for ros2_controllers' diff_drive_controller): the
  twist becomes the wheel-speed set-points (v -+ w b / 2) / r with b = 0.37559 m x
  wheel_separation_multiplier 1.5 and r = 0.098 m, the simulator's wheel-speed loop
  (velocity input mode) follows them, a TwistStamped whose stamp is older than
  ``--cmd-timeout`` (0.5 s) is dropped (a zero stamp counts as now), and after that long
  without a twist the set-points are zero;
- the true robot turns as a skid-steered J100 does, not as its drawing says: the
  simulator's wheels are ``--true-track`` (0.53 m) apart, the effective track of the four
  skidding wheels, which neither the 0.31 m of dlfo's nominal model nor the platform's
  0.563 m matches exactly (what a learned model has to correct);
- simulation only: the true state on the ``truth_topic`` (default ``sim/ground_truth``)
  and experiment commands on the ``sim_command_topic`` (default ``sim/command``, JSON of a
  :class:`dlfo.wire.messages.SimCommand`).

With ``sim.clock=lockstep`` it steps once per received twist (stamps are simulation
time), as ``sim_robot`` does per command. Until the first twist or experiment command
arrives it repeats its state (without a cloud) every half second, so that a bridge
started after it finds it; from then on every state it publishes is a step's (a repeat
would be taken for the next state by a driver that answers each one).
``--twist-log FILE`` appends every received twist as a JSON line (wall time, v, w).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import queue
import signal
import sys
import threading
import time
from typing import Any

import numpy as np

from dlfo.config import DlfoConfig, load_config
from dlfo.physics.params import JACKAL_LEFT_WHEEL_JOINTS, JACKAL_RIGHT_WHEEL_JOINTS
from dlfo.runtime.service import die_with_parent, install_stop_handlers, setup_logging
from dlfo.wire import messages as m
from dlfo.wire import ros2
from dlfo.wire.ros2 import shutdown_node

log = logging.getLogger("dlfo.standin")

WHEEL_JOINTS = JACKAL_LEFT_WHEEL_JOINTS + JACKAL_RIGHT_WHEEL_JOINTS
LIDAR_FRAME = "lidar3d_0_laser"
BASE_FRAME = "base_link"
#: Seconds between repeats of the first state while a lockstep stand-in waits for a driver.
IDLE_REPEAT_S = 0.5
#: A J100's drive controller (Clearpath's j100 control.yaml, clearpath_control): it runs a
#: twist as wheel speeds with these, and stops after cmd_vel_timeout without a command.
J100_WHEEL_SEPARATION_M = 0.37559
J100_WHEEL_SEPARATION_MULTIPLIER = 1.5
J100_WHEEL_RADIUS_M = 0.098
J100_CMD_VEL_TIMEOUT_S = 0.5
#: The stand-in robot's true effective track [m]: skid-steer slip makes a J100 turn as if
#: its wheels were further apart than their 0.37559 m; Clearpath's multiplier (1.5, so
#: 0.563 m) is a calibration, this floor gives a little less.
TRUE_TRACK_M = 0.53
#: Revolutions per second of the stand-in's LiDAR (a J100's VLP-16 or Ouster OS1 default).
LIDAR_HZ = 10.0


def standin_tree(tree: dict[str, Any], *, true_track_m: float = TRUE_TRACK_M, lidar_hz: float = LIDAR_HZ) -> None:
    """The true robot and LiDAR of a stand-in J100 (in place, on a config tree): its
    effective track and revolution rate, motion-skewed sweeps, and velocity input."""
    tree["sim"]["input"]["mode"] = "velocity"
    tree["sim"]["robot"]["wheels"]["track_m"] = true_track_m
    tree["sim"]["lidar"]["rate_hz"] = lidar_hz
    tree["sim"]["lidar"]["motion_skew"] = True


def standin_config(cfg: DlfoConfig, *, true_track_m: float | None = None, lidar_hz: float | None = None
                   ) -> DlfoConfig:
    """The stand-in's config: the simulator in velocity mode (a Jackal takes wheel speeds),
    with simulation topics named where the bridge section leaves them empty; the true
    track and LiDAR rate given (None: the config's own)."""
    tree = cfg.model_dump(mode="json")
    standin_tree(tree, true_track_m=true_track_m if true_track_m is not None else cfg.sim.robot.wheels.track_m,
                 lidar_hz=lidar_hz if lidar_hz is not None else cfg.sim.lidar.rate_hz)
    rb = tree["ros2_bridge"]
    rb["truth_topic"] = rb["truth_topic"] or "sim/ground_truth"
    rb["sim_command_topic"] = rb["sim_command_topic"] or "sim/command"
    from dlfo.config import validate_tree

    return validate_tree(tree)


class StandinJackal:
    """The simulator behind a Jackal's ROS 2 interface (see module docstring)."""

    def __init__(self, cfg: DlfoConfig, ros: Any, *, twist_log: str | None = None, cmd_timeout_s: float = 0.5,
                 layout: str = "velodyne") -> None:
        from dlfo.config.factories import sim_params
        from dlfo.sim import SimRobot

        self.cfg, self.ros, self.rc = cfg, ros, cfg.ros2_bridge
        self.params = sim_params(cfg)
        self.robot = SimRobot(self.params, seed=cfg.seed)
        self.dt = self.params.physics.control_period_s
        self.lockstep = cfg.sim.clock == "lockstep"
        self.layout = layout
        self.cmd_timeout_s = cmd_timeout_s
        self.limit = self.params.input.command_limit()
        self.shaper = ros2.TwistShaper(wheel_radius_m=J100_WHEEL_RADIUS_M, track_m=J100_WHEEL_SEPARATION_M,
                                       separation_multiplier=J100_WHEEL_SEPARATION_MULTIPLIER)
        self.twists_stale = 0
        self.state = self.robot.reset(*cfg.sim.start_pose)
        self.clock_s = 0.0
        self.setpoint = np.zeros(2)  # wheel-speed set-points held by the platform [rad/s]
        self.last_twist_wall = -np.inf
        self.paused = False
        self.estop = False
        self.contacted = False  # a twist or an experiment command has arrived
        self.twists: queue.Queue[tuple[float, float]] = queue.Queue()
        self.control: queue.Queue[m.SimCommand] = queue.Queue()
        self.twist_log = open(twist_log, "a", buffering=1) if twist_log else None
        rclpy = ros.rclpy
        self.context = rclpy.context.Context()
        kw: dict[str, Any] = {"context": self.context, "signal_handler_options": rclpy.signals.SignalHandlerOptions.NO}
        if self.rc.domain_id is not None:
            kw["domain_id"] = self.rc.domain_id
        rclpy.init(**kw)
        self.node = rclpy.create_node("jackal_standin", context=self.context)
        name = lambda key: ros2.topic_name(self.rc.namespace, getattr(self.rc, key))  # noqa: E731
        qos = lambda kind: ros2.qos_profile(ros, kind, 10)  # noqa: E731
        n = self.node
        self.pub_cloud = n.create_publisher(ros.PointCloud2, name("cloud_topic"), qos("sensor_data"))
        self.pub_joints = n.create_publisher(ros.JointState, name("joint_states_topic"), qos("reliable"))
        self.pub_odom = n.create_publisher(ros.Odometry, ros2.topic_name(self.rc.namespace, "platform/odom"),
                                           qos("reliable"))
        self.pub_filtered = n.create_publisher(ros.Odometry, name("odom_topic"), qos("reliable"))
        self.pub_estop = n.create_publisher(ros.Bool, name("estop_topic"), qos("sensor_data"))
        self.pub_truth = n.create_publisher(ros.Odometry, name("truth_topic"), qos("reliable"))
        self.pub_tf = None
        if ros.TFMessage is not None:
            self.pub_tf = n.create_publisher(ros.TFMessage, ros2.topic_name(self.rc.namespace, "tf_static"),
                                             qos("transient_local"))
        twist_cls = ros.TwistStamped if self.rc.cmd_vel_type == "TwistStamped" else ros.Twist
        n.create_subscription(twist_cls, name("cmd_vel_topic"), self._on_twist, qos("reliable"))
        n.create_subscription(ros.String, name("sim_command_topic"), self._on_sim_command, qos("reliable"))
        self.executor = rclpy.executors.SingleThreadedExecutor(context=self.context)
        self.executor.add_node(n)
        self.spin_thread = threading.Thread(target=self._spin, daemon=True, name="rclpy")
        self.spin_thread.start()

    def _spin(self) -> None:
        try:
            self.executor.spin()
        except Exception:  # noqa: BLE001 - shutdown wakes the executor with an error
            pass

    # -- ROS 2 in ---------------------------------------------------------------------
    def _on_twist(self, msg: Any) -> None:
        v, w = ros2.twist_values(msg)
        self.contacted = True
        stamp = getattr(msg, "header", None)
        if stamp is not None:  # a stale TwistStamped is dropped, as diff_drive_controller does
            ns = ros2.stamp_to_ns(stamp.stamp)
            if ns and time.time_ns() - ns > self.cmd_timeout_s * 1e9:
                self.twists_stale += 1
                log.warning("twist stamped %.3f s ago dropped (%d so far)", (time.time_ns() - ns) / 1e9,
                            self.twists_stale)
                return
        if self.twist_log is not None:
            self.twist_log.write(json.dumps({"t": time.time(), "v": v, "w": w}) + "\n")
        self.twists.put((v, w))

    def _on_sim_command(self, msg: Any) -> None:
        self.contacted = True
        try:
            self.control.put(m.SimCommand.model_validate_json(msg.data))
        except ValueError as exc:
            log.warning("sim command refused: %s", exc)

    # -- the platform ---------------------------------------------------------------------
    def _take_twist(self, timeout_s: float | None) -> tuple[float, float] | None:
        twist = None
        try:
            twist = self.twists.get(timeout=timeout_s) if timeout_s else self.twists.get_nowait()
            while True:
                twist = self.twists.get_nowait()
        except queue.Empty:
            pass
        return twist

    def _apply_twist(self, twist: tuple[float, float] | None) -> None:
        if twist is not None:
            self.setpoint = np.array(self.shaper.wheels_of_twist(*twist))
            self.last_twist_wall = time.monotonic()
        elif not self.lockstep and time.monotonic() - self.last_twist_wall > self.cmd_timeout_s:
            self.setpoint = np.zeros(2)
        if self.estop:
            self.setpoint = np.zeros(2)

    def _apply_control(self) -> bool:
        """Experiment commands; True when the state must be published at once. A command
        the simulator cannot apply is logged and skipped."""
        from dlfo.sim import SimError

        publish = False
        while True:
            try:
                c = self.control.get_nowait()
            except queue.Empty:
                return publish
            try:
                if c.action in ("reset", "set_world"):
                    if c.action == "set_world":
                        self.robot.set_world(c.world)
                    self.state = self.robot.reset(*c.pose)
                    self.setpoint = np.zeros(2)
                    self.clock_s += self.dt  # a reset takes one period: stamps stay unique
                    publish = True
                elif c.action == "set_payload":
                    self._set_payload(c)
                elif c.action in ("pause", "resume"):
                    self.paused = c.action == "pause"
                    self.setpoint = np.zeros(2)
                    publish = publish or c.action == "resume"
                elif c.action == "set_lidar":
                    self.robot.set_lidar(c.lidar)
                elif c.action == "push":
                    self.robot.push(c.push_force_n, c.push_duration_s)
                log.info("sim command %s done", c.action)
            except (SimError, ValueError) as exc:
                log.warning("sim command %s failed: %s", c.action, exc)

    def _set_payload(self, c: m.SimCommand) -> None:
        """Change the payload (mass 0 removes it) without stopping: the robot goes on from
        its current state with the new dynamics."""
        self.state = self.robot.set_payload(c.payload_mass_kg, c.payload_offset_m)
        self.params = self.robot.params

    def step(self) -> None:
        u = np.clip(self.setpoint - self.state.wheel_speeds, -self.limit, self.limit)  # Delta omega
        self.state = self.robot.step(u)
        self.clock_s += self.dt

    # -- ROS 2 out -------------------------------------------------------------------------
    def _stamp(self) -> int:
        return int(round(self.clock_s * 1e9)) if self.lockstep else time.time_ns()

    def publish_tf_static(self) -> None:
        """base_link -> the LiDAR frame, latched, on the namespace's tf_static."""
        if self.pub_tf is None:
            log.info("tf2_msgs is not installed: no tf_static published")
            return
        from geometry_msgs.msg import TransformStamped

        from dlfo.geometry import matrix_to_quat

        T = self.robot.T_body_sensor
        tf = TransformStamped()
        ros2.set_stamp(tf.header.stamp, time.time_ns())
        tf.header.frame_id, tf.child_frame_id = BASE_FRAME, LIDAR_FRAME
        tr = tf.transform.translation
        tr.x, tr.y, tr.z = (float(x) for x in T[:3, 3])
        q = matrix_to_quat(T[:3, :3])
        r = tf.transform.rotation
        r.w, r.x, r.y, r.z = (float(x) for x in q)
        msg = self.ros.TFMessage()
        msg.transforms = [tf]
        self.pub_tf.publish(msg)

    def publish(self, *, cloud: bool = True, stamp: int | None = None, stepped: bool = False) -> None:
        """The wheel states, odometry and e-stop at ``stamp``; with ``cloud``, the sweeps the
        step just taken completed (``stepped``), else, at rest (a start or a reset), one
        instantaneous scan."""
        ros, s = self.ros, self.state
        stamp = self._stamp() if stamp is None else stamp
        js = ros.JointState()
        ros2.set_stamp(js.header.stamp, stamp)
        js.name = list(WHEEL_JOINTS)
        (wl, wr), (al, ar), (tl, tr) = s.wheel_speeds, s.wheel_angles, s.wheel_torques
        js.velocity, js.position, js.effort = ([float(x) for x in vals] for vals in (
            (wl, wl, wr, wr), (al, al, ar, ar), (tl / 2, tl / 2, tr / 2, tr / 2)))
        self.pub_joints.publish(js)
        state = m.RobotState(stamp_ns=stamp, position=s.p, orientation=s.quat_wxyz, linear_velocity=s.v,
                             angular_velocity=s.omega, sim_time_s=self.clock_s)
        self.pub_truth.publish(ros2.fill_odometry(ros.Odometry(), state, frame_id="world", child_frame_id="base_link"))
        self.pub_odom.publish(ros2.fill_odometry(ros.Odometry(), state, frame_id="odom", child_frame_id="base_link"))
        self.pub_filtered.publish(ros2.fill_odometry(ros.Odometry(), state, frame_id="odom",
                                                     child_frame_id="base_link"))
        estop = ros.Bool()
        estop.data = self.estop
        self.pub_estop.publish(estop)
        cloud = cloud and self.robot.lidar_enabled
        if cloud and stepped:
            for sweep in self.robot.pop_sweeps():
                end = stamp - int(round((self.robot.time - sweep.stamp_s) * 1e9))
                self.pub_cloud.publish(self.cloud_message(sweep, end))
        elif cloud:
            self.robot.pop_sweeps()  # a revolution cut by a reset is not published
            self.pub_cloud.publish(self.cloud_message(self.robot.scan(), stamp))

    def cloud_message(self, scan: Any, end_ns: int) -> Any:
        """A revolution (:class:`dlfo.sim.lidar.LidarScan`, its last column at ``end_ns``) as
        an organised PointCloud2 in this stand-in's driver layout, NaN where no return, with
        per-point time and the header stamp of that driver (see the module docstring)."""
        lidar = self.robot.lidar
        p = self.params.lidar
        ranges = scan.ranges.reshape(-1)  # (n_beams * n_azimuth,) beam-major, NaN: no return
        pts = lidar.directions * ranges[:, None]  # (N, 3) sensor frame of each column's instant [m]
        ring = np.repeat(np.arange(p.n_beams, dtype=np.uint16), p.n_azimuth)
        intensity = np.where(np.isfinite(ranges), 100.0, 0.0).astype(np.float32)
        # each column's firing time from the last one [s]: the returns' own, else the nominal
        column = -(p.n_azimuth - 1 - np.arange(p.n_azimuth)) / (p.n_azimuth * p.rate_hz)
        if scan.time_offset_s.size:
            column[scan.azimuth_index] = scan.time_offset_s
        offsets = np.tile(column, p.n_beams)  # (N,) beam-major like the points
        values: dict[str, np.ndarray] = {"intensity": intensity, "ring": ring}
        stamp = end_ns
        if self.layout == "ouster":  # stamp: the first column; t [ns] from it
            first = float(column.min())
            stamp = end_ns + int(round(first * 1e9))
            values["t"] = np.round((offsets - first) * 1e9).astype(np.uint32)
        elif self.layout == "velodyne":  # stamp: the last packet; time [s] from it (<= 0)
            values["time"] = offsets.astype(np.float32)
        enc = ros2.encode_cloud(pts, layout=self.layout, height=p.n_beams, values=values)
        return ros2.fill_pointcloud2(self.ros.PointCloud2(), enc, self.ros.PointField, stamp_ns=stamp,
                                     frame_id=LIDAR_FRAME)

    # -- loops -----------------------------------------------------------------------------
    def run(self, stop: threading.Event) -> None:
        self.publish_tf_static()
        stop.wait(0.5)  # let the bridge match before the first state goes out
        self.publish()
        if self.lockstep:
            self._run_lockstep(stop)
        else:
            self._run_realtime(stop)

    def _run_realtime(self, stop: threading.Event) -> None:
        next_t = time.monotonic()
        while not stop.is_set():
            next_t += self.dt / self.cfg.sim.speedup
            if self._apply_control():
                self.publish()
            if not self.paused:
                self._apply_twist(self._take_twist(None))
                self.step()
                self.publish(stepped=True)
            delay = next_t - time.monotonic()
            if delay > 0:
                stop.wait(delay)
            else:
                next_t = time.monotonic()

    def _run_lockstep(self, stop: threading.Event) -> None:
        idle_since = time.monotonic()
        while not stop.is_set():
            if self._apply_control():
                self.publish()
                idle_since = time.monotonic()
            twist = self._take_twist(0.02)
            if self.paused:
                continue
            if twist is None:
                if not self.contacted and time.monotonic() - idle_since > IDLE_REPEAT_S:
                    self.publish(cloud=False, stamp=int(round(self.clock_s * 1e9)))
                    idle_since = time.monotonic()
                continue
            self._apply_twist(twist)
            self.step()
            self.publish(stepped=True)
            idle_since = time.monotonic()

    def close(self) -> None:
        """Stop the executor and wait for its thread before the node and context go (an
        rclpy thread still spinning when the interpreter exits aborts the process)."""
        try:
            shutdown_node(self.executor, self.spin_thread, self.node, self.context)
        finally:
            self.robot.close()
            if self.twist_log is not None:
                self.twist_log.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m dlfo_services.ros2_bridge.standin",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--config", metavar="FILE")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--twist-log", metavar="FILE", help="append every received twist as a JSON line")
    parser.add_argument("--cmd-timeout", type=float, default=J100_CMD_VEL_TIMEOUT_S,
                        help="zero wheel speeds after this long without a twist, and drop twists stamped "
                             "longer ago [s]")
    parser.add_argument("--layout", choices=("velodyne", "ouster"), default="velodyne",
                        help="the LiDAR driver whose PointCloud2 layout, per-point time and stamp to publish")
    parser.add_argument("--true-track", type=float, default=TRUE_TRACK_M,
                        help="the true robot's effective track [m] (skid-steer slip)")
    parser.add_argument("--lidar-hz", type=float, default=LIDAR_HZ, help="LiDAR revolutions per second")
    args = parser.parse_args(argv)
    setup_logging("standin")
    die_with_parent()
    try:
        ros = ros2.load_ros2()
    except ros2.Ros2Unavailable as exc:
        print(f"stand-in Jackal: {exc}", file=sys.stderr)
        return 2
    cfg = standin_config(load_config(args.config, args.overrides), true_track_m=args.true_track,
                         lidar_hz=args.lidar_hz)
    stop = threading.Event()
    install_stop_handlers(stop)
    jackal = StandinJackal(cfg, ros, twist_log=args.twist_log, cmd_timeout_s=args.cmd_timeout, layout=args.layout)

    def toggle_estop(_sig: int, _frame: object) -> None:
        jackal.estop = not jackal.estop
        log.info("emergency stop %s", "engaged" if jackal.estop else "released")

    signal.signal(signal.SIGUSR1, toggle_estop)
    log.info("stand-in Jackal up under %s (%s clock)", cfg.ros2_bridge.namespace, cfg.sim.clock)
    try:
        jackal.run(stop)
    finally:
        jackal.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())


# -- the demo through ROS 2 (``dlfo demo --robot ros2``) -------------------------------------


def demo_tree(tree: dict[str, Any]) -> None:
    """Settings of a demo run through the bridge and the stand-in (in place, on a config tree):
    the stand-in J100's true robot and 10 Hz LiDAR (:func:`standin_tree`, so that the
    oracle is the robot driven), the velocity input a Jackal takes, the simulation topics,
    lossless clouds, a namespace of its own, and twist limits that are the simulated robot's
    own (the stand-in's platform has no acceleration limit of its own)."""
    import uuid

    standin_tree(tree)
    rb = tree["ros2_bridge"]
    rb.update(namespace=f"/demo_{uuid.uuid4().hex[:8]}", truth_topic=rb["truth_topic"] or "sim/ground_truth",
              sim_command_topic=rb["sim_command_topic"] or "sim/command", lossless=True,
              max_linear_accel_mps2=1000.0, max_angular_accel_radps2=1000.0, max_angular_radps=20.0)
    # The lockstep clock waits for every command, however long a learner round delays it:
    # a wall-clock watchdog shorter than that would step the simulator with zero.
    rb["watchdog_s"] = max(rb["watchdog_s"], 10.0)


def demo_services(config_path: str) -> list[Any]:
    """The robot's part of the demo's launch profile: the stand-in Jackal and the bridge,
    both with the ROS 2 environment and a DDS domain of their own, loopback only."""
    import random

    from dlfo.runtime.launcher import ServiceSpec

    env = {k: v for k, v in ros2.ros2_env().items() if k in ("LD_LIBRARY_PATH", "AMENT_PREFIX_PATH")}
    env.update(ROS_DOMAIN_ID=str(random.randint(1, 101)), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    standin = [sys.executable, "-m", "dlfo_services.ros2_bridge.standin", "--config", config_path]
    return [ServiceSpec(name="jackal", command=standin, env=env),
            ServiceSpec(name="ros2_bridge", service="ros2_bridge", env=env)]


def interface_report(cfg: DlfoConfig) -> dict[str, Any]:
    """What the demo's report says about the robot interface of a run through ROS 2."""
    rb = cfg.ros2_bridge
    return {"robot": "ros2", "interface": "ros2_bridge", "robot_process": "stand-in Jackal (rclpy node, MuJoCo)",
            "namespace": rb.namespace, "cmd_vel": ros2.topic_name(rb.namespace, rb.cmd_vel_topic),
            "cmd_vel_type": rb.cmd_vel_type, "cloud_topic": ros2.topic_name(rb.namespace, rb.cloud_topic),
            "rmw": os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp"), "input_mode": cfg.sim.input.mode}
