"""The controller's fast path (plain floats, dlfo.control.scalar) against the numpy law.

Two controllers run in lockstep on the same states, one with ``compute`` (fast) and one
with ``compute_reference``: every field of every ControlResult must agree to rounding,
through the rate limiter and the integral action, for the nominal and learned models and
the law's variants. The scalar SO(3) maps and potentials are compared with their numpy
twins directly, including the branches (small angle, near pi, at the goal, tilted goals).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dlfo.control import potentials as npot
from dlfo.control import scalar as sc
from dlfo.control.bench import TorchMlpModel
from dlfo.control.errors import ControlInputError
from dlfo.control.ida_pbc import IdaPbcController
from dlfo.control.models import ConstantModel, nominal_control_model
from dlfo.control.params import PAPER_SIM_GAINS, IdaPbcParams
from dlfo.control.references import CircleReference, LemniscateReference, PoseGoal
from dlfo.geometry import rot_z, so3_exp, so3_log
from dlfo.model.adapter import HamiltonianAdapter
from dlfo.model.hamiltonian import ModelOptions, PortHamiltonianSE3
from dlfo.physics.nominal import make_nominal

TOL = 1e-11
FIELDS = ("u", "u_unsat", "wrench", "matching_residual")
SCALARS = ("position_error_m", "yaw_error_rad", "matching_residual_norm", "V_d", "H_d")


def _t(A: np.ndarray) -> list[float]:
    return np.asarray(A, float).reshape(-1).tolist()


def _rotations(rng: np.random.Generator, n: int) -> list[np.ndarray]:
    out = [so3_exp(rng.normal(size=3)) for _ in range(n)]
    out += [so3_exp(1e-6 * rng.normal(size=3)), np.eye(3), rot_z(math.pi), rot_z(-math.pi),
            so3_exp(np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8]) * (math.pi - 1e-5)),
            so3_exp(np.array([0.0, 1.0, 0.0]) * (math.pi - 2e-3))]
    return out


def test_scalar_so3_maps_equal_numpy() -> None:
    rng = np.random.default_rng(0)
    for R in _rotations(rng, 50):
        np.testing.assert_allclose(sc.so3_log(_t(R)), so3_log(R), rtol=1e-12, atol=1e-14)
    for w in [*rng.normal(size=(30, 3)), 1e-6 * rng.normal(size=3), np.zeros(3)]:
        np.testing.assert_allclose(np.reshape(sc.so3_exp(tuple(w)), (3, 3)), so3_exp(w),
                                   rtol=1e-13, atol=1e-15)


def test_scalar_matrix_helpers_equal_numpy() -> None:
    rng = np.random.default_rng(1)
    A, B = rng.normal(size=(3, 3)), rng.normal(size=(3, 3))
    x = rng.normal(size=3)
    a, b = _t(A), _t(B)
    np.testing.assert_allclose(np.reshape(sc.mm(a, b), (3, 3)), A @ B, rtol=1e-14)
    np.testing.assert_allclose(np.reshape(sc.tmm(a, b), (3, 3)), A.T @ B, rtol=1e-14)
    np.testing.assert_allclose(np.reshape(sc.mmt(a, b), (3, 3)), A @ B.T, rtol=1e-14)
    np.testing.assert_allclose(sc.mv(a, tuple(x)), A @ x, rtol=1e-14)
    np.testing.assert_allclose(sc.tmv(a, tuple(x)), A.T @ x, rtol=1e-14)
    np.testing.assert_allclose(sc.tr(a, b), np.trace(A @ B), rtol=1e-14)
    np.testing.assert_allclose(sc.body_torque(a, b), npot.body_torque(A, B), rtol=1e-13)


def _goals() -> list[np.ndarray]:
    tilted = so3_exp(np.array([0.2, -0.1, 0.0])) @ rot_z(0.7)
    return [rot_z(0.3), rot_z(-2.5), rot_z(math.pi), np.eye(3), rot_z(math.pi / 2), tilted]


@pytest.mark.parametrize("fade,printed", [(0.3, False), (None, False), (None, True), (0.3, True)])
def test_scalar_parking_potential_equals_numpy(fade: float | None, printed: bool) -> None:
    rng = np.random.default_rng(2)
    for R_star in _goals():
        pes = [np.array([*rng.uniform(-2, 2, 2), rng.normal() * 0.01]) for _ in range(25)]
        pes += [np.zeros(3), np.array([1e-12, 0.0, 0.0]), np.array([0.1, 0.0, 0.0]),
                np.array([0.0, -0.2, 0.0]), 0.05 * R_star[:, 0], -0.5 * R_star[:, 1]]
        for k, p_e in enumerate(pes):
            R = R_star @ so3_exp(rng.normal(size=3) * (0.05 if k % 2 else 1.0))
            R_e = R_star.T @ R
            ref = npot.parking_potential(p_e, R_e, R_star, 10.2, 12.0, 3.0, fade_radius_m=fade,
                                         printed_gradient=printed)
            V, dV, G = sc.parking_potential(tuple(p_e), _t(R), _t(R_star), 10.2, 12.0, 3.0,
                                            fade_radius_m=fade, printed_gradient=printed)
            assert V == pytest.approx(ref.V, rel=1e-12, abs=1e-12)
            np.testing.assert_allclose(dV, ref.dV_dpe, rtol=1e-10, atol=1e-9)
            np.testing.assert_allclose(np.reshape(G, (3, 3)), ref.dV_dRe, rtol=1e-11, atol=1e-11)


def test_scalar_selectors_planar_and_general_equal_numpy() -> None:
    rng = np.random.default_rng(3)
    for R_star in _goals():
        for p_e in [rng.uniform(-2, 2, 3) for _ in range(40)] + [np.zeros(3)]:
            ref = npot.parking_selectors(p_e, R_star)
            R_pe, R_D1, R_D2, rho = sc.parking_selectors(p_e[0], p_e[1], _t(R_star))
            assert rho == pytest.approx(ref.rho, rel=1e-15)
            for a, b in ((R_pe, ref.R_pe), (R_D1, ref.R_D1), (R_D2, ref.R_D2)):
                np.testing.assert_allclose(np.reshape(a, (3, 3)), b, atol=1e-14)


def test_scalar_tracking_potential_equals_numpy() -> None:
    rng = np.random.default_rng(4)
    for R_star in _goals():
        for _ in range(25):
            p_e = rng.normal(size=3)
            R_e = so3_exp(rng.normal(size=3))
            ref = npot.tracking_potential(p_e, R_e, R_star, 39.0, 6.4, 2.0)
            V, dV, G = sc.tracking_potential(tuple(p_e), _t(R_e), _t(R_star), 39.0, 6.4, 2.0)
            assert V == pytest.approx(ref.V, rel=1e-13)
            np.testing.assert_allclose(dV, ref.dV_dpe, rtol=1e-12, atol=1e-13)
            np.testing.assert_allclose(np.reshape(G, (3, 3)), ref.dV_dRe, rtol=1e-13, atol=1e-15)


# -- the controller, fast against the reference, in lockstep --------------------------------
def _learned(options: ModelOptions, seed: int) -> HamiltonianAdapter:
    model = PortHamiltonianSE3(make_nominal(gravity=True), options, dtype=torch.float64)
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for prm in model.parameters():
            prm.add_(0.05 * torch.randn(prm.shape, generator=gen, dtype=torch.float64))
    return HamiltonianAdapter(model, version=f"learned-{seed}")


def _trajectory(n: int, seed: int, goal=(0.5, -0.5), radius: float = 3.0, dt: float = 0.05):
    """States in increasing time (so the rate limiter and the integral act), some near the
    goal and slow (the integral action's gates), some tilted."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        near = k % 3 == 0
        xy = np.asarray(goal) + rng.normal(size=2) * (0.05 if near else radius)
        p = np.array([*xy, rng.normal() * 0.01])
        R = rot_z(rng.uniform(-np.pi, np.pi)) @ so3_exp(0.02 * rng.normal(size=3))
        zeta = rng.normal(size=6) * ([0.01, 0.01, 0.01, 0.01, 0.01, 0.05] if near
                                      else [0.5, 0.05, 0.02, 0.02, 0.02, 0.5])
        out.append((k * dt, p, R, zeta))
    return out


def _lockstep(model, reference, params: IdaPbcParams | None = None, n: int = 120,
              seed: int = 0, states=None) -> None:
    fast = IdaPbcController(model, params)
    slow = IdaPbcController(model, params)
    assert fast.fast
    for t, p, R, zeta in states if states is not None else _trajectory(n, seed):
        a = fast.compute(t, p, R, zeta, reference)
        b = slow.compute_reference(t, p, R, zeta, reference)
        for f in FIELDS:
            x, y = getattr(a, f), getattr(b, f)
            assert x.dtype == np.float64 and x.shape == y.shape
            np.testing.assert_allclose(x, y, rtol=TOL, atol=TOL * max(1.0, float(np.abs(y).max())),
                                       err_msg=f)
        for f in SCALARS:
            assert getattr(a, f) == pytest.approx(getattr(b, f), rel=TOL, abs=TOL), f
        assert (a.saturated, a.potential, a.model_version) == (b.saturated, b.potential,
                                                                b.model_version)
        z1, z2 = fast._z, slow._z
        assert (z1 is None) == (z2 is None)
        if z1 is not None:
            np.testing.assert_allclose(z1, z2, rtol=TOL, atol=TOL)


REFERENCES = {"pose": PoseGoal(0.5, -0.5, 0.3), "pose_back": PoseGoal(0.5, -0.5, 2.9),
              "circle": CircleReference(), "lemniscate": LemniscateReference()}


@pytest.mark.parametrize("ref", sorted(REFERENCES))
def test_fast_law_equals_reference_nominal(ref: str) -> None:
    _lockstep(nominal_control_model(), REFERENCES[ref], seed=len(ref))


@pytest.mark.parametrize("ref", ["pose", "circle"])
@pytest.mark.parametrize("options", [
    ModelOptions(mass="state", damping="state"),
    ModelOptions(mass="state", damping="state", gain="state", potential=True),
])
def test_fast_law_equals_reference_learned(ref: str, options: ModelOptions) -> None:
    _lockstep(_learned(options, seed=5), REFERENCES[ref], seed=6)


def test_fast_law_equals_reference_on_the_torch_stand_in() -> None:
    _lockstep(TorchMlpModel(seed=1), REFERENCES["pose"], n=60, seed=7)


@pytest.mark.parametrize("params", [
    IdaPbcParams(variant="paper"),
    IdaPbcParams(variant="paper", raw_gains=PAPER_SIM_GAINS),
    IdaPbcParams(momentum_rate="naive"),
    IdaPbcParams(momentum_rate="printed"),
    IdaPbcParams(fade=False, printed_gradient=True),
    IdaPbcParams(potential="tracking"),
    IdaPbcParams(rate_limit_per_s=5.0, input_limit=0.5),
    IdaPbcParams(integral_gain_per_s=0.0, integral_yaw_gain_per_s2=0.0),
], ids=lambda p: "-".join(f"{k}={v}" for k, v in p.model_dump(exclude_defaults=True).items()) or "default")
@pytest.mark.parametrize("ref", ["pose", "circle"])
def test_fast_law_equals_reference_variants(params: IdaPbcParams, ref: str) -> None:
    _lockstep(nominal_control_model(), REFERENCES[ref], params, n=80, seed=8)


def test_fast_law_equals_reference_at_rest_on_the_goal() -> None:
    """The integral action accumulates at the goal (stalled, within the radius)."""
    states = [(0.05 * k, np.array([0.5 + 0.01 * math.sin(k), -0.5, 0.0]), rot_z(0.31),
               np.zeros(6)) for k in range(60)]
    _lockstep(nominal_control_model(), REFERENCES["pose"], states=states)
    fast = IdaPbcController(nominal_control_model())
    for t, p, R, zeta in states:
        fast.compute(t, p, R, zeta, REFERENCES["pose"])
    assert fast._z is not None and abs(fast._z[0]) > 0.0


def test_fast_law_equals_reference_with_three_inputs() -> None:
    nom = nominal_control_model()
    g = np.concatenate((nom.g, np.array([[0.0], [1.0], [0.0], [0.0], [0.0], [0.2]])), axis=1)
    model = ConstantModel(nom.M, nom.D, g, version="three")
    _lockstep(model, REFERENCES["pose"], n=40, seed=9)


def test_fast_and_reference_share_the_controller_state() -> None:
    """Switching between the paths keeps the rate limiter and the integral action."""
    ref = REFERENCES["pose"]
    params = IdaPbcParams(rate_limit_per_s=2.0)
    a, b = IdaPbcController(nominal_control_model(), params), \
        IdaPbcController(nominal_control_model(), params, fast=False)
    for k, (t, p, R, zeta) in enumerate(_trajectory(40, seed=10)):
        ra = a.compute(t, p, R, zeta, ref) if k % 2 else a.compute_reference(t, p, R, zeta, ref)
        rb = b.compute(t, p, R, zeta, ref)
        np.testing.assert_allclose(ra.u, rb.u, rtol=TOL, atol=TOL)


def test_fast_law_refuses_bad_states_like_the_reference() -> None:
    ctrl = IdaPbcController(nominal_control_model())
    ref = REFERENCES["pose"]
    with pytest.raises(ControlInputError, match="NaN or inf"):
        ctrl.compute(0.0, np.array([np.nan, 0, 0]), np.eye(3), np.zeros(6), ref)
    with pytest.raises(ControlInputError, match="NaN or inf"):
        ctrl.compute(0.0, np.zeros(3), np.eye(3), np.array([0, 0, 0, 0, 0, np.inf]), ref)
    with pytest.raises(ControlInputError, match="state must be"):
        ctrl.compute(0.0, np.zeros(2), np.eye(3), np.zeros(6), ref)
    res = ctrl.compute(0.0, [0.0, 0.0, 0.0], np.eye(3).tolist(), [0.0] * 6, ref)  # lists work
    assert res.u.shape == (2,) and np.all(np.isfinite(res.u))
