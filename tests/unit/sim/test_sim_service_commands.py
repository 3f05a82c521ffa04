"""The simulator service's experiment commands without a bus: a reset of the paused robot
is published even when a wheel command arrives with it."""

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

    def publisher(self, topic, lossless=False):
        return SimpleNamespace(put=self.sent.append)

    def subscribe(self, topic, callback):
        return SimpleNamespace(undeclare=lambda: None)

    def diagnostic(self, *args, **kwargs):
        pass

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
