"""A push: an external world-frame force on the chassis for a while, then none."""

import mujoco
import numpy as np
import pytest

from dlfo.sim import InvalidCommandError, SimParams
from tests.unit.sim.conftest import make_robot


def _momentum(robot) -> np.ndarray:
    """Linear momentum of the whole robot, world frame [kg m/s]."""
    mujoco.mj_subtreeVel(robot.model, robot.data)
    return robot.total_mass_kg * robot.data.subtree_linvel[robot._body].copy()


def _lossless_wheels() -> SimParams:
    p = SimParams()
    wheels = p.robot.wheels.model_copy(update={"damping": 0.0, "frictionloss_nm": 0.0})
    return p.model_copy(update={"robot": p.robot.model_copy(update={"wheels": wheels})})


@pytest.mark.parametrize("lossless", [False, True])
def test_a_push_changes_the_momentum_by_the_impulse_and_then_stops(lossless):
    force, duration = 200.0, 0.1  # [N], [s]: an impulse of 20 N s along world x
    params = _lossless_wheels() if lossless else SimParams()
    robot = make_robot(params)
    try:
        robot.reset(0.0, 0.0, 0.0)
        p0 = _momentum(robot)
        robot.push((force, 0.0), duration)
        for _ in range(2):  # 0.1 s of 0.05 s control periods
            st = robot.step(np.zeros(2))
        dp = _momentum(robot) - p0
        impulse = force * duration
        # wheel damping, dry friction and spinning up the wheels only take momentum away
        assert 0.7 * impulse < dp[0] < impulse and abs(dp[1]) < 0.01 * impulse
        if lossless:  # only the wheels' spin-up: M v = J_eff v with J_eff = M + 2 J / r^2
            w = params.robot.wheels
            mass = robot.total_mass_kg
            expected = impulse * mass / (mass + 2.0 * w.axial_inertia() / w.radius_m**2)
            assert dp[0] == pytest.approx(expected, rel=0.01)
        assert robot.push_remaining_s == 0.0 and np.array_equal(robot.external_force_n, np.zeros(3))
        assert st.v[0] > 0.5
        v_end = st.v[0]
        for _ in range(4):
            st = robot.step(np.zeros(2))
        assert np.all(robot.data.xfrc_applied == 0.0)
        assert st.v[0] <= v_end + 1e-9  # coasting: nothing pushes any more
    finally:
        robot.close()


def test_a_push_is_world_frame_and_ends_inside_a_control_period():
    robot = make_robot()
    try:
        robot.reset(0.0, 0.0, np.pi / 2)  # facing world +y
        robot.push((0.0, 80.0), 0.07)  # 35 physics steps of 2 ms: ends in the second period
        st = robot.step(np.zeros(2))
        assert robot.push_remaining_s == pytest.approx(0.02)
        np.testing.assert_array_equal(robot.external_force_n, [0.0, 80.0, 0.0])
        st = robot.step(np.zeros(2))
        assert robot.push_remaining_s == 0.0 and np.all(robot.data.xfrc_applied == 0.0)
        assert st.v[0] > 0.1  # world +y is the body's forward
    finally:
        robot.close()


def test_a_reset_cancels_a_push():
    robot = make_robot()
    try:
        robot.reset(0.0, 0.0, 0.0)
        robot.push((50.0, 0.0), 1.0)
        robot.step(np.zeros(2))
        robot.reset(0.0, 0.0, 0.0)
        assert robot.push_remaining_s == 0.0 and np.all(robot.data.xfrc_applied == 0.0)
        st = robot.step(np.zeros(2))
        assert abs(st.v[0]) < 1e-3
    finally:
        robot.close()


@pytest.mark.parametrize(
    ("force", "duration", "problem"),
    [
        ((np.nan, 0.0), 1.0, "finite"),
        ((10.0, 0.0), 0.0, "duration_s"),
        ((10.0, 0.0), 5.5, "duration_s"),
        ((10.0, 0.0), np.inf, "duration_s"),
        ((2000.0, 0.0), 1.0, "exceeds"),
        ((1.0, 2.0, 3.0), 1.0, "shape"),
    ],
)
def test_an_invalid_push_is_refused_naming_the_problem(force, duration, problem):
    robot = make_robot()
    try:
        with pytest.raises(InvalidCommandError, match=problem):
            robot.push(force, duration)
        assert robot.push_remaining_s == 0.0
    finally:
        robot.close()
