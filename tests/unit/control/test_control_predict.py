"""Open-loop prediction on the terms() interface (dlfo.control.predict) against exact
answers: the batched plant's own RK4, the learned model's torch rollout, closed-form
straight-line and spin-in-place motion, and the MuJoCo simulator with its true model."""

from __future__ import annotations

import numpy as np
import pytest

from dlfo.control.models import ConstantModel, heavy_jackal_model, nominal_control_model
from dlfo.control.plant import PortHamiltonianPlant
from dlfo.control.predict import constant_terms, predict, predict_planar
from dlfo.control.so3 import rot_z
from dlfo.physics.params import JACKAL_TRACK_M, JACKAL_WHEEL_RADIUS_M

DT = 0.05


def _states(B: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    p0 = np.c_[rng.uniform(-2, 2, (B, 2)), np.zeros(B)]
    R0 = np.stack([rot_z(a) for a in rng.uniform(-3, 3, B)])
    z0 = np.zeros((B, 6))
    z0[:, 0], z0[:, 5] = rng.uniform(-1, 1, B), rng.uniform(-1, 1, B)
    z0[:, 1] = 0.02 * rng.normal(size=B)  # a little slip
    return p0, R0, z0, 2.0 * rng.normal(size=(B, 10, 2))


class _TermsOnly:
    """Nothing but terms(): the generic per-sample path."""

    def __init__(self, model):
        self.model, self.version = model, "terms-only"

    def terms(self, p, R, zeta):
        return self.model.terms(p, R, zeta)


@pytest.mark.parametrize("model", [nominal_control_model(), heavy_jackal_model()],
                         ids=["nominal", "heavy"])
@pytest.mark.parametrize("substeps", [1, 3])
def test_full_prediction_is_the_plants_own_rk4(model, substeps):
    p0, R0, z0, u = _states(6)
    pred = predict(model, p0, R0, z0, u, DT, substeps=substeps)
    plant = PortHamiltonianPlant(model, dt=DT / substeps, reorthonormalise_every=substeps)
    plant.reset(p0, R0, z0)
    for k in range(u.shape[1]):
        plant.step(u[:, k], substeps)
        np.testing.assert_allclose(pred.p[:, k + 1], plant.p, atol=1e-12)
        np.testing.assert_allclose(pred.R[:, k + 1], plant.R, atol=1e-12)
        np.testing.assert_allclose(pred.zeta[:, k + 1], plant.zeta, atol=1e-11)


def test_generic_terms_path_equals_the_constant_path():
    model = heavy_jackal_model()
    p0, R0, z0, u = _states(3, seed=1)
    assert constant_terms(model) and not constant_terms(_TermsOnly(model))
    for fn in (predict, predict_planar):
        a, b = fn(model, p0, R0, z0, u, DT), fn(_TermsOnly(model), p0, R0, z0, u, DT)
        np.testing.assert_allclose(a.p, b.p, atol=1e-12)
        np.testing.assert_allclose(a.zeta, b.zeta, atol=1e-12)


def test_learned_model_prediction_matches_its_torch_rollout():
    import torch

    from dlfo.model import (
        HamiltonianAdapter,
        IntegratorParams,
        ModelOptions,
        PortHamiltonianSE3,
        make_nominal,
        rollout,
    )

    net = PortHamiltonianSE3(make_nominal(), dtype=torch.float64)
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        net.gain_term.raw.copy_(0.2 * torch.randn(net.gain_term.raw.shape, generator=gen,
                                             dtype=torch.float64))
        net.damping_term.raw.copy_(0.1 * torch.randn(21, generator=gen, dtype=torch.float64))
        net.mass_term.raw.copy_(0.1 * torch.randn(21, generator=gen, dtype=torch.float64))
    adapter = HamiltonianAdapter(net)
    assert constant_terms(adapter)
    p0, R0, z0, u = _states(5, seed=2)
    x0 = torch.tensor(np.c_[p0, R0.reshape(5, 9), z0])
    # torchdiffeq's rk4 is the 3/8 rule, the numpy predictor classical RK4: both 4th order
    params = IntegratorParams(substeps=4, reproject="svd")
    X = rollout(net, x0, torch.tensor(u), DT, params).detach().numpy()
    pred = predict(adapter, p0, R0, z0, u, DT, substeps=4)
    np.testing.assert_allclose(pred.p, X[..., :3], atol=1e-8)
    np.testing.assert_allclose(pred.zeta, X[..., 12:], atol=2e-7)
    # state-dependent terms: the model's own rollout, exactly
    net2 = PortHamiltonianSE3(make_nominal(), ModelOptions(mass="state", damping="state"),
                              dtype=torch.float64)
    adapter2 = HamiltonianAdapter(net2)
    assert not constant_terms(adapter2)
    pred2 = predict(adapter2, p0, R0, z0, u[:, :3], DT, substeps=2)
    params = IntegratorParams(substeps=2, reproject="svd")
    X2 = rollout(net2, x0, torch.tensor(u[:, :3]), DT, params).detach().numpy()
    np.testing.assert_allclose(pred2.p, X2[..., :3], atol=1e-12)
    # planar prediction of the learned model equals that of the same constant numpy model
    t = adapter.terms(np.zeros(3), np.eye(3), np.zeros(6))
    same = ConstantModel(t.M, t.D, t.g)
    a, b = predict_planar(adapter, p0, R0, z0, u, DT), predict_planar(same, p0, R0, z0, u, DT)
    np.testing.assert_allclose(a.p, b.p, atol=1e-12)


def _closed_form(mass, damping, force, v0, t):
    """m v' = -c v + f: v(t) and the distance travelled x(t)."""
    tau, v_inf = mass / damping, force / damping
    v = v_inf + (v0 - v_inf) * np.exp(-t / tau)
    x = v_inf * t + (v0 - v_inf) * tau * (1.0 - np.exp(-t / tau))
    return v, x


@pytest.mark.parametrize("fn", [predict, predict_planar], ids=["full", "planar"])
def test_straight_line_and_spin_in_place_match_the_closed_form(fn):
    model = nominal_control_model()
    M, D, g = model.M, model.D, model.g
    K = 20
    t = DT * np.arange(K + 1)
    r, w = JACKAL_WHEEL_RADIUS_M, JACKAL_TRACK_M
    # equal torques: straight along the heading yaw0 = 0.7
    p0, R0 = np.array([[1.0, -2.0, 0.0]]), rot_z(0.7)[None]
    z0 = np.array([[0.3, 0, 0, 0, 0, 0]])
    u = np.full((1, K, 2), 0.8)
    pred = fn(model, p0, R0, z0, u, DT, substeps=4)
    v, x = _closed_form(M[0, 0], D[0, 0], 2 * 0.8 / r, 0.3, t)
    np.testing.assert_allclose(pred.zeta[0, :, 0], v, atol=1e-8)
    np.testing.assert_allclose(pred.p[0, :, 0], 1.0 + x * np.cos(0.7), atol=1e-8)
    np.testing.assert_allclose(pred.p[0, :, 1], -2.0 + x * np.sin(0.7), atol=1e-8)
    # opposite torques: spin in place
    u = np.tile([-0.5, 0.5], (1, K, 1))
    pred = fn(model, p0, R0, np.zeros((1, 6)), u, DT, substeps=4)
    wz, yaw = _closed_form(M[5, 5], D[5, 5], 0.5 * w / r, 0.0, t)
    assert g[5, 1] == pytest.approx(w / (2 * r))
    np.testing.assert_allclose(pred.zeta[0, :, 5], wz, atol=1e-8)
    np.testing.assert_allclose(np.unwrap(pred.yaw[0]), 0.7 + yaw, atol=1e-8)
    np.testing.assert_allclose(pred.p[0, :, :2], np.broadcast_to(p0[0, :2], (K + 1, 2)), atol=1e-12)


def test_potential_sign_gravity_pulls_down_against_the_vertical_damping():
    import torch

    from dlfo.model import HamiltonianAdapter, PortHamiltonianSE3, make_nominal

    adapter = HamiltonianAdapter(PortHamiltonianSE3(make_nominal(gravity=True),
                                                    dtype=torch.float64))
    t = adapter.terms(np.zeros(3), np.eye(3), np.zeros(6))
    K = 10
    rest = (np.zeros((1, 3)), np.eye(3)[None], np.zeros((1, 6)), np.zeros((1, K, 2)), DT)
    pred = predict(adapter, *rest, substeps=8)
    vz, z = _closed_form(t.M[2, 2], t.D[2, 2], -t.dV_dp[2], 0.0, DT * np.arange(K + 1))
    np.testing.assert_allclose(pred.zeta[0, :, 2], vz, atol=2e-6)  # RK4 at h * D / m = 0.125
    np.testing.assert_allclose(pred.p[0, :, 2], z, atol=2e-7)
    # on the floor (planar) the weight does nothing
    flat = predict_planar(adapter, *rest)
    np.testing.assert_allclose(flat.p, 0.0, atol=1e-12)


def test_planar_prediction_with_the_true_model_reproduces_the_simulator():
    import mujoco  # noqa: F401 - the simulator is a core dependency

    from dlfo.sim.params import WorldParams, nominal_sim_params
    from dlfo.sim.robot import SimRobot
    from dlfo.sim.truth import TrueDiffDriveModel

    params = nominal_sim_params(world=WorldParams(name="empty"))
    sim, truth = SimRobot(params), TrueDiffDriveModel(params)
    rng = np.random.default_rng(3)
    K = 10  # 0.5 s
    errs_pos, errs_yaw, errs_v = [], [], []
    for _trial in range(4):
        st = sim.reset(0.0, 0.0, float(rng.uniform(-3, 3)))
        for _ in range(10):  # get moving
            st = sim.step(rng.uniform(0.0, 1.5, 2))
        x0 = (st.p[None], st.R[None], np.r_[st.v, st.omega][None])
        u = rng.uniform(-2.0, 2.0, (1, K, 2))
        traj = [sim.step(u[0, k]) for k in range(K)]
        pred = predict_planar(truth, *x0, u, params.physics.control_period_s)
        errs_pos.append(max(np.linalg.norm(pred.p[0, k + 1, :2] - s.p[:2])
                            for k, s in enumerate(traj)))
        errs_yaw.append(max(abs(pred.yaw[0, k + 1] - s.yaw) for k, s in enumerate(traj)))
        errs_v.append(max(abs(pred.zeta[0, k + 1, 0] - s.v[0]) for k, s in enumerate(traj)))
    sim.close()
    # contact and wheel physics vs the rigid no-slip model: millimetres over 0.5 s
    assert max(errs_pos) < 3e-3, errs_pos
    assert max(errs_yaw) < 5e-3, errs_yaw
    assert max(errs_v) < 1e-2, errs_v


def test_bad_shapes_are_refused():
    from dlfo.control.errors import ControlInputError

    p0, R0, z0, u = _states(2)
    with pytest.raises(ControlInputError):
        predict(nominal_control_model(), p0, R0, z0, u[0], DT)
    with pytest.raises(ControlInputError):
        predict_planar(nominal_control_model(), p0, R0, z0, u, -DT)


def test_planar_prediction_of_a_state_dependent_learned_model_uses_its_terms():
    import torch

    from dlfo.model import HamiltonianAdapter, ModelOptions, PortHamiltonianSE3, make_nominal

    net = PortHamiltonianSE3(make_nominal(), ModelOptions(damping="state", gain="state"),
                             dtype=torch.float64)
    gen = torch.Generator().manual_seed(4)
    with torch.no_grad():
        for mlp in (net.damping_term.net, net.gain_term.net):
            last = mlp[-1]
            last.weight.copy_(0.5 * torch.randn(last.weight.shape, generator=gen,
                                                dtype=torch.float64))
    adapter = HamiltonianAdapter(net)
    assert not constant_terms(adapter)
    p0, R0, z0, u = _states(4, seed=5)
    batched = predict_planar(adapter, p0, R0, z0, u[:, :5], DT)
    one_by_one = predict_planar(_TermsOnly(adapter), p0, R0, z0, u[:, :5], DT)
    # the same terms (the damping bound by power iteration vs the exact eigenvalue)
    np.testing.assert_allclose(batched.p, one_by_one.p, atol=1e-6)
    np.testing.assert_allclose(batched.zeta, one_by_one.zeta, atol=1e-5)
    nominal = predict_planar(nominal_control_model(), p0, R0, z0, u[:, :5], DT)
    assert np.abs(batched.p - nominal.p).max() > 1e-4  # and they are not the nominal ones
