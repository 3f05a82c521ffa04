"""The simulator service's experiment commands without a bus: a reset of the paused robot
is published even when a wheel command arrives with it; a payload change and a push act on
the driving robot; a bad command is a diagnostic."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from dlfo.config import load_config
from dlfo.wire import messages as m
from dlfo_services.sim_robot.main import SimService


class FakeBus:
    """What the simulator service needs of :class:`dlfo.runtime.bus.Bus`, recorded."""

    def __init__(self) -> None:
        self.info: dict = {}
        self.sent: list = []
        self.diags: list = []

    def publisher(self, topic, lossless=False):
        return SimpleNamespace(put=self.sent.append)

    def subscribe(self, topic, callback):
        return SimpleNamespace(undeclare=lambda: None)

    def diagnostic(self, code, detail, **kwargs):
        self.diags.append((code, detail))

    def count(self, *args, **kwargs):
        pass


def _states(bus: FakeBus) -> list[m.RobotState]:
    return [x for x in bus.sent if isinstance(x, m.RobotState)]


def test_a_reset_of_the_paused_robot_is_published_although_a_command_came_with_it():
    bus = FakeBus()
    svc = SimService(bus, load_config(None, ["sim.clock=lockstep", "sim.world=empty"]))
    try:
        svc.step(m.WheelCommand(left=1.0, right=1.0))
        svc.control.put(m.SimCommand(action="pause"))
        svc.control.put(m.SimCommand(action="reset", pose=(2.0, -1.0, 0.5)))
        before = len(_states(bus))
        svc.step(m.WheelCommand(left=1.0, right=1.0))  # the controller's last answer, late
        placed = _states(bus)[before:]
        assert len(placed) == 1
        assert np.allclose(placed[0].position[:2], [2.0, -1.0], atol=0.01)
        assert np.allclose(placed[0].linear_velocity, 0.0) and svc.paused
        svc.step(m.WheelCommand(left=1.0, right=1.0))  # paused: nothing moves, nothing is sent
        assert len(_states(bus)) == before + 1
    finally:
        svc.robot.close()


def test_lockstep_drops_a_second_answer_to_an_older_state():
    bus = FakeBus()
    svc = SimService(bus, load_config(None, ["sim.clock=lockstep", "sim.world=empty"]))
    try:
        svc.step(m.WheelCommand(left=0.0, right=0.0))
        s0 = _states(bus)[-1]
        assert s0.stamp_ns > 0
        svc.commands.put(m.WheelCommand(stamp_ns=s0.stamp_ns, left=1.0, right=1.0))
        svc.step(svc._take_command(0.01))
        s1 = _states(bus)[-1]
        assert s1.stamp_ns > s0.stamp_ns
        svc.commands.put(m.WheelCommand(stamp_ns=s0.stamp_ns, left=5.0, right=-5.0))  # late, for s0
        assert svc._take_command(0.01) is None
        fresh = m.WheelCommand(stamp_ns=s1.stamp_ns, left=1.0, right=1.0)
        svc.commands.put(fresh)
        assert svc._take_command(0.01) is fresh
        unstamped = m.WheelCommand(left=0.5, right=0.5)  # a driver that stamps nothing is not judged
        svc.commands.put(unstamped)
        assert svc._take_command(0.01) is unstamped
    finally:
        svc.robot.close()


def test_a_payload_change_while_driving_keeps_the_published_twist_and_changes_the_robot():
    bus = FakeBus()
    svc = SimService(bus, load_config(None, ["sim.clock=lockstep", "sim.world=empty"]))
    try:
        drive = m.WheelCommand(mode=svc.params.input.mode, left=1.0, right=1.0)
        for _ in range(10):
            svc.step(drive)
        before = _states(bus)[-1]
        mass0 = svc.robot.total_mass_kg
        svc.control.put(m.SimCommand(action="set_payload", payload_mass_kg=8.0, payload_offset_m=(0.1, 0.0, 0.12)))
        svc.step(drive)
        after = _states(bus)[-1]
        assert before.linear_velocity[0] > 0.2
        assert abs(after.linear_velocity[0] - before.linear_velocity[0]) < 0.05  # one step, no stop
        assert after.sim_time_s == before.sim_time_s + svc.dt
        assert svc.robot.total_mass_kg == mass0 + 8.0 and svc.params.robot.payload is not None
        svc.control.put(m.SimCommand(action="set_payload", payload_mass_kg=0.0))
        svc.step(drive)
        assert svc.robot.total_mass_kg == mass0 and svc.params.robot.payload is None
        assert _states(bus)[-1].linear_velocity[0] > 0.2
        assert not bus.diags
    finally:
        svc.robot.close()


def test_a_push_moves_the_robot_at_rest_and_a_bad_one_is_a_diagnostic():
    bus = FakeBus()
    svc = SimService(bus, load_config(None, ["sim.clock=lockstep", "sim.world=empty"]))
    try:
        svc.control.put(m.SimCommand(action="push", push_force_n=(0.0, 0.0), push_duration_s=9.0))
        svc.control.put(m.SimCommand(action="push", push_force_n=(100.0, 0.0), push_duration_s=0.0))
        svc.step(None)
        assert [c for c, _ in bus.diags] == ["sim_command_failed", "sim_command_failed"]
        assert all("push" in d and "duration_s" in d for _, d in bus.diags)
        assert svc.robot.push_remaining_s == 0.0
        x0 = _states(bus)[-1].position.copy()
        yaw = float(svc.state.yaw)
        force = 100.0 * np.array([np.cos(yaw), np.sin(yaw)])  # along the robot's heading
        svc.control.put(m.SimCommand(action="push", push_force_n=tuple(force), push_duration_s=0.2))
        for _ in range(6):
            svc.step(None)
        moved = _states(bus)[-1]
        assert np.linalg.norm(moved.position[:2] - x0[:2]) > 0.05 and moved.linear_velocity[0] > 0.2
        assert svc.robot.push_remaining_s == 0.0
    finally:
        svc.robot.close()
