"""The simulated robot as a service: lockstep determinism, watchdog, refused commands,
experiment commands, and data collection over the bus."""

from __future__ import annotations

import queue
import subprocess
import time

import numpy as np
import pytest

from dlfo.apps.collect import collect
from dlfo.config import load_config
from dlfo.recording import mcaplog
from dlfo.runtime.bus import Bus
from dlfo.wire import messages as m
from dlfo.wire import topics
from tests.conftest import dlfo_argv, set_args, stop_process, wait_for

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]


def _start_sim(bus_sets, *extra):
    return subprocess.Popen(dlfo_argv("run", "sim_robot", *set_args(bus_sets), *extra),
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)


class Driver:
    """Sends one command per received state (how a controller drives the lockstep sim)."""

    def __init__(self, bus: Bus):
        self.states: queue.Queue = queue.Queue()
        self.clouds: list = []
        self.diags: list = []
        bus.subscribe(topics.STATE_TRUTH, self.states.put)
        bus.subscribe(topics.LIDAR_POINTS, self.clouds.append, newest_only=False)
        bus.subscribe(topics.DIAGNOSTICS, self.diags.append)
        self.cmd = bus.publisher(topics.CMD_WHEELS)
        self.sim = bus.publisher(topics.SIM_COMMAND)

    def first_state(self, timeout=20.0):
        return self.states.get(timeout=timeout)

    def drive(self, commands):
        out = []
        for u in commands:
            self.cmd.put(m.WheelCommand(left=float(u[0]), right=float(u[1])))
            out.append(self.states.get(timeout=10.0))
        return out


def _run_lockstep(bus_cfg, bus_sets, commands):
    proc = _start_sim(bus_sets, "--set", "sim.clock=lockstep", "--set", "seed=5")
    try:
        with Bus(bus_cfg.bus, "driver") as bus:
            d = Driver(bus)
            d.first_state()
            states = d.drive(commands)
            time.sleep(0.2)
            clouds = [c.points.copy() for c in d.clouds]
    finally:
        stop_process(proc)
    return states, clouds


def test_lockstep_is_deterministic_and_drives_like_a_diff_drive(bus_cfg, bus_sets):
    commands = [(2.0, 2.0)] * 20 + [(-1.5, 1.5)] * 10
    a_states, a_clouds = _run_lockstep(bus_cfg, bus_sets, commands)
    b_states, b_clouds = _run_lockstep(bus_cfg, bus_sets, commands)
    assert len(a_states) == len(commands)
    for x, y in zip(a_states, b_states, strict=False):
        assert np.array_equal(x.position, y.position) and np.array_equal(x.orientation, y.orientation)
        assert x.stamp_ns == y.stamp_ns  # lockstep stamps are simulation time
    assert len(a_clouds) == len(b_clouds) and all(
        np.array_equal(p, q) for p, q in zip(a_clouds, b_clouds, strict=False))
    # equal torques drove it forward, opposite torques turned it in place
    fwd = a_states[19]
    assert fwd.linear_velocity[0] > 0.3 and abs(fwd.linear_velocity[1]) < 0.01
    turn = a_states[-1]
    assert abs(turn.angular_velocity[2]) > 0.3
    assert a_states[-1].sim_time_s == pytest.approx(0.05 * len(commands), abs=1e-9)


def test_watchdog_and_refused_commands(bus_cfg, bus_sets):
    proc = _start_sim(bus_sets, "--set", "sim.watchdog_s=0.2")
    try:
        with Bus(bus_cfg.bus, "driver") as bus:
            d = Driver(bus)
            d.first_state()
            for _ in range(10):
                d.cmd.put(m.WheelCommand(left=3.0, right=3.0))
                time.sleep(0.05)
            while not d.states.empty():
                d.states.get_nowait()
            moving = d.states.get(timeout=5)
            d.cmd.put(m.WheelCommand(left=1e4, right=0.0))  # far beyond the limit: refused
            d.cmd.put(m.WheelCommand(mode="velocity", left=1.0, right=1.0))  # wrong mode: refused
            bus.session.put(d.cmd.key, b"\xff\xfe")  # garbage: refused by the codec
            wait_for(lambda: any(x.code == "watchdog" for x in d.diags), 5, what="watchdog diagnostic")
            time.sleep(1.5)
            while not d.states.empty():
                last = d.states.get_nowait()
            codes = {x.code for x in d.diags}
    finally:
        stop_process(proc)
    assert moving.linear_velocity[0] > 0.05
    assert {"command_out_of_range", "command_wrong_mode", "decode_error", "watchdog"} <= codes
    details = " ".join(x.detail for x in d.diags)
    assert "outside" in details and "velocity command" in details
    # with zero input after the watchdog the robot decelerated well below its speed
    assert abs(last.linear_velocity[0]) < 0.5 * moving.linear_velocity[0]
    assert proc.returncode == 0


def test_reset_and_world_switch(bus_cfg, bus_sets):
    proc = _start_sim(bus_sets, "--set", "sim.clock=lockstep")
    try:
        with Bus(bus_cfg.bus, "driver") as bus:
            d = Driver(bus)
            d.first_state()
            d.sim.put(m.SimCommand(action="reset", pose=(2.0, -1.0, 0.5)))
            st = d.states.get(timeout=10)
            assert st.position[:2] == pytest.approx([2.0, -1.0], abs=0.01)
            d.sim.put(m.SimCommand(action="set_world", world="warehouse", pose=(0.0, 0.0, 0.0)))
            st = d.states.get(timeout=10)
            assert st.position[:2] == pytest.approx([0.0, 0.0], abs=0.01)
            d.sim.put(m.SimCommand(action="set_world", world="no_such_world"))
            wait_for(lambda: any(x.code == "sim_command_failed" for x in d.diags), 5, what="refusal")
    finally:
        stop_process(proc)


def test_collect_records_what_the_learner_needs(tmp_path, bus_cfg, bus_sets):
    proc = _start_sim(bus_sets, "--set", "sim.clock=lockstep")
    out = tmp_path / "collect.mcap"
    try:
        with Bus(bus_cfg.bus, "probe", liveliness=False, status=False) as bus:
            got = []
            bus.subscribe(topics.STATE_TRUTH, got.append)
            wait_for(lambda: got, 20, what="sim up")
        cfg = load_config(None, bus_sets + ["collect.trajectories=2", "collect.steps=25"])
        summary = collect(cfg, out)
    finally:
        stop_process(proc)
    assert summary["steps"] == 50
    counts = {}
    events = []
    for s in mcaplog.iter_samples(out):
        topic = s.key.split("/", 2)[2]
        counts[topic] = counts.get(topic, 0) + 1
        if topic == "collect/events":
            from dlfo.wire import codec
            events.append(codec.decode(s.payload, m.TrajectoryEvent))
    assert counts["cmd/wheels"] >= 50 and counts["lidar/points"] >= 50 and counts["state/truth"] >= 50
    assert [(e.event, e.index) for e in events] == [("start", 0), ("end", 0), ("start", 1), ("end", 1)]
    assert events[0].initial_state is not None and np.linalg.norm(events[0].initial_state.linear_velocity) < 0.01


def test_lidar_switch_and_stage_times(bus_cfg, bus_sets):
    proc = _start_sim(bus_sets, "--set", "sim.clock=lockstep", "--set", "bus.status_period_s=0.2")
    statuses = []
    try:
        with Bus(bus_cfg.bus, "driver") as bus:
            d = Driver(bus)
            bus.subscribe(topics.status_topic("sim_robot"), statuses.append)
            d.first_state()
            d.drive([(1.0, 1.0)] * 5)
            wait_for(lambda: len(d.clouds) >= 5, 5, what="clouds while the LiDAR is on")
            d.sim.put(m.SimCommand(action="set_lidar", lidar=False))
            d.sim.put(m.SimCommand(action="reset", pose=(0.0, 0.0, 0.0)))
            d.states.get(timeout=10)  # the reset's state: both commands are applied
            time.sleep(0.2)
            n_off = len(d.clouds)
            d.drive([(1.0, 1.0)] * 10)
            time.sleep(0.3)
            assert len(d.clouds) == n_off  # no cloud cast or sent with the LiDAR off
            wait_for(lambda: statuses and statuses[-1].info.get("lidar") is False, 5, what="status lidar off")
            d.sim.put(m.SimCommand(action="set_lidar", lidar=True))
            d.drive([(1.0, 1.0)] * 5)
            wait_for(lambda: len(d.clouds) >= n_off + 4, 5, what="clouds once the LiDAR is back on")
            wait_for(lambda: statuses[-1].info.get("lidar") is True, 5, what="status lidar on")
            stage = statuses[-1].info["stage_s"]
    finally:
        stop_process(proc)
    assert set(stage) == {"physics", "lidar", "publish", "wait_command"}
    assert stage["physics"] > 0 and stage["lidar"] > 0 and stage["wait_command"] > 0


def _drain(states: queue.Queue) -> list:
    out = []
    while True:
        try:
            out.append(states.get(timeout=0.3))
        except queue.Empty:
            return out


def test_a_payload_change_while_driving_keeps_the_twist(bus_cfg, bus_sets):
    proc = _start_sim(bus_sets, "--set", "sim.clock=lockstep", "--set", "sim.world=empty")
    try:
        with Bus(bus_cfg.bus, "driver") as bus:
            d = Driver(bus)
            d.first_state()
            before = d.drive([(1.0, 1.0)] * 15)[-1]
            d.sim.put(m.SimCommand(action="set_payload", payload_mass_kg=8.0, payload_offset_m=(0.1, 0.0, 0.12)))
            changed = _drain(d.states)  # a lockstep sim publishes the state a command leaves at once
            after = d.drive([(1.0, 1.0)] * 10)
            d.sim.put(m.SimCommand(action="set_payload", payload_mass_kg=0.0))  # removed, likewise in motion
            removed = _drain(d.states) + d.drive([(1.0, 1.0)] * 5)
            codes = {x.code for x in d.diags}
    finally:
        stop_process(proc)
    assert "sim_command_failed" not in codes
    assert before.linear_velocity[0] > 0.3
    assert len(changed) == 1 and changed[0].sim_time_s == before.sim_time_s
    np.testing.assert_allclose(changed[0].linear_velocity, before.linear_velocity, atol=1e-9)
    v = [s.linear_velocity[0] for s in [before, *after]]
    assert min(v) > 0.9 * before.linear_velocity[0]  # no drop to zero: it drives on
    assert max(np.abs(np.diff(v))) < 0.05  # no jump at the change
    assert all(s.linear_velocity[0] > 0.9 * after[-1].linear_velocity[0] for s in removed)


def test_a_push_moves_the_robot_at_rest(bus_cfg, bus_sets):
    proc = _start_sim(bus_sets, "--set", "sim.clock=lockstep", "--set", "sim.world=empty")
    try:
        with Bus(bus_cfg.bus, "driver") as bus:
            d = Driver(bus)
            st = d.first_state()
            w, _, _, z = st.orientation
            yaw = 2.0 * np.arctan2(z, w)
            d.sim.put(m.SimCommand(action="push", push_force_n=(1.0, 0.0), push_duration_s=60.0))  # too long
            wait_for(lambda: any(x.code == "sim_command_failed" for x in d.diags), 5, what="refusal")
            _drain(d.states)
            rest = d.drive([(0.0, 0.0)] * 3)[-1]
            force = (100.0 * np.cos(yaw), 100.0 * np.sin(yaw))  # along the heading [N], world frame
            d.sim.put(m.SimCommand(action="push", push_force_n=force, push_duration_s=0.2))
            _drain(d.states)
            moved = d.drive([(0.0, 0.0)] * 8)
    finally:
        stop_process(proc)
    refusal = next(x for x in d.diags if x.code == "sim_command_failed")
    assert "push" in refusal.detail and "duration_s" in refusal.detail
    assert abs(rest.linear_velocity[0]) < 1e-3
    assert max(s.linear_velocity[0] for s in moved) > 0.5
    assert np.linalg.norm(moved[-1].position[:2] - rest.position[:2]) > 0.1
