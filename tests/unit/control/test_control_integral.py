"""Integral action at pose goals: exact accumulation, its gates and clamp, and the stalled
robot it is for (MuJoCo wheels with dry friction)."""

import math

import numpy as np
import pytest

from dlfo.control.ida_pbc import IdaPbcController, IdaPbcParams
from dlfo.control.models import heavy_jackal_model, nominal_control_model
from dlfo.control.references import CircleReference, PoseGoal
from dlfo.control.so3 import rot_z

NOM = nominal_control_model()
GOAL = PoseGoal()
DT = 0.05


def _at_rest(x, y, yaw):
    return np.array([x, y, 0.0]), rot_z(yaw), np.zeros(6)


def _forward_force_demand(ctrl, p, R):
    """f_e = -e_x: the body forward force the parking potential asks for, and g."""
    terms = NOM.terms(p, R, np.zeros(6))
    gains = ctrl.gains_for(terms, "parking")
    ref = GOAL.sample(0.0)
    pot = ctrl.shaped_potential("parking", p - ref.p, ref.R.T @ R, ref.R, gains)
    return -float((R.T @ pot.dV_dpe)[0]), terms.g


def test_integral_accumulates_the_forward_force_demand_exactly():
    p, R, z = _at_rest(0.06, 0.01, 0.05)
    k_i = 0.3
    ctrl = IdaPbcController(NOM, IdaPbcParams(integral_gain_per_s=k_i, integral_yaw_gain_per_s2=0.0))
    plain = IdaPbcController(NOM, IdaPbcParams(integral_gain_per_s=0.0, integral_yaw_gain_per_s2=0.0))
    f_e, g = _forward_force_demand(ctrl, p, R)
    assert abs(f_e) > 1e-2
    g_pinv = np.linalg.solve(g.T @ g, g.T)
    for n in range(6):
        diff = ctrl.compute(n * DT, p, R, z, GOAL).u - plain.compute(n * DT, p, R, z, GOAL).u
        # b gains (f_I, 0, ..., 0) with f_I = n dt k_I f_e (the first call starts the clock)
        np.testing.assert_allclose(diff, g_pinv[:, 0] * n * DT * k_i * f_e, rtol=1e-9, atol=1e-12)
    assert diff[0] == pytest.approx(diff[1])  # a pure force: equal torque on both wheels


def test_heading_integral_accumulates_the_yaw_error_exactly():
    yaw = 0.05
    p, R, z = _at_rest(0.06, 0.01, yaw)
    k_y = 0.25
    ctrl = IdaPbcController(NOM, IdaPbcParams(integral_gain_per_s=0.0, integral_yaw_gain_per_s2=k_y))
    plain = IdaPbcController(NOM, IdaPbcParams(integral_gain_per_s=0.0, integral_yaw_gain_per_s2=0.0))
    terms = NOM.terms(p, R, z)
    g_pinv = np.linalg.solve(terms.g.T @ terms.g, terms.g.T)
    for n in range(6):
        diff = ctrl.compute(n * DT, p, R, z, GOAL).u - plain.compute(n * DT, p, R, z, GOAL).u
        # b gains (0, ..., tau_I) with tau_I = -n dt k_psi M_wz psi_e
        np.testing.assert_allclose(diff, g_pinv[:, 5] * (-n * DT * k_y * terms.M[5, 5] * yaw), rtol=1e-9, atol=1e-12)
    assert diff[0] == pytest.approx(-diff[1])  # a pure torque: opposite wheels
    turning = z.copy()
    turning[5] = 0.05  # faster than the stall rate: the heading integral holds
    held = ctrl.compute(6 * DT, p, R, turning, GOAL).u - plain.compute(6 * DT, p, R, turning, GOAL).u
    ctrl.compute(7 * DT, p, R, turning, GOAL)
    again = ctrl.compute(8 * DT, p, R, turning, GOAL).u - plain.compute(8 * DT, p, R, turning, GOAL).u
    np.testing.assert_allclose(again, held, rtol=1e-9, atol=1e-12)


def test_integral_is_clamped_reset_and_gated():
    p, R, z = _at_rest(0.06, 0.0, 0.0)
    params = IdaPbcParams(integral_gain_per_s=5.0, integral_limit_fraction=0.001)
    ctrl = IdaPbcController(NOM, params)
    plain = IdaPbcController(NOM, IdaPbcParams(integral_gain_per_s=0.0))
    g = NOM.g
    lim = params.integral_limit_fraction * params.input_limit * np.abs(g[0]).sum()
    for n in range(200):
        ctrl.compute(n * DT, p, R, z, GOAL)
    diff = ctrl.compute(200 * DT, p, R, z, GOAL).u - plain.compute(0.0, p, R, z, GOAL).u
    assert abs(float((g @ diff)[0])) == pytest.approx(lim)      # anti-windup clamp on the force
    # Outside the radius the integrator resets; moving faster than the stall speed holds it.
    far = _at_rest(1.0, 0.0, 0.0)
    np.testing.assert_allclose(ctrl.compute(201 * DT, *far, GOAL).u, plain.compute(0.0, *far, GOAL).u)
    moving = z.copy()
    moving[0] = 0.05
    for n in range(202, 210):
        u = ctrl.compute(n * DT, p, R, moving, GOAL).u
    np.testing.assert_allclose(u, plain.compute(0.0, p, R, moving, GOAL).u)
    ctrl.compute(300 * DT, p, R, z, GOAL)
    ctrl.reset()
    np.testing.assert_allclose(ctrl.compute(301 * DT, p, R, z, GOAL).u, plain.compute(0.0, p, R, z, GOAL).u)


def test_no_integral_for_the_printed_law_or_trajectories():
    p, R, z = _at_rest(0.06, 0.0, 0.0)
    paper = IdaPbcController(NOM, IdaPbcParams(variant="paper"))
    u0 = paper.compute(0.0, p, R, z, GOAL).u
    np.testing.assert_allclose(paper.compute(5.0, p, R, z, GOAL).u, u0)
    circle = CircleReference()
    s = circle.sample(0.0)
    ctrl = IdaPbcController(NOM)
    u_first = ctrl.compute(0.0, s.p + [0.05, 0, 0], s.R, np.zeros(6), circle).u
    ctrl.reset()
    ctrl.compute(-1.0, s.p, s.R, np.zeros(6), circle)
    np.testing.assert_allclose(ctrl.compute(0.0, s.p + [0.05, 0, 0], s.R, np.zeros(6), circle).u, u_first)


def _settle_in_mujoco(params: list[IdaPbcParams], seconds: float = 30.0) -> list[tuple[float, float]]:
    """(final distance [m], |final yaw| [deg]) of the simulated Jackal (22 kg, 0.02 N m dry
    friction per wheel) driven to the origin from (6 m, 0, 90 deg) under its exact viscous
    model, once per parameter set."""
    from dlfo.sim.params import SimParams
    from dlfo.sim.robot import SimRobot

    prm = SimParams()
    prm = prm.model_copy(update={"lidar": prm.lidar.model_copy(update={"n_threads": 1})})
    assert prm.input.mode == "torque" and prm.robot.wheels.frictionloss_nm > 0
    robot = SimRobot(prm, world="empty", seed=0)
    dt = prm.physics.control_period_s
    final = []
    try:
        for p in params:
            st = robot.reset(6.0, 0.0, math.radians(90.0))
            ctrl = IdaPbcController(heavy_jackal_model(), p)
            for _ in range(int(seconds / dt)):
                st = robot.step(ctrl.compute(st.t, st.p, st.R, st.twist, GOAL).u)
            final.append((float(np.hypot(*st.p[:2])), abs(math.degrees(st.yaw))))
    finally:
        robot.close()
    return final


@pytest.mark.timeout(60)
def test_integral_overcomes_wheel_dry_friction_in_mujoco():
    """Without any integral action the robot stalls 2.4 cm short; with it, < 1 cm."""
    none, full = _settle_in_mujoco([IdaPbcParams(integral_gain_per_s=0.0, integral_yaw_gain_per_s2=0.0),
                                    IdaPbcParams()])
    assert none[0] > 0.02, (none, full)
    assert full[0] < 0.01 and full[1] < 3.0, (none, full)


@pytest.mark.timeout(60)
def test_heading_integral_removes_the_friction_held_yaw_in_mujoco():
    """From the demo's hardest start the exact model stalls 1.8 deg off the goal heading
    without the heading integral, and ends within 1 deg with it."""
    without, with_ = _settle_in_mujoco([IdaPbcParams(integral_yaw_gain_per_s2=0.0), IdaPbcParams()])
    assert without[1] > 1.5, (without, with_)
    assert with_[1] < 1.0 and with_[0] < 0.01, (without, with_)
