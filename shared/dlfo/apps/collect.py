"""Excitation and data collection over the bus (``dlfo collect``).

Drives the robot like any controller would, only through the bus: for each of D
trajectories it resets the simulated robot to a collision-free start pose
(``sim/command``), marks the trajectory's start with its initial state
(``collect/events``), sends N persistently exciting commands, one per received state,
and marks the end. Everything on the bus (scans, commands, states, events) is recorded
to MCAP as it happens.

Against a real robot (``--set collect.real_robot=true``) no reset is sent: the driver
starts each trajectory from wherever the robot stands, caps the commanded speed, and
stops (zero command) as soon as the state stream goes quiet for
``collect.state_timeout_s``.

Defaults are a quick data set; ``--paper`` gives the paper's (N, D, dt) = (250, 32, 0.05)
(the ``collect`` part of the ``paper`` preset, :mod:`dlfo.config.presets`).
"""

from __future__ import annotations

import argparse
import logging
import queue
import threading
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from dlfo.config import DlfoConfig, dump_config
from dlfo.config.presets import with_preset
from dlfo.recording.mcaplog import open_recorder
from dlfo.runtime.bus import Bus, payload_bytes
from dlfo.runtime.service import setup_logging
from dlfo.wire import messages as m
from dlfo.wire import topics

log = logging.getLogger("dlfo.apps.collect")


class CollectionError(RuntimeError):
    """The robot stopped answering, or a trajectory could not be driven."""


class Collector:
    """Drives trajectories over the bus (see module docstring)."""

    def __init__(self, bus: Bus, cfg: DlfoConfig) -> None:
        self.bus, self.cfg, self.cc = bus, cfg, cfg.collect
        self.states: queue.Queue[m.RobotState] = queue.Queue()
        self.wheels = np.zeros(2)
        bus.subscribe(topics.STATE_TRUTH, self.states.put)
        bus.subscribe(topics.WHEELS_ODOM, self._on_odom)
        self.cmd = bus.publisher(topics.CMD_WHEELS)
        self.sim = bus.publisher(topics.SIM_COMMAND)
        self.events = bus.publisher(topics.COLLECT_EVENTS)

    def _on_odom(self, msg: m.WheelOdometry) -> None:
        self.wheels = np.array([msg.left, msg.right])

    def _next_state(self, timeout_s: float) -> m.RobotState:
        try:
            return self.states.get(timeout=timeout_s)
        except queue.Empty:
            self.stop_robot()
            raise CollectionError(f"no state for {timeout_s} s: stopped the robot") from None

    def _drain(self) -> None:
        while not self.states.empty():
            self.states.get_nowait()

    def stop_robot(self) -> None:
        self.cmd.put(m.WheelCommand(mode=self.cfg.sim.input.mode, left=0.0, right=0.0, stop=True))

    def _reset_to(self, start: tuple[float, float, float]) -> m.RobotState:
        self._drain()
        self.sim.put(m.SimCommand(action="reset", pose=start))
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            st = self._next_state(self.cc.state_timeout_s + 10.0)
            if (np.hypot(st.position[0] - start[0], st.position[1] - start[1]) < 0.05
                    and np.linalg.norm(st.linear_velocity) < 1e-3):
                return st
        raise CollectionError(f"robot did not reach the reset pose {start}")

    def drive(self, index: int, plan: object, progress: tqdm | None = None) -> int:
        """Drive one trajectory; returns the number of steps driven."""
        excitation = plan.excitation  # type: ignore[attr-defined]
        if self.cc.real_robot:
            self._drain()
            x0 = self._next_state(self.cc.state_timeout_s)
        else:
            x0 = self._reset_to(plan.start)  # type: ignore[attr-defined]
        n, dt = excitation.n_steps, excitation.dt_s
        self.events.put(m.TrajectoryEvent(stamp_ns=x0.stamp_ns, event="start", index=index, steps=n, dt_s=dt,
                                          initial_state=x0))
        mode = self.cfg.sim.input.mode
        st = x0
        for k in range(n):
            u = excitation.command(k, self.wheels)
            # Stamped with the state it answers: the command active from that instant on.
            self.cmd.put(m.WheelCommand(stamp_ns=st.stamp_ns, mode=mode, left=float(u[0]), right=float(u[1])))
            st = self._next_state(self.cc.state_timeout_s)
            if self.cc.real_robot and np.linalg.norm(st.linear_velocity[:2]) > self.cc.max_speed_mps:
                self.stop_robot()
                log.warning("speed limit %.2f m/s exceeded: trajectory %d cut at step %d",
                            self.cc.max_speed_mps, index, k)
                n = k + 1
                break
            if progress is not None:
                progress.update(1)
        self.events.put(m.TrajectoryEvent(stamp_ns=st.stamp_ns, event="end", index=index, steps=n, dt_s=dt))
        return n


def wait_until_ready(bus: Bus, timeout_s: float) -> None:
    """Before driving: every live service of this robot must be ready (subscribed), so
    none of them misses the start of the data. Raises :class:`CollectionError`."""
    from dlfo.runtime.introspect import wait_ready

    try:
        ready = wait_ready(bus, None, timeout_s=timeout_s)
    except TimeoutError as exc:
        raise CollectionError(str(exc)) from None
    log.info("services ready: %s", ", ".join(sorted(ready)) or "none")
    time.sleep(0.2)  # this client's own subscriptions reach the router


def make_plans(cfg: DlfoConfig) -> list:
    """Collision-free trajectory plans for the configured world and robot."""
    from dlfo.config.factories import sim_params
    from dlfo.sim.excitation import ExcitationParams
    from dlfo.sim.rollout import collision_free_plans
    from dlfo.sim.world import make_world

    cc = cfg.collect
    params = sim_params(cfg)
    excitation = ExcitationParams(kind=cc.excitation, mode=params.input.mode, n_steps=cc.steps, dt_s=cc.dt_s)
    world = make_world(params.world.name, params.world.seed)
    return collision_free_plans(world, params, excitation, n_trajectories=cc.trajectories, seed=cfg.seed)


def collect(cfg: DlfoConfig, output: str | Path, stop: threading.Event | None = None) -> dict:
    """Run a whole collection into ``output``; returns a summary."""
    stop = stop or threading.Event()
    plans = make_plans(cfg)
    total = sum(p.excitation.n_steps for p in plans)
    rec = open_recorder(cfg, output, purpose="collect")  # the recorder service's policy and clock
    rec.add_attachment("config.yaml", dump_config(cfg).encode(), "application/yaml")
    steps = 0
    t0 = time.monotonic()
    last_pair = [0.0]

    def on_sample(s) -> None:  # type: ignore[no-untyped-def]
        key = str(s.key_expr)
        if key.endswith("registration/pairs"):
            last_pair[0] = time.monotonic()
        rec.write_sample(key, str(s.encoding), payload_bytes(s.payload))

    with Bus(cfg.bus, "collect") as bus:
        bus.subscribe_raw(f"dlfo/{cfg.bus.robot_id}/**", on_sample)
        collector = Collector(bus, cfg)
        wait_until_ready(bus, cfg.collect.ready_timeout_s)
        try:
            with tqdm(total=total, unit="step", desc="collect", dynamic_ncols=True) as bar:
                for i, plan in enumerate(plans):
                    if stop.is_set():
                        break
                    bar.set_postfix_str(f"trajectory {i + 1}/{len(plans)}")
                    steps += collector.drive(i, plan, bar)
        finally:
            collector.stop_robot()
            time.sleep(0.3)
        # Registration may lag the lockstep clock: keep recording until its pairs stop.
        deadline = time.monotonic() + cfg.collect.drain_timeout_s
        while last_pair[0] and time.monotonic() - last_pair[0] < 1.5 and time.monotonic() < deadline:
            time.sleep(0.2)
    rec.close()
    summary = {"trajectories": len(plans), "steps": steps, "wall_s": time.monotonic() - t0,
               "messages": rec.stats.messages, "output": str(output)}
    log.info("collected %(trajectories)d trajectories, %(steps)d steps in %(wall_s).1f s", summary)
    return summary


def cli_collect(cfg: DlfoConfig, args: argparse.Namespace) -> int:
    setup_logging("collect")
    if args.paper:
        cfg = with_preset(cfg, "paper", only=["collect"])
    output = args.output or "out/collect.mcap"
    summary = collect(cfg, output)
    print(f"wrote {summary['steps']} steps of {summary['trajectories']} trajectories "
          f"({summary['messages']} messages) to {output}")
    return 0
