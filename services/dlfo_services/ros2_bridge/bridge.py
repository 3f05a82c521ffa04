"""The bridge process: one rclpy node and one dlfo bus client (see :mod:`.main`)."""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import deque
from types import SimpleNamespace
from typing import Any

import numpy as np

from dlfo.config import DlfoConfig
from dlfo.runtime import procmem
from dlfo.runtime.bus import Bus
from dlfo.wire import messages as m
from dlfo.wire import ros2, topics
from dlfo.wire.ros2 import shutdown_node
from dlfo_services.ros2_bridge.core import BridgeCore, Decision, IntervalRecord

log = logging.getLogger("dlfo.ros2_bridge")

#: Closed intervals wait this long for the true state at their end (simulation) [s].
TRUTH_WAIT_S = 1.0
#: True states kept to find the one at an interval's end.
TRUTH_HISTORY = 64
#: Clouds whose timing the status reports (``cloud_stamp_age_ms_p50``, ``cloud_work_ms_p50``).
CLOUD_TIMING_WINDOW = 100
#: Every this many clouds the status's cloud timing is refreshed.
CLOUD_TIMING_EVERY = 10
#: Diagnostics of the bridge's own decisions that are news, not trouble.
INFO_CODES = frozenset({"command_stop", "command_resumed", "emergency_stop_released"})
#: How long the final zero twist may take to be acknowledged by a reliable subscriber [s].
FINAL_TWIST_ACK_S = 0.5


def make_core(cfg: DlfoConfig) -> BridgeCore:
    """The decision core from the ``ros2_bridge`` section."""
    rc = cfg.ros2_bridge
    limits = ros2.TwistLimits(max_linear_mps=rc.max_linear_mps, max_angular_radps=rc.max_angular_radps,
                              max_linear_accel_mps2=rc.max_linear_accel_mps2,
                              max_angular_accel_radps2=rc.max_angular_accel_radps2,
                              max_wheel_speed_radps=rc.max_wheel_speed_radps)
    # the platform's own inverse kinematics: the wheel speeds it runs are the set-points
    shaper = ros2.TwistShaper(wheel_radius_m=rc.wheel_radius_m, track_m=rc.wheel_separation_m, limits=limits,
                              separation_multiplier=rc.wheel_separation_multiplier,
                              radius_multiplier=rc.wheel_radius_multiplier)
    return BridgeCore(shaper, period_s=rc.control_period_s, watchdog_s=rc.watchdog_s,
                      refuse_delta_omega=rc.refuse_delta_omega_radps)


class Ros2Bridge:
    """Moves a ROS 2 robot's clouds, wheel states, odometry and e-stop onto the bus and
    dlfo's wheel commands to the robot as twists (see :mod:`dlfo_services.ros2_bridge.main`)."""

    def __init__(self, bus: Bus, cfg: DlfoConfig, ros: SimpleNamespace) -> None:
        from dlfo.config.factories import configured_extrinsic, point_time_spec

        self.bus, self.cfg, self.rc, self.ros = bus, cfg, cfg.ros2_bridge, ros
        rc = self.rc
        if rc.malloc_keep_mb > 0 and not procmem.keep_heap(rc.malloc_keep_mb):
            log.info("malloc's thresholds left as they are (no glibc mallopt here)")
        self.core = make_core(cfg)
        self.lock = threading.Lock()
        self.extrinsic = configured_extrinsic(cfg)
        self.point_time = point_time_spec(cfg)
        self.extrinsic_source = "config"
        self.tf_static: dict[str, Any] = {}
        #: Wall time of the first cloud read with the configured extrinsic while tf_static is
        #: read; None once tf_static has given one, or the fallback has been said.
        self.tf_static_since: float | None = None
        #: Set (under ``lock``) when the bridge stops: no twist is sent after the final zero.
        self.closing = False
        self.truth: deque[m.RobotState] = deque(maxlen=TRUTH_HISTORY)
        self.pending: list[tuple[IntervalRecord, float]] = []
        self.names = {k: ros2.topic_name(rc.namespace, getattr(rc, k)) for k in (
            "cloud_topic", "joint_states_topic", "odom_topic", "estop_topic", "cmd_vel_topic",
            "truth_topic", "sim_command_topic", "tf_static_topic") if getattr(rc, k)}
        self.twists_sent = 0
        #: (stamp age on arrival, bridge work) [ms] of the last clouds, see _note_cloud
        self.cloud_timing: deque[tuple[float, float]] = deque(maxlen=CLOUD_TIMING_WINDOW)
        # -- ROS 2
        rclpy = ros.rclpy
        self.context = rclpy.context.Context()
        init_kw: dict[str, Any] = {"context": self.context,
                                   "signal_handler_options": rclpy.signals.SignalHandlerOptions.NO}
        if rc.domain_id is not None:
            init_kw["domain_id"] = rc.domain_id
        rclpy.init(**init_kw)
        self.node = rclpy.create_node(rc.node_name, context=self.context)
        qos = lambda kind: ros2.qos_profile(ros, kind, rc.qos_depth)  # noqa: E731
        self.twist_cls = ros.TwistStamped if rc.cmd_vel_type == "TwistStamped" else ros.Twist
        self.pub_twist = self.node.create_publisher(self.twist_cls, self.names["cmd_vel_topic"], qos(rc.cmd_vel_qos))
        self.pub_sim = (self.node.create_publisher(ros.String, self.names["sim_command_topic"], qos("reliable"))
                        if "sim_command_topic" in self.names else None)
        # -- the bus (publishers before the ROS 2 subscriptions that feed them)
        self.pub_points = bus.publisher(topics.LIDAR_POINTS, lossless=rc.lossless)
        self.pub_wheels = bus.publisher(topics.WHEELS_ODOM, lossless=rc.lossless)
        self.pub_odom = bus.publisher(topics.STATE_ODOM, lossless=rc.lossless)
        self.pub_truth = bus.publisher(topics.STATE_TRUTH, lossless=rc.lossless)
        self.pub_applied = bus.publisher(topics.ROBOT_APPLIED)

        def sub(msg_type: Any, topic_key: str, handler: Any, qos_profile: Any, raw: bool = False) -> None:
            self.node.create_subscription(msg_type, self.names.get(topic_key, topic_key),
                                          self._guarded(handler, topic_key), qos_profile, raw=raw)

        # cloud_raw: the serialized cloud, read by ros2.pointcloud2_from_cdr (rclpy's conversion of
        # its data to an array.array, which would only be copied again, is skipped)
        sub(ros.PointCloud2, "cloud_topic", self._on_cloud_raw if rc.cloud_raw else self._on_cloud,
            qos(rc.cloud_qos), raw=rc.cloud_raw)
        sub(ros.JointState, "joint_states_topic", self._on_joints, qos(rc.joint_states_qos))
        sub(ros.Odometry, "odom_topic", self._on_odom, qos(rc.odom_qos))
        sub(ros.Bool, "estop_topic", self._on_estop, qos(rc.estop_qos))
        if "truth_topic" in self.names:
            sub(ros.Odometry, "truth_topic", self._on_truth, qos("reliable"))
        tf_static_read = rc.use_tf_static and ros.TFMessage is not None
        if tf_static_read:
            sub(ros.TFMessage, "tf_static_topic", self._on_tf_static, qos("transient_local"))
        bus.info.update(rmw=ros.rclpy.utilities.get_rmw_implementation_identifier(), estop=False,
                        cmd_vel=self.names["cmd_vel_topic"], cmd_vel_type=rc.cmd_vel_type,
                        cloud_topic=self.names["cloud_topic"], extrinsic_source=self.extrinsic_source,
                        tf_static_topic=self.names["tf_static_topic"] if tf_static_read else "",
                        watchdog_tripped=False, stop_commanded=False)
        if rc.use_tf_static and not tf_static_read:
            self._extrinsic_fallback("tf2_msgs is not installed, so tf_static is not read")
        self.sub_cmd = bus.subscribe(topics.CMD_WHEELS, self._on_command)
        self.sub_sim = bus.subscribe(topics.SIM_COMMAND, self._on_sim_command) if self.pub_sim is not None else None
        self.executor = rclpy.executors.SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.spin_thread = threading.Thread(target=self._spin, name="rclpy", daemon=True)
        self.spin_thread.start()

    # -- ROS 2 -> bus (executor thread) ----------------------------------------------------
    def _spin(self) -> None:
        try:
            self.executor.spin()
        except Exception as exc:  # noqa: BLE001 - shutdown raises from a waiting executor
            if self.context.ok():
                log.exception("ROS 2 executor stopped: %r", exc)

    def _bad(self, topic_key: str, exc: Exception) -> None:
        self.bus.diagnostic("ros2_message_refused", str(exc), key=self.names.get(topic_key, topic_key))

    def _guarded(self, handler: Any, topic_key: str) -> Any:
        """``handler`` with any exception it raises logged and reported: an exception that
        reached rclpy's executor would end its spin, and with it every ROS 2 subscription."""

        def run(msg: Any) -> None:
            try:
                handler(msg)
            except Exception as exc:  # noqa: BLE001 - one bad message must not stop the bridge
                log.exception("handler for %s failed", self.names.get(topic_key, topic_key))
                self.bus.diagnostic("handler_error", repr(exc), key=self.names.get(topic_key, topic_key))

        return run

    def _on_cloud_raw(self, raw: bytes) -> None:
        arrived_ns = time.time_ns()
        topic = self.names["cloud_topic"]
        try:
            msg = ros2.pointcloud2_from_cdr(raw, topic=topic)
            if msg is None:  # not little-endian CDR: rclpy reads it
                from rclpy.serialization import deserialize_message

                try:
                    msg = deserialize_message(raw, self.ros.PointCloud2)
                except Exception as exc:  # noqa: BLE001 - rclpy raises several types for bad bytes
                    raise ros2.Ros2MessageError(f"{topic}: not a serialized PointCloud2 ({exc})") from None
        except ros2.Ros2MessageError as exc:
            self._bad("cloud_topic", exc)
            return
        self._on_cloud(msg, arrived_ns)

    def _on_cloud(self, msg: Any, arrived_ns: int | None = None) -> None:
        arrived_ns = time.time_ns() if arrived_ns is None else arrived_ns
        try:
            cloud = ros2.cloud_from_pointcloud2(msg, self._extrinsic_for(msg.header.frame_id),
                                                topic=self.names["cloud_topic"], point_time=self.point_time)
        except ros2.Ros2MessageError as exc:
            self._bad("cloud_topic", exc)
            return
        with self.lock:
            self.core.on_interval_start(cloud.stamp_ns)
        self.pub_points.put(cloud)
        self._note_cloud(arrived_ns, cloud.stamp_ns)
        self._flush_applied()

    def _note_cloud(self, arrived_ns: int, stamp_ns: int) -> None:
        """Keep the timing of the cloud just put and, every few clouds, report the window's medians: the
        stamp's age when the callback ran (wall clock minus header stamp: the sensor-to-bridge
        delay where the driver stamps with this host's clock) and the bridge's own work from
        the callback to the bus (with ``cloud_raw: false``, after rclpy's conversion)."""
        self.cloud_timing.append(((arrived_ns - stamp_ns) / 1e6, (time.time_ns() - arrived_ns) / 1e6))
        if self.pub_points.sent % CLOUD_TIMING_EVERY == 0:
            age, work = np.median(np.asarray(self.cloud_timing), axis=0)
            self.bus.info.update(cloud_stamp_age_ms_p50=round(float(age), 3), cloud_work_ms_p50=round(float(work), 3))

    def _on_joints(self, msg: Any) -> None:
        rc = self.rc
        try:
            left, right = ros2.wheel_values(msg.name, msg.velocity, rc.left_joints, rc.right_joints,
                                            what="velocity", topic=self.names["joint_states_topic"])
        except ros2.Ros2MessageError as exc:
            self._bad("joint_states_topic", exc)
            return
        stamp = ros2.stamp_to_ns(msg.header.stamp)
        with self.lock:
            self.core.on_wheels(stamp, left, right)
        self.pub_wheels.put(m.WheelOdometry(stamp_ns=stamp, left=left, right=right))

    def _on_odom(self, msg: Any) -> None:
        try:
            self.pub_odom.put(ros2.state_from_odometry(msg, frame="odom"))
        except ros2.Ros2MessageError as exc:
            self._bad("odom_topic", exc)

    def _on_truth(self, msg: Any) -> None:
        try:
            state = ros2.state_from_odometry(msg, frame="world")
        except ros2.Ros2MessageError as exc:
            self._bad("truth_topic", exc)
            return
        with self.lock:
            self.truth.append(state)
        self.pub_truth.put(state)
        self._flush_applied()

    def _on_estop(self, msg: Any) -> None:
        decision = self._decide(lambda: self.core.on_estop(bool(msg.data)))
        if decision.code:
            self.bus.info.update(estop=self.core.estop)
        self._report(decision)

    def _on_tf_static(self, msg: Any) -> None:
        for t in msg.transforms:
            self.tf_static[str(t.child_frame_id).lstrip("/")] = t

    def _extrinsic_for(self, frame_id: str) -> np.ndarray:
        if self.tf_static:
            T = ros2.extrinsic_from_transforms(self.tf_static.values(), self.rc.base_frame, frame_id)
            if T is not None:
                if self.extrinsic_source != "tf_static":
                    self.extrinsic_source = "tf_static"
                    self.tf_static_since = None
                    self.bus.info.update(extrinsic_source="tf_static")
                    log.info("LiDAR extrinsic from %s (%s -> %s)", self.names["tf_static_topic"], frame_id,
                             self.rc.base_frame)
                return T
        if self.extrinsic_source == "config" and self.bus.info.get("tf_static_topic"):
            now = time.monotonic()
            if self.tf_static_since is None:
                self.tf_static_since = now
            elif now - self.tf_static_since >= self.rc.tf_static_wait_s:
                have = ", ".join(sorted(self.tf_static)) or "none"
                self._extrinsic_fallback(f"{self.names['tf_static_topic']} has given no transform from "
                                         f"{self.rc.base_frame} to {frame_id!r} in {self.rc.tf_static_wait_s:g} s "
                                         f"of clouds (child frames seen: {have})")
        return self.extrinsic

    def _extrinsic_fallback(self, why: str) -> None:
        """Say at WARN, in the status and as a diagnostic, that the configured extrinsic is used."""
        ic = self.cfg.lidar_ingest
        detail = (f"{why}: the LiDAR extrinsic is lidar_ingest.extrinsic_xyz={list(ic.extrinsic_xyz)} "
                  f"extrinsic_rpy={list(ic.extrinsic_rpy)}")
        self.extrinsic_source = "config (no tf_static)"
        self.tf_static_since = None
        log.warning("%s", detail)
        self.bus.info.update(extrinsic_source=self.extrinsic_source)
        self.bus.diagnostic("tf_static_unavailable", detail, key=self.names.get("tf_static_topic", "tf_static"))

    # -- bus -> ROS 2 (Zenoh callback threads) ---------------------------------------------
    def _on_command(self, cmd: m.WheelCommand) -> None:
        self._report(self._decide(lambda: self.core.on_command(cmd, time.monotonic())))

    def _on_sim_command(self, cmd: m.SimCommand) -> None:
        assert self.pub_sim is not None
        out = self.ros.String()
        out.data = json.dumps(cmd.model_dump(mode="json", include={
            "action", "pose", "world", "payload_mass_kg", "payload_offset_m", "push_force_n", "push_duration_s"}))
        with self.lock:
            if not self.closing:
                self.pub_sim.publish(out)

    def _decide(self, decide: Any) -> Decision:
        """Take a decision of the core and send its twist, both under the lock: twists leave
        in the order they were decided, and none once the bridge is closing (a command
        still being delivered then is dropped)."""
        with self.lock:
            if self.closing:
                self.bus.count("commands_dropped_closing")
                return Decision()
            decision = decide()
            if decision.twist is not None:
                self._publish_twist(*decision.twist)
        return decision

    def _report(self, decision: Decision) -> None:
        """The status and diagnostic of a decision (outside the lock)."""
        if decision.code:
            if decision.code == "watchdog":
                self.bus.info.update(watchdog_tripped=True)
            if decision.code in ("command_stop", "command_resumed"):
                self.bus.info.update(stop_commanded=decision.code == "command_stop")
            level = ("error" if decision.code == "emergency_stop" else
                     "info" if decision.code in INFO_CODES else "warn")
            self.bus.diagnostic(decision.code, decision.refused, key=topics.CMD_WHEELS.name, level=level)
        if decision.twist is not None and decision.code != "watchdog" and self.bus.info.get("watchdog_tripped"):
            self.bus.info.update(watchdog_tripped=False)

    def _publish_twist(self, v: float, w: float) -> None:
        """Send one twist (called under ``lock``)."""
        msg = ros2.fill_twist(self.twist_cls(), v, w)
        if self.rc.cmd_vel_type == "TwistStamped":
            ros2.set_stamp(msg.header.stamp, time.time_ns())
            msg.header.frame_id = self.rc.cmd_vel_frame_id
        self.pub_twist.publish(msg)
        self.twists_sent += 1
        self.bus.count("twists_sent")

    # -- intervals -------------------------------------------------------------------------
    def _truth_at(self, stamp_ns: int) -> m.RobotState | None:
        tol = 0.25 * self.rc.control_period_s * 1e9
        for s in reversed(self.truth):
            if abs(s.stamp_ns - stamp_ns) <= tol:
                return s
        return None

    def _flush_applied(self) -> None:
        """Publish the closed intervals; with a truth topic, each once its end state is in."""
        now = time.monotonic()
        with self.lock:
            self.pending += [(rec, now) for rec in self.core.take_closed()]
            ready, waiting = [], []
            for rec, t in self.pending:
                after = self._truth_at(rec.end_ns) if "truth_topic" in self.names else None
                if "truth_topic" in self.names and after is None and now - t < TRUTH_WAIT_S:
                    waiting.append((rec, t))
                else:
                    ready.append((rec, after))
            self.pending = waiting
        for rec, after in ready:
            msg = rec.applied(max((rec.end_ns - rec.start_ns) / 1e9, 1e-6), after)
            if msg is None:
                self.bus.count("intervals_without_wheel_state")
                continue
            self.pub_applied.put(msg)

    # -- loop ------------------------------------------------------------------------------
    def run(self, stop: threading.Event) -> None:
        """The watchdog at twice the control rate until ``stop``; then :meth:`stop_commands`."""
        period = self.rc.control_period_s / 2
        while not stop.wait(period):
            self._report(self._decide(lambda: self.core.tick(time.monotonic())))
            self._flush_applied()
        self.stop_commands()

    def stop_commands(self) -> None:
        """Stop taking bus commands, then send the final zero twist, the last twist sent
        (where anything was commanded since the last zero): the ``cmd/wheels`` subscriber is
        undeclared, and a command already being delivered finds ``closing`` set under the
        lock and is dropped."""
        for sub in (self.sub_cmd, self.sub_sim):
            if sub is not None:
                sub.undeclare()
        with self.lock:
            self.closing = True
            sent_any = self.core.last_command_wall is not None and not self.core.tripped
            if sent_any:
                self._publish_twist(*self.core.shaper.stop())
        if sent_any:
            log.info("stopping: zero twist sent")
            self._wait_twist_acked()

    def _wait_twist_acked(self) -> None:
        """Give the final twist time to leave before the node goes: until every reliable
        subscriber has acknowledged it (at most FINAL_TWIST_ACK_S), else a short pause."""
        try:
            from rclpy.duration import Duration

            if self.rc.cmd_vel_qos == "reliable" and self.pub_twist.wait_for_all_acked(
                    Duration(nanoseconds=int(FINAL_TWIST_ACK_S * 1e9))):
                return
        except Exception:  # noqa: BLE001 - an RMW without acknowledgements: the pause below
            pass
        time.sleep(0.05)

    def close(self) -> None:
        """Stop the executor and wait for its thread before the node and context go (an
        rclpy thread still spinning when the interpreter exits aborts the process). Bus
        commands are stopped first (:meth:`stop_commands`, where :meth:`run` has not)."""
        if not self.closing:
            self.stop_commands()
        shutdown_node(self.executor, self.spin_thread, self.node, self.context)
