"""The stand-in J100's experiment commands: a payload change keeps the robot driving, a
push moves it, and a command the simulator refuses is skipped, not fatal."""

from __future__ import annotations

import queue

import numpy as np

from dlfo.sim import SimRobot
from dlfo.sim.params import LidarParams, SimParams
from dlfo.wire import messages as m
from dlfo_services.ros2_bridge.standin import StandinJackal


def _jackal() -> StandinJackal:
    jackal = object.__new__(StandinJackal)  # the command handling alone, without a ROS 2 node
    jackal.params = SimParams(lidar=LidarParams(n_threads=1))
    jackal.robot = SimRobot(jackal.params, world="empty")
    jackal.state = jackal.robot.reset(0.0, 0.0, 0.0)
    jackal.control = queue.Queue()
    jackal.setpoint, jackal.clock_s, jackal.dt, jackal.paused = np.zeros(2), 0.0, 0.05, False
    return jackal


def test_standin_payload_push_and_refused_commands():
    j = _jackal()
    try:
        for _ in range(10):
            j.state = j.robot.step(np.array([1.0, 1.0]))
        v = j.state.v[0]
        j.control.put(m.SimCommand(action="push", push_force_n=(10.0, 0.0), push_duration_s=50.0))  # refused
        j.control.put(m.SimCommand(action="set_payload", payload_mass_kg=-2.0))  # refused
        j.control.put(m.SimCommand(action="set_payload", payload_mass_kg=8.0))
        j.control.put(m.SimCommand(action="push", push_force_n=(100.0, 0.0), push_duration_s=0.1))
        assert j._apply_control() is False
        assert j.params.robot.payload is not None and j.params.robot.payload.mass_kg == 8.0
        assert j.state.v[0] == v and j.robot.push_remaining_s > 0.0
        j.state = j.robot.step(np.zeros(2))
        assert j.state.v[0] > v  # pushed forward
    finally:
        j.robot.close()
