"""The simulated Jackal: MuJoCo physics and LiDAR standing in for the robot.

Run it::

    dlfo run sim_robot                                 # real time, off-nominal true robot
    dlfo run sim_robot --set sim.clock=lockstep        # one step per received command
    dlfo run sim_robot --set sim.nominal=true          # the robot the nominal model assumes

Publishes ``lidar/points`` (sensor frame, extrinsic in the message), ``state/truth``
(world pose, body twist), ``wheels/odom`` and ``sim/clock`` every control period;
subscribes ``cmd/wheels`` and ``sim/command`` (reset to a pose, switch world, change
the payload while the robot drives (the state carries over), push the chassis with a
world-frame force for a while (``push``), pause and resume: a paused simulator ignores
commands; reset, set_world and resume publish the resulting state at once; ``set_lidar``
stops or restarts the LiDAR, for experiments that read no clouds; a command the simulator
cannot apply is reported as a ``sim_command_failed`` diagnostic). A wheel command that is
not finite, in the wrong input mode, or beyond ``sim.refuse_factor`` times the saturation
limit is refused with a diagnostic; no valid command for ``sim.watchdog_s`` means zero
input and a diagnostic.
"""

from __future__ import annotations

import logging
import queue
import threading
import time

import numpy as np

from dlfo.config import DlfoConfig
from dlfo.config.factories import sim_params
from dlfo.runtime.bus import Bus
from dlfo.runtime.service import SteadyWallClock, run_periodic, run_service
from dlfo.sim import SimError, SimRobot
from dlfo.wire import messages as m
from dlfo.wire import topics

log = logging.getLogger("dlfo.sim_robot")


class SimService:
    """Steps a :class:`SimRobot` and moves its data on and off the bus."""

    def __init__(self, bus: Bus, cfg: DlfoConfig) -> None:
        self.bus, self.cfg, self.sc = bus, cfg, cfg.sim
        self.params = sim_params(cfg)
        self.robot = SimRobot(self.params, seed=cfg.seed)
        self.limit = self.params.input.command_limit()
        self.dt = self.params.physics.control_period_s
        self.clock_s = 0.0  # simulated time since start, across resets [s]
        self.last_cmd: m.WheelCommand | None = None
        self.last_cmd_clock = -np.inf
        self.watchdog_tripped = False
        self.paused = False
        self.commands: queue.Queue[m.WheelCommand] = queue.Queue(maxsize=64)
        self.control: queue.Queue[m.SimCommand] = queue.Queue()
        lossless = self.sc.clock == "lockstep"  # nothing is late in lockstep: drop nothing
        self.pub_points = bus.publisher(topics.LIDAR_POINTS, lossless=lossless)
        self.pub_truth = bus.publisher(topics.STATE_TRUTH, lossless=lossless)
        self.pub_odom = bus.publisher(topics.WHEELS_ODOM, lossless=lossless)
        self.pub_clock = bus.publisher(topics.SIM_CLOCK)
        # What was applied over each interval, recoverable: the trainer's inputs and truth.
        self.pub_applied = bus.publisher(topics.ROBOT_APPLIED)
        self.applied_source = "watchdog"
        self.last_stamp = 0
        self.steps_per_scan = max(1, round(1.0 / (self.params.lidar.rate_hz * self.dt)))
        self.steps_since_scan = 0
        self.wall = SteadyWallClock()  # real-time stamps that a wall-clock step cannot reorder
        #: Where the service's time goes [s, wall], in its status ``info.stage_s``: physics,
        #: LiDAR casting, publishing, and (lockstep) waiting for the next command.
        self.stage_s = dict.fromkeys(("physics", "lidar", "publish", "wait_command"), 0.0)
        # the status reads it as it is: its keys never change, so no copy per step
        bus.info["stage_s"] = self.stage_s
        bus.subscribe(topics.CMD_WHEELS, self._on_command)
        bus.subscribe(topics.SIM_COMMAND, self.control.put)
        x, y, yaw = self.sc.start_pose
        self.state = self.robot.reset(x, y, yaw)
        bus.info.update(world=self.params.world.name, mode=self.params.input.mode, clock=self.sc.clock, lidar=True)

    # -- input --------------------------------------------------------------------
    def _on_command(self, cmd: m.WheelCommand) -> None:
        u = cmd.as_array()
        if cmd.mode != self.params.input.mode:
            self.bus.diagnostic("command_wrong_mode", f"{cmd.mode} command sent to a {self.params.input.mode} robot",
                                key=topics.CMD_WHEELS.name)
            return
        if not np.all(np.isfinite(u)) or np.any(np.abs(u) > self.sc.refuse_factor * self.limit):
            self.bus.diagnostic("command_out_of_range",
                                f"command {u.tolist()} outside +-{self.sc.refuse_factor * self.limit:g}",
                                key=topics.CMD_WHEELS.name)
            return
        try:
            self.commands.put_nowait(cmd)
        except queue.Full:
            self.bus.count("commands_dropped")

    def _take_command(self, block_s: float | None) -> m.WheelCommand | None:
        """Newest queued command (waits up to ``block_s`` for one when given)."""
        cmd = None
        try:
            cmd = self.commands.get(timeout=block_s) if block_s else self.commands.get_nowait()
            while True:
                cmd = self.commands.get_nowait()
        except queue.Empty:
            pass
        if cmd is not None and self.sc.clock == "lockstep" and 0 < cmd.stamp_ns < self.last_stamp:
            # lockstep: a command answering a state older than the newest one sent (an
            # answer to the same state came already, e.g. one sent while paused) would
            # drive the next interval with the previous state's input: dropped
            self.bus.count("stale_commands")
            return None
        return cmd

    def _input(self, cmd: m.WheelCommand | None) -> np.ndarray:
        """The input applied over the next interval; sets ``applied_source``."""
        self.applied_source = "command" if cmd is not None else "hold"
        if cmd is not None:
            self.last_cmd, self.last_cmd_clock = cmd, self.clock_s
            self.watchdog_tripped = False
        if self.last_cmd is None or self.clock_s - self.last_cmd_clock > self.sc.watchdog_s:
            self.applied_source = "watchdog"
            if self.last_cmd is not None and not self.watchdog_tripped:
                self.watchdog_tripped = True
                self.bus.diagnostic("watchdog", f"no valid command for {self.sc.watchdog_s} s: zero input",
                                    key=topics.CMD_WHEELS.name)
            return np.zeros(2)
        if self.last_cmd.stop and self.params.input.mode == "velocity":
            # zero set-points: the increment that brings the measured speeds to rest
            return np.clip(-self.state.wheel_speeds, -self.limit, self.limit)
        return np.clip(self.last_cmd.as_array(), -self.limit, self.limit)

    # -- experiment commands -----------------------------------------------------------
    def _apply_control(self) -> bool:
        """Apply the queued experiment commands; True when one moved the robot (a reset or
        a world switch), whose state is then published at once."""
        moved = False
        while True:
            try:
                c = self.control.get_nowait()
            except queue.Empty:
                return moved
            try:
                if c.action == "reset":
                    self.state = self.robot.reset(*c.pose)
                    moved = True
                    self.last_cmd = None
                    # A reset takes one control period of the service clock, so every
                    # published state has a unique, increasing stamp.
                    self.clock_s += self.dt
                    self.last_stamp = self._stamp()
                elif c.action == "set_world":
                    self.robot.set_world(c.world)
                    self.state = self.robot.reset(*c.pose)
                    moved = True
                    self.clock_s += self.dt
                    self.last_stamp = self._stamp()
                elif c.action == "set_payload":
                    self._set_payload(c)
                elif c.action in ("pause", "resume"):
                    self.paused = c.action == "pause"
                    self.last_cmd = None
                elif c.action == "set_lidar":
                    self.robot.set_lidar(c.lidar)
                    self.bus.info.update(lidar=c.lidar)
                elif c.action == "push":
                    self.robot.push(c.push_force_n, c.push_duration_s)
                log.info("sim command %s done", c.action)
            except (SimError, ValueError) as exc:
                self.bus.diagnostic("sim_command_failed", f"{c.action}: {exc}", key=topics.SIM_COMMAND.name)

    def _set_payload(self, c: m.SimCommand) -> None:
        """Change the payload (mass 0 removes it) without stopping: the robot goes on from
        its current state with the new dynamics."""
        self.state = self.robot.set_payload(c.payload_mass_kg, c.payload_offset_m)
        self.params = self.robot.params

    # -- output -----------------------------------------------------------------------
    def _stamp(self) -> int:
        return int(round(self.clock_s * 1e9)) if self.sc.clock == "lockstep" else self.wall.now_ns()

    def _truth(self, stamp: int) -> m.RobotState:
        s = self.state
        return m.RobotState(stamp_ns=stamp, position=s.p, orientation=s.quat_wxyz, linear_velocity=s.v,
                            angular_velocity=s.omega, sim_time_s=self.clock_s)

    def publish(self, stamp: int | None = None, *, stepped: bool = False) -> None:
        """The state at ``stamp`` and the LiDAR: with ``sim.lidar.motion_skew`` the sweeps
        completed in the step just taken (``stepped``), each stamped at its last column with
        per-point times, else (and after a reset or a resume, at rest) one instantaneous scan."""
        s, stamp = self.state, self._stamp() if stamp is None else stamp
        self.last_stamp = stamp  # the stamp of the state the next input starts from
        self.pub_truth.put(self._truth(stamp))
        self.pub_odom.put(m.WheelOdometry(stamp_ns=stamp, left=float(s.wheel_speeds[0]),
                                          right=float(s.wheel_speeds[1])))
        if not self.robot.lidar_enabled:
            pass
        elif self.params.lidar.motion_skew and stepped:
            for sweep in self.robot.pop_sweeps():
                end = stamp - int(round((self.robot.time - sweep.stamp_s) * 1e9))
                self.pub_points.put(m.PointCloud(stamp_ns=max(end, 0), points=sweep.points,
                                                 time_offset_s=sweep.time_offset_s, extrinsic=sweep.T_body_sensor))
        else:
            self.robot.pop_sweeps()  # a sweep cut by a reset is not published
            # an instantaneous scan per revolution (every step at the default 20 Hz), and at rest
            self.steps_since_scan = self.steps_since_scan + 1 if stepped else 0
            if not stepped or self.steps_since_scan >= self.steps_per_scan:
                self.steps_since_scan = 0
                scan = self.robot.scan()
                self.pub_points.put(m.PointCloud(stamp_ns=stamp, points=scan.points, extrinsic=scan.T_body_sensor))
        self.pub_clock.put(m.Tick(stamp_ns=stamp, sim_time_s=self.clock_s, step=int(round(self.clock_s / self.dt))))

    def step(self, cmd: m.WheelCommand | None) -> None:
        if self._apply_control() and self.paused:
            # a command that came with a reset of the paused robot: the reset's state still
            # goes out (it is what a driver waits for), the command is dropped
            self.publish()
        if self.paused:
            return
        u = self._input(cmd)
        t_k = self.last_stamp
        robot, t0 = self.robot, time.perf_counter()
        lidar0 = robot.lidar_s
        try:
            self.state = robot.step(u)
        except SimError as exc:
            self.bus.diagnostic("sim_diverged", str(exc), level="error")
            self.state = robot.reset(*self.sc.start_pose)
        t1 = time.perf_counter()
        cast = robot.lidar_s - lidar0
        self.stage_s["lidar"] += cast
        self.stage_s["physics"] += t1 - t0 - cast
        self.clock_s += self.dt
        applied = self.last_cmd if self.applied_source != "watchdog" else None
        stamp = self._stamp()
        self.pub_applied.put(m.AppliedInput(
            stamp_ns=t_k, mode=self.params.input.mode, left=float(u[0]), right=float(u[1]), dt_s=self.dt,
            source=self.applied_source, command_seq=applied.seq if applied is not None else 0,
            model_version=applied.model_version if applied is not None else "",
            state_after=self._truth(stamp)))
        lidar0 = robot.lidar_s
        self.publish(stamp, stepped=True)
        cast = robot.lidar_s - lidar0  # an instantaneous scan is cast while publishing
        self.stage_s["lidar"] += cast
        self.stage_s["publish"] += time.perf_counter() - t1 - cast

    # -- loops ----------------------------------------------------------------------
    def run(self, stop: threading.Event) -> None:
        stop.wait(0.3)  # let subscribers match before the first state goes out
        self.publish()
        if self.sc.clock == "lockstep":
            self._run_lockstep(stop)
        else:
            self._run_realtime(stop)

    def _run_realtime(self, stop: threading.Event) -> None:
        run_periodic(self.dt / self.sc.speedup, lambda: self.step(self._take_command(None)), stop,
                     on_late=lambda: self.bus.count("late_ticks"))

    def _run_lockstep(self, stop: threading.Event) -> None:
        timeout = self.sc.lockstep_timeout_s
        while not stop.is_set():
            t0 = time.perf_counter()
            cmd = self._take_command(0.05)
            if cmd is None:
                waited = 0.05
                while cmd is None and not stop.is_set() and (timeout == 0 or waited < timeout):
                    if not self.control.empty():
                        break
                    cmd = self._take_command(0.05)
                    waited += 0.05
                if cmd is None and not self.control.empty():
                    self._apply_control()
                    self.publish()
                    continue
                if cmd is None and (stop.is_set() or timeout == 0):
                    continue
            if not self.paused:
                self.stage_s["wait_command"] += time.perf_counter() - t0
            self.step(cmd)


def main(cfg: DlfoConfig) -> int:
    def body(bus: Bus, c: DlfoConfig, stop: threading.Event) -> None:
        svc = SimService(bus, c)
        bus.set_ready()
        try:
            svc.run(stop)
        finally:
            svc.robot.close()

    return run_service("sim_robot", cfg, body)
