"""Structure, conservation and SO(3) properties of the port-Hamiltonian model."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dlfo.geometry.tensor import orthogonality_error
from dlfo.model.hamiltonian import ModelOptions, PortHamiltonianSE3
from dlfo.model.integrate import IntegratorParams, rollout
from dlfo.physics.nominal import NominalParams, make_nominal

from ._helpers import random_states

F64 = torch.float64


def _conservative_nominal(gravity: bool = False) -> NominalParams:
    """A rigid body with tiny damping (D must be PD), for conservation tests.

    Without gravity the mass is fully anisotropic with a v/omega coupling; with gravity the
    translational mass is m I (a free fall reaches ~100 m/s in 10 s, and an anisotropic
    translational mass would then spin the body up without bound through Pv x v).
    """
    if gravity:
        M = np.diag([16.0, 16.0, 16.0, 0.3, 0.5, 0.4])
    else:
        M = np.diag([16.0, 14.0, 18.0, 0.3, 0.5, 0.4])
        M[0, 4] = M[4, 0] = 0.2
    return NominalParams(mass=M.tolist(), damping=(1e-12 * np.eye(6)).tolist(),
                         gain=make_nominal().gain, gravity_mass_kg=16.0 if gravity else 0.0)


@pytest.mark.parametrize("options", [
    ModelOptions(),
    ModelOptions(mass="state", damping="state", gain="state", potential=True),
    ModelOptions(block_diagonal_mass=True, block_diagonal_damping=True, mirror_symmetric=True),
    ModelOptions(gauge="none", gain_rows=(0, 1, 5)),
])
def test_untrained_model_equals_nominal_exactly(options: ModelOptions) -> None:
    nominal = make_nominal()
    model = PortHamiltonianSE3(nominal, options, dtype=F64)
    x = random_states(7, seed=1)
    Mbar, Dbar, gbar = (torch.tensor(a) for a in nominal.arrays())
    q = x[:, :12]
    M = model.mass(q) if not model.constant_mass else model.mass()
    torch.testing.assert_close(M.expand(7, 6, 6), Mbar.expand(7, 6, 6), rtol=0, atol=1e-12)
    D = model.raw_damping(q, x[:, 12:]) if not model.constant_damping else model.raw_damping()
    torch.testing.assert_close(D.expand(7, 6, 6), Dbar.expand(7, 6, 6), rtol=0, atol=1e-12)
    g = model.gain(q) if not model.constant_gain else model.gain()
    torch.testing.assert_close(g.expand(7, 6, 2), gbar.expand(7, 6, 2), rtol=0, atol=0)
    torch.testing.assert_close(model.potential(q), torch.zeros(7, dtype=F64), rtol=0, atol=0)
    # f equals the hand-written nominal dynamics
    u = torch.randn(7, 2, dtype=F64, generator=torch.Generator().manual_seed(2))
    R = x[:, 3:12].reshape(7, 3, 3)
    zeta = x[:, 12:]
    P = zeta @ Mbar.T
    v, w = zeta[:, :3], zeta[:, 3:]
    F = torch.cat((torch.cross(P[:, :3], w, dim=-1),
                   torch.cross(P[:, 3:], w, dim=-1) + torch.cross(P[:, :3], v, dim=-1)), -1)
    F = F - zeta @ Dbar.T + u @ gbar.T
    expected = torch.cat(((R @ v[..., None])[..., 0], (R @ _hat(w)).reshape(7, 9),
                          torch.linalg.solve(Mbar, F.T).T), -1)
    torch.testing.assert_close(model.f(x, u).detach(), expected, rtol=1e-12, atol=1e-12)


def _hat(w: torch.Tensor) -> torch.Tensor:
    W = torch.zeros(*w.shape[:-1], 3, 3, dtype=w.dtype)
    W[..., 0, 1], W[..., 0, 2], W[..., 1, 2] = -w[..., 2], w[..., 1], -w[..., 0]
    return W - W.transpose(-1, -2)


@pytest.mark.parametrize(("mass", "potential"), [
    ("constant", "none"), ("constant", "gravity"), ("state", "none"), ("state", "mlp")])
def test_energy_conserved_and_rotation_stays_on_so3(mass: str, potential: str) -> None:
    """D ~ 0, u = 0: H = T + V constant over 10 s; R R^T = I (RK4, float64)."""
    opts = ModelOptions(mass=mass, gauge="none", max_damping_rate=None,
                        potential=potential == "mlp")
    model = PortHamiltonianSE3(_conservative_nominal(potential == "gravity"), opts, dtype=F64)
    gen = torch.Generator().manual_seed(3)
    with torch.no_grad():  # genuinely configuration-dependent mass and potential
        for net in (model.mass_term.net, model.potential_net):
            if net is not None:
                net[-1].weight.normal_(0.0, 0.05, generator=gen)
    x0 = random_states(4, seed=4, twist_scale=0.5)
    dt, steps = 0.05, 200  # 10 s
    u = torch.zeros(4, steps, 2, dtype=F64)
    with torch.no_grad():
        X = rollout(model, x0, u, dt, IntegratorParams(substeps=4))  # RK4 error ~ h^5
        H = model.hamiltonian(X)  # (4, steps + 1)
        T = H - model.potential(X[..., :12])
    # relative to the energy scale of the motion (V's zero is arbitrary under gravity)
    scale = torch.maximum(H[:, 0].abs(), T.amax(-1))
    drift = ((H - H[:, :1]).abs().amax(-1) / scale).max()
    assert drift < 1e-4, drift
    assert orthogonality_error(X[..., 3:12].reshape(4, steps + 1, 3, 3)).max() < 1e-5
    # the motion is not trivial: positions moved and the rotation changed
    assert (X[:, -1, :3] - X[:, 0, :3]).norm(dim=-1).min() > 0.5


def test_rotation_drifts_without_reprojection_and_is_fixed_with_it() -> None:
    model = PortHamiltonianSE3(_conservative_nominal(), ModelOptions(max_damping_rate=None),
                               dtype=torch.float32)
    x0 = random_states(4, seed=5, dtype=torch.float32, twist_scale=2.0)
    u = torch.zeros(4, 200, 2)
    with torch.no_grad():
        raw = rollout(model, x0, u, 0.05, IntegratorParams(reproject="none"))
        fixed = rollout(model, x0, u, 0.05, IntegratorParams(reproject="newton"))
    def err(X):
        return orthogonality_error(X[..., 3:12].reshape(*X.shape[:-1], 3, 3)).max()
    assert err(raw) > 10 * err(fixed)
    assert err(fixed) < 1e-5


def test_power_balance_matches_autograd_energy_rate() -> None:
    """dH/dt along f equals zeta^T g u - zeta^T D zeta (passivity, exact for any terms)."""
    opts = ModelOptions(mass="state", damping="state", potential=True, gauge="none")
    model = PortHamiltonianSE3(make_nominal(gravity=True), opts, dtype=F64)
    gen = torch.Generator().manual_seed(6)
    with torch.no_grad():
        for net in (model.mass_term.net, model.damping_term.net, model.potential_net):
            net[-1].weight.normal_(0.0, 0.1, generator=gen)
    x = random_states(6, seed=7).requires_grad_(True)
    u = torch.randn(6, 2, dtype=F64, generator=gen)
    H = model.hamiltonian(x)
    dHdx = torch.autograd.grad(H.sum(), x)[0]
    xdot = model.f(x, u)
    q, zeta = x[:, :12], x[:, 12:]
    P = (model.mass(q) @ zeta[..., None])[..., 0]
    D = model.bound_damping(model.raw_damping(q, P), model.mass_factor(q))
    supplied = (zeta * (u @ model.gain().T)).sum(-1)
    expected = supplied - (zeta * (D @ zeta[..., None])[..., 0]).sum(-1)
    torch.testing.assert_close((dHdx * xdot).sum(-1), expected, rtol=1e-9, atol=1e-9)


def test_state_dependent_f_matches_finite_difference_of_momentum_flow() -> None:
    """zeta_dot from f (jvp path) equals d/dt of M(q)^-1 P along the momentum-form flow."""
    model = PortHamiltonianSE3(make_nominal(), ModelOptions(mass="state", gauge="none"), dtype=F64)
    with torch.no_grad():
        model.mass_term.net[-1].weight.normal_(0.0, 0.1, generator=torch.Generator().manual_seed(8))
    x = random_states(3, seed=9)
    u = torch.randn(3, 2, dtype=F64, generator=torch.Generator().manual_seed(10))
    terms = model.prepare()
    xs = model.to_ode_state(x)
    eps = 1e-6
    with torch.no_grad():
        xs_dot = model.ode_rhs(xs, u, terms)
        fd = (model.from_ode_state(xs + eps * xs_dot)
              - model.from_ode_state(xs - eps * xs_dot)) / (2 * eps)
        f = model.f(x, u)
    torch.testing.assert_close(f, fd, rtol=1e-6, atol=1e-6)


def test_gravity_gradient_analytic_vs_autograd() -> None:
    nominal = make_nominal(gravity=True)
    model = PortHamiltonianSE3(nominal, ModelOptions(potential=True), dtype=F64)
    x = random_states(5, seed=11)
    dVdp, dVdR = model.potential_gradient(x[:, :12], create_graph=False)
    q = x[:, :12].clone().requires_grad_(True)
    auto = torch.autograd.grad(model.potential(q).sum(), q)[0]
    torch.testing.assert_close(dVdp, auto[:, :3])
    torch.testing.assert_close(dVdR.reshape(5, 9), auto[:, 3:])
    torch.testing.assert_close(dVdp[:, 2], torch.full((5,), 16.0 * 9.81, dtype=F64))


@pytest.mark.parametrize("mass", ["constant", "state"])
def test_batched_f_matches_per_sample_f(mass: str) -> None:
    model = PortHamiltonianSE3(make_nominal(), ModelOptions(mass=mass, damping="state",
                                                            gauge="none"), dtype=F64)
    gen = torch.Generator().manual_seed(12)
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0.0, 0.05, generator=gen)
    x = random_states(12, seed=13).reshape(3, 4, 18)
    u = torch.randn(3, 4, 2, dtype=F64, generator=gen)
    batched = model.f(x, u).detach()
    for i in range(3):
        for j in range(4):
            single = model.f(x[i, j], u[i, j]).detach()
            torch.testing.assert_close(batched[i, j], single, rtol=1e-12, atol=1e-12)


def test_diagonal_gradient_does_not_vanish_for_small_nominal_damping() -> None:
    """With D_bar = 1e-3 I and the exp diagonal, d log D_ii / d s_i = 2 for any s_i."""
    model = PortHamiltonianSE3(make_nominal(damping="paper"), dtype=F64)
    with torch.no_grad():
        model.damping_term.raw.fill_(-3.0)  # far below nominal, where softplus would have died
    D00 = model.raw_damping()[0, 0]
    (grad,) = torch.autograd.grad(torch.log(D00), model.damping_term.raw)
    assert D00 > 0
    assert grad[0].item() == pytest.approx(2.0)


def test_damping_rate_bound_limits_spectral_radius() -> None:
    model = PortHamiltonianSE3(make_nominal(), ModelOptions(max_damping_rate=50.0), dtype=F64)
    with torch.no_grad():
        model.damping_term.raw[2].fill_(2.0)  # Lambda_vy x e^2: M^-1 D_vy = 20 e^4 ~ 1092 1/s
    terms = model.prepare()
    rho = model.damping_rate(terms.D, terms.L)
    assert 40.0 < rho <= 50.0 + 1e-9
    # below the knee the damping is untouched
    fresh = PortHamiltonianSE3(make_nominal(), dtype=F64)
    torch.testing.assert_close(fresh.prepare().D, torch.tensor(make_nominal().damping, dtype=F64))


def test_implicit_damping_stays_bounded_where_explicit_rk4_blows_up() -> None:
    nominal = make_nominal()
    D = np.array(nominal.damping)
    D[1, 1] = 16.0 * 80.0  # M^-1 D_vy = 80 1/s > 55.7 1/s, the RK4 limit at dt = 0.05
    stiff = nominal.model_copy(update={"damping": D.tolist()})
    model = PortHamiltonianSE3(stiff, ModelOptions(max_damping_rate=None), dtype=F64)
    x0 = random_states(2, seed=14)
    u = torch.zeros(2, 60, 2, dtype=F64)
    with torch.no_grad():
        explicit = rollout(model, x0, u, 0.05)
        implicit = rollout(model, x0, u, 0.05, IntegratorParams(damping="implicit"))
    assert not torch.isfinite(explicit).all() or explicit[..., 13].abs().max() > 1e3
    assert torch.isfinite(implicit).all() and implicit[:, -1, 13].abs().max() < 1e-3
    # the split integrator agrees with fine explicit RK4 on a mild system
    mild = PortHamiltonianSE3(nominal, dtype=F64)
    u = torch.randn(2, 20, 2, dtype=F64, generator=torch.Generator().manual_seed(15))
    with torch.no_grad():
        ref = rollout(mild, x0, u, 0.05, IntegratorParams(substeps=8))
        split = rollout(mild, x0, u, 0.05, IntegratorParams(damping="implicit", substeps=2))
    assert (ref[..., :3] - split[..., :3]).abs().max() < 5e-3


def test_invalid_inputs_raise_clear_errors() -> None:
    model = PortHamiltonianSE3(make_nominal())
    with pytest.raises(ValueError, match="last dimension 18"):
        model.f(torch.zeros(3, 17), torch.zeros(3, 2))
    with pytest.raises(ValueError, match="u must be"):
        rollout(model, torch.zeros(3, 18), torch.zeros(4, 5, 2), 0.05)
    with pytest.raises(ValueError, match="gain_rows"):
        ModelOptions(gain_rows=(0, 7))
    with pytest.raises(ValueError, match="positive definite"):
        make_nominal().model_copy(update={"mass": np.zeros((6, 6)).tolist()}).model_validate(
            {**make_nominal().model_dump(), "mass": np.zeros((6, 6)).tolist()})
    with pytest.raises(ValueError):
        ModelOptions(unknown_option=1)


def test_jackal_delta_omega_nominal_matches_paper() -> None:
    nom = make_nominal(robot="jackal", input_mode="velocity", damping="paper")
    _, D, g = nom.arrays()
    eta, alpha, r, w = 0.0458, 0.147, 0.098, 0.31
    np.testing.assert_allclose(g[0], [eta / (alpha * r)] * 2)
    np.testing.assert_allclose(g[5], [-eta * w / (2 * alpha * r), eta * w / (2 * alpha * r)])
    np.testing.assert_allclose(D, 0.01 * np.eye(6))
    sim = make_nominal()
    _, Ds, gs = sim.arrays()
    np.testing.assert_allclose(np.diag(Ds), [2 * 0.1 / r**2, 320, 320, 1, 1,
                                             2 * 0.1 * (w / 2) ** 2 / r**2])
    np.testing.assert_allclose(gs[5], [-w / (2 * r), w / (2 * r)])


def test_input_mode_has_one_spelling_and_old_checkpoints_still_load() -> None:
    """The wheel-speed-loop mode is "velocity" everywhere (simulator, messages, recordings,
    model); a nominal saved with its former name, "delta_omega", loads as "velocity" with
    the same terms."""
    nom = make_nominal(robot="jackal", input_mode="velocity", damping="paper")
    old = nom.model_dump(mode="json") | {"input_mode": "delta_omega"}
    assert NominalParams.model_validate(old) == nom
    assert make_nominal(robot="jackal", input_mode="delta_omega", damping="paper") == nom
    with pytest.raises(ValueError, match="expected 'torque' or 'velocity'"):
        make_nominal(input_mode="wheel_speed")
