"""Robot dynamics: nonholonomic rolling, dissipation, symmetry, velocity loop, command checks."""

from __future__ import annotations

import numpy as np
import pytest

from dlfo.physics.params import DiffDriveGeometry
from dlfo.sim.errors import InvalidCommandError, InvalidPoseError, SimDivergedError
from dlfo.sim.params import InputParams, SimParams, mass_properties, nominal_sim_params
from dlfo.sim.robot import SimRobot

from .conftest import make_robot

#: Lateral creep allowed at the axle centre [m/s] (nonholonomic constraint, soft contacts).
MAX_LATERAL_SLIP = 0.01
#: Torque profile [(tau_L, tau_R) N m, ticks]: straight, arcs, spin, reverse, release.
DRIVE_PROFILE = [
    ((2.5, 2.5), 40),
    ((2.0, 2.6), 40),
    ((-0.3, 0.3), 30),
    ((-2.5, -2.5), 40),
    ((2.5, 1.9), 40),
    ((0.0, 0.0), 40),
]


def drive(robot: SimRobot, profile: list[tuple[tuple[float, float], int]]) -> np.ndarray:
    """Apply the profile; rows (v_x, v_y, omega_z, omega_L, omega_R) per tick."""
    rows = []
    for u, n in profile:
        for _ in range(n):
            s = robot.step(np.array(u))
            rows.append((s.v[0], s.v[1], s.omega[2], s.wheel_speeds[0], s.wheel_speeds[1]))
    return np.array(rows)


def test_lateral_slip_small_while_driving_and_turning(robot: SimRobot) -> None:
    rows = drive(robot, DRIVE_PROFILE)
    assert np.abs(rows[:, 0]).max() > 0.8  # really drove at about 0.9 m/s
    assert np.abs(rows[:, 2]).max() > 0.5  # and turned
    assert np.abs(rows[:, 1]).max() < MAX_LATERAL_SLIP


def test_twist_matches_wheel_odometry_when_steady(robot: SimRobot) -> None:
    rows = drive(robot, [((2.0, 2.6), 60)])
    v_odo, w_odo = DiffDriveGeometry().wheel_to_body(rows[-1, 3], rows[-1, 4])
    assert rows[-1, 0] == pytest.approx(v_odo, abs=0.01)
    assert rows[-1, 2] == pytest.approx(w_odo, abs=0.02)


def test_body_twist_is_body_frame(robot: SimRobot) -> None:
    robot.reset(0.0, 0.0, 1.1)
    s = None
    for _ in range(20):
        s = robot.step(np.array([2.0, 2.4]))
    d = robot.data
    np.testing.assert_allclose(s.v, s.R.T @ d.qvel[0:3], atol=1e-9)
    np.testing.assert_allclose(s.omega, d.qvel[3:6], atol=1e-9)
    assert np.linalg.det(s.R) == pytest.approx(1.0)
    assert s.p[2] == pytest.approx(robot.params.robot.wheels.radius_m, abs=1e-3)


def test_decelerates_with_zero_input(robot: SimRobot) -> None:
    drive(robot, [((2.5, 2.5), 40)])
    speeds = drive(robot, [((0.0, 0.0), 40)])[:, 0]
    assert speeds[0] > 0.5
    assert np.all(np.diff(speeds) <= 1e-6)
    assert speeds[-1] < 0.1 * speeds[0]


def test_equal_inputs_drive_straight(robot: SimRobot) -> None:
    yaw0 = 0.7
    start = robot.reset(1.0, -2.0, yaw0)
    end = None
    for _ in range(60):
        end = robot.step(np.array([2.0, 2.0]))
    delta = end.p[:2] - start.p[:2]
    assert np.linalg.norm(delta) > 1.5
    assert abs(end.yaw - yaw0) < 1e-3
    assert abs(np.arctan2(delta[1], delta[0]) - yaw0) < 1e-3


def test_opposite_inputs_turn_in_place(robot: SimRobot) -> None:
    start = robot.reset(0.0, 0.0, 0.0)
    yaw_total, prev, end = 0.0, 0.0, None
    for _ in range(60):
        end = robot.step(np.array([-0.5, 0.5]))
        yaw_total += np.angle(np.exp(1j * (end.yaw - prev)))
        prev = end.yaw
    assert yaw_total > 1.0
    assert np.linalg.norm(end.p[:2] - start.p[:2]) < 0.01


def test_velocity_mode_time_constant() -> None:
    params = SimParams(input=InputParams(mode="velocity"))
    robot = make_robot(params)
    target, alpha = 8.0, params.input.time_constant_s
    times, speeds = [], []
    for _ in range(12):  # 0.6 s, about 4 time constants
        s = robot.step(np.full(2, target) - robot.state().wheel_speeds)
        times.append(s.t)
        speeds.append(s.wheel_speeds.mean())
    slope = np.polyfit(np.array(times), np.log(1.0 - np.array(speeds) / target), 1)[0]
    assert -1.0 / slope == pytest.approx(alpha, rel=0.10)
    # The latched set-point is reached at steady state.
    for _ in range(30):
        s = robot.step(np.full(2, target) - robot.state().wheel_speeds)
    assert s.wheel_speeds == pytest.approx([target, target], rel=0.01)


def test_velocity_mode_u_is_speed_increment() -> None:
    robot = make_robot(SimParams(input=InputParams(mode="velocity")))
    s = robot.step(np.array([3.0, -3.0]))
    np.testing.assert_allclose(s.u_applied, [3.0, -3.0])
    assert s.wheel_speeds[0] > 0.5 and s.wheel_speeds[1] < -0.5


@pytest.mark.parametrize("bad", [[np.nan, 0.0], [0.0, np.inf], [1.0, -np.inf]])
def test_non_finite_command_raises(robot: SimRobot, bad: list[float]) -> None:
    before = robot.state()
    with pytest.raises(InvalidCommandError, match="finite"):
        robot.step(np.array(bad))
    assert robot.time == before.t  # nothing advanced


@pytest.mark.parametrize("bad", [[1.0], [1.0, 2.0, 3.0], [[1.0, 2.0]]])
def test_wrong_shape_raises(robot: SimRobot, bad: list) -> None:
    with pytest.raises(InvalidCommandError, match="shape"):
        robot.step(np.array(bad))


def test_torque_saturation(robot: SimRobot) -> None:
    lim = robot.params.input.torque_limit_nm
    s = robot.step(np.array([1e3, -1e3]))
    np.testing.assert_allclose(s.u_applied, [lim, -lim])
    np.testing.assert_allclose(s.wheel_torques, [lim, -lim])


def test_velocity_saturation() -> None:
    inp = InputParams(
        mode="velocity", delta_omega_limit=5.0, wheel_speed_limit=4.0, torque_limit_nm=3.0
    )
    robot = make_robot(SimParams(input=inp))
    s = robot.step(np.array([100.0, -2.0]))
    np.testing.assert_allclose(s.u_applied, [4.0, -2.0])  # |omega*| <= 4 rad/s
    assert np.all(np.abs(s.wheel_torques) <= 3.0 + 1e-9)


def test_control_period_and_clock(robot: SimRobot) -> None:
    s = robot.step(np.zeros(2))
    assert s.t == pytest.approx(0.05)
    s = robot.reset(0.5, 0.5, 0.0)
    assert s.t == 0.0
    np.testing.assert_allclose(s.v, 0.0, atol=1e-12)


def test_deterministic_states() -> None:
    runs = []
    for _ in range(2):
        r = make_robot(seed=3)
        r.reset(0.3, -0.2, 0.4)
        runs.append(np.array([r.step(np.array([2.0, 1.5])).twist for _ in range(30)]))
    np.testing.assert_array_equal(runs[0], runs[1])


def test_reset_rejects_bad_poses() -> None:
    r = make_robot(world="room")
    with pytest.raises(InvalidPoseError):
        r.reset(np.nan, 0.0, 0.0)
    with pytest.raises(InvalidPoseError):
        r.reset(12.0, 0.0, 0.0)
    ob = r.world.obstacles[0]
    with pytest.raises(InvalidPoseError):
        r.reset(ob.x, ob.y, 0.0)


def test_set_world_switches_and_resets(robot: SimRobot) -> None:
    robot.step(np.array([2.0, 2.0]))
    s = robot.set_world("wall_test")
    assert robot.world.name == "wall_test"
    assert s.t == 0.0 and np.allclose(s.p[:2], 0.0)
    assert robot.step(np.array([1.0, 1.0])).v[0] > 0.0


@pytest.mark.parametrize("params", [SimParams(), nominal_sim_params()], ids=["true", "nominal"])
def test_straight_response_matches_first_order_wheel_model(params: SimParams) -> None:
    """Equal torques: (m r^2 + 2 J_w) d omega/dt = 2 (tau - f) - 2 b omega, a first-order lag."""
    robot = make_robot(params)
    w = params.robot.wheels
    mass = mass_properties(params)[0]
    tau = 1.5
    time_const = (mass * w.radius_m**2 + 2.0 * w.axial_inertia()) / (2.0 * w.damping)
    omega_ss = (tau - w.frictionloss_nm) / w.damping
    for _ in range(30):
        s = robot.step(np.array([tau, tau]))
        expected = omega_ss * (1.0 - np.exp(-s.t / time_const))
        assert s.wheel_speeds.mean() == pytest.approx(expected, rel=0.03)
        assert s.v[0] == pytest.approx(w.radius_m * s.wheel_speeds.mean(), rel=0.01)


def test_true_and_nominal_robots_respond_differently() -> None:
    speeds = []
    for params in (SimParams(), nominal_sim_params()):
        robot = make_robot(params)
        for _ in range(20):
            s = robot.step(np.array([1.5, 1.5]))
        speeds.append(s.v[0])
    assert speeds[1] > 1.3 * speeds[0]


def test_reset_restores_determinism(robot: SimRobot) -> None:
    runs = []
    for _ in range(2):
        robot.reset(0.2, 0.1, -0.3, seed=9)
        states = [robot.step(np.array([2.0, 1.0])).twist for _ in range(15)]
        runs.append((np.array(states), robot.scan().points))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])


def test_divergence_raises(robot: SimRobot) -> None:
    robot.step(np.array([1.0, 1.0]))
    robot.data.qvel[0] = np.nan  # corrupt the state as an unstable integration would
    with pytest.raises(SimDivergedError, match="diverged"):
        robot.step(np.zeros(2))
    assert np.isfinite(robot.reset().p).all()


def test_params_record_loaded_world(robot: SimRobot) -> None:
    assert robot.params.world.name == "empty"
    robot.set_world("room", seed=4)
    assert (robot.params.world.name, robot.params.world.seed) == ("room", 4)
    assert robot.world.seed == 4
