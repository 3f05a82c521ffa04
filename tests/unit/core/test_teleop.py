"""The teleop command law: keys move the set-point within limits; no odometry, no motion."""

import numpy as np
import pytest

from dlfo.apps.teleop import TeleopCore


def test_keys_move_and_clip_the_setpoint():
    core = TeleopCore(max_speed_mps=0.25)
    for _ in range(5):
        core.key("w")
    assert core.v == pytest.approx(0.25)
    core.key("a")
    assert core.omega > 0
    core.key(" ")
    assert (core.v, core.omega) == (0.0, 0.0)
    assert core.key("q") is False


def test_command_drives_wheels_toward_the_setpoint_and_stops_without_odometry():
    core = TeleopCore(max_speed_mps=1.0, mode="velocity", limit=20.0)
    core.set(0.5, 0.0)
    u = core.command(np.zeros(2))
    assert u[0] == pytest.approx(0.5 / 0.098) and u[1] == pytest.approx(u[0])
    core.set(0.0, 1.0)
    u = core.command(np.zeros(2))
    assert u[0] < 0 < u[1]
    assert np.array_equal(core.command(None), np.zeros(2))
