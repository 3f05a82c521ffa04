"""The true port-Hamiltonian terms predict the simulator's planar response."""

from __future__ import annotations

import numpy as np
import pytest

from dlfo.physics.terms import HamiltonianModelLike
from dlfo.sim.params import InputParams, SimParams, loop_inertia, nominal_sim_params
from dlfo.sim.truth import TrueDiffDriveModel

from .conftest import make_robot

#: Torque profile [(tau_L, tau_R) N m, ticks]: an arc, a spin, then coasting.
PROFILE = [((1.0, 1.6), 30), ((-0.4, 0.4), 30), ((0.0, 0.0), 20)]
#: Euler steps per control period when integrating the reduced model.
SUBSTEPS = 50
PLANAR = [0, 5]  # v_x, omega_z


def predict(model: TrueDiffDriveModel, params: SimParams) -> np.ndarray:
    """(ticks, 2) v_x, omega_z from M zeta' = g (u - f sign(omega_wheel)) - D zeta, planar part.

    The wheels' dry friction f is not part of the linear terms; it is added here.
    """
    m2 = model.M[np.ix_(PLANAR, PLANAR)]
    d2 = model.D[np.ix_(PLANAR, PLANAR)]
    g2 = model.g[PLANAR]  # (2, 2)
    w = params.robot.wheels
    to_wheels = np.array([[1.0, -w.track_m / 2.0], [1.0, w.track_m / 2.0]]) / w.radius_m
    zeta, out, h = np.zeros(2), [], params.physics.control_period_s / SUBSTEPS
    for u, n in PROFILE:
        for _ in range(n):
            for _ in range(SUBSTEPS):
                tau = np.array(u) - w.frictionloss_nm * np.sign(to_wheels @ zeta)
                zeta = zeta + h * np.linalg.solve(m2, g2 @ tau - d2 @ zeta)
            out.append(zeta.copy())
    return np.array(out)


def simulate(params: SimParams) -> np.ndarray:
    robot = make_robot(params)
    rows = []
    for u, n in PROFILE:
        for _ in range(n):
            s = robot.step(np.array(u))
            rows.append((s.v[0], s.omega[2]))
    return np.array(rows)


@pytest.mark.parametrize("params", [nominal_sim_params(), SimParams()], ids=["nominal", "true"])
def test_true_terms_predict_torque_response(params: SimParams) -> None:
    model = TrueDiffDriveModel(params)
    assert isinstance(model, HamiltonianModelLike)
    sim, pred = simulate(params), predict(model, params)
    scale = np.abs(sim).max(axis=0)  # (2,)
    assert np.all(scale > 0.3)
    assert np.all(np.abs(sim - pred).max(axis=0) < 0.03 * scale)


def test_nominal_terms_mispredict_true_robot() -> None:
    """The default robot is not the nominal one: nominal terms are off by far more than 3 %."""
    sim = simulate(SimParams())
    pred = predict(TrueDiffDriveModel(nominal_sim_params()), nominal_sim_params())
    assert np.abs(sim - pred).max() > 0.3 * np.abs(sim).max()


def test_terms_are_valid() -> None:
    terms = TrueDiffDriveModel(SimParams()).terms(np.zeros(3), np.eye(3), np.zeros(6))
    np.testing.assert_allclose(terms.M, terms.M.T, atol=1e-12)
    assert np.linalg.eigvalsh(terms.M).min() > 0.0
    assert np.linalg.eigvalsh(terms.D).min() >= 0.0
    assert terms.M[0, 0] > 22.0 and terms.g.shape == (6, 2)


def test_velocity_mode_gain_has_paper_structure() -> None:
    params = SimParams(input=InputParams(mode="velocity"))
    g = TrueDiffDriveModel(params).g
    eta, alpha = loop_inertia(params), params.input.time_constant_s
    r, w = params.robot.wheels.radius_m, params.robot.wheels.track_m
    expected = np.zeros((6, 2))
    expected[0] = eta / (alpha * r)
    expected[5] = (-eta * w / (2 * alpha * r), eta * w / (2 * alpha * r))
    np.testing.assert_allclose(g, expected)
