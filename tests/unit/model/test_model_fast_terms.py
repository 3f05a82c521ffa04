"""The numpy closed-form terms (dlfo.model.fast_terms) against the torch/autograd path.

Every comparison is in float64: M, D, g, dV/dp and dV/dR of HamiltonianAdapter.terms (the
numpy evaluator) against HamiltonianAdapter.reference_terms (torch, dV by autograd, the
damping bound by eigvalsh) on random states, for randomly perturbed and for briefly
trained weights; the MLP Jacobians against torch.func.jacrev.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from dlfo.geometry import so3_exp
from dlfo.model.adapter import HamiltonianAdapter
from dlfo.model.fast_terms import FastTerms, NumpyMlp, Unsupported
from dlfo.model.hamiltonian import ModelOptions, PortHamiltonianSE3
from dlfo.model.terms import mlp
from dlfo.physics.nominal import make_nominal

from ._helpers import random_states

RTOL, ATOL = 1e-12, 1e-12

OPTIONS = {
    "state_mass_damping": ModelOptions(mass="state", damping="state"),
    "everything": ModelOptions(mass="state", damping="state", gain="state", potential=True),
    "mirror": ModelOptions(mass="state", damping="state", gain="state", potential=True,
                           mirror_symmetric=True),
    "block_gauge_none": ModelOptions(mass="state", damping="constant", gain="state",
                                     block_diagonal_mass=True, block_diagonal_damping=True,
                                     gauge="none", gain_rows=(0, 1, 5)),
    "gauge_mass_no_bound": ModelOptions(gauge="mass", damping="state", potential=True,
                                        max_damping_rate=None, depth=3, hidden=16),
    "constant_with_potential": ModelOptions(potential=True),
    "state_gain_only": ModelOptions(gain="state"),
}


def _perturbed(options: ModelOptions, seed: int, scale: float = 0.1,
               gravity: bool = True) -> PortHamiltonianSE3:
    model = PortHamiltonianSE3(make_nominal(gravity=gravity), options, dtype=torch.float64)
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for prm in model.parameters():
            prm.add_(scale * torch.randn(prm.shape, generator=gen, dtype=torch.float64))
    return model


def _trained(options: ModelOptions, seed: int, steps: int = 15) -> PortHamiltonianSE3:
    """A model after a few Adam steps towards another model's vector field: weights with
    the correlations and magnitudes of training rather than of an initialiser."""
    model = PortHamiltonianSE3(make_nominal(gravity=True), options, dtype=torch.float64)
    target = _perturbed(options, seed + 100, scale=0.3)
    x = random_states(32, seed, twist_scale=0.5)
    u = torch.randn(32, 2, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    with torch.no_grad():
        want = target.f(x, u)
    opt = torch.optim.Adam(model.parameters(), lr=0.05)
    for _ in range(steps):
        opt.zero_grad()
        loss = ((model.f(x, u) - want) ** 2).mean()
        loss.backward()
        opt.step()
    return model


def _states(n: int, seed: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        p = rng.normal(size=3) * 2.0
        R = so3_exp(rng.normal(size=3))
        zeta = rng.normal(size=6) * np.array([1.0, 0.3, 0.1, 0.2, 0.2, 1.0])
        out.append((p, R, zeta))
    return out


def _assert_same_terms(adapter: HamiltonianAdapter, states, rtol=RTOL, atol=ATOL) -> None:
    for p, R, zeta in states:
        fast, ref = adapter.terms(p, R, zeta), adapter.reference_terms(p, R, zeta)
        for name in ("M", "D", "g", "dV_dp", "dV_dR"):
            a, b = getattr(fast, name), getattr(ref, name)
            assert a.dtype == np.float64 and a.shape == b.shape, name
            scale = max(1.0, float(np.abs(b).max()))
            np.testing.assert_allclose(a, b, rtol=rtol, atol=atol * scale, err_msg=name)


@pytest.mark.parametrize("name", sorted(OPTIONS))
def test_fast_terms_equal_autograd_on_random_weights(name: str) -> None:
    adapter = HamiltonianAdapter(_perturbed(OPTIONS[name], seed=len(name)))
    if not adapter._fast:          # all constant without potential: cached, not evaluated
        assert adapter.fast_path, adapter.fast_unsupported
    _assert_same_terms(adapter, _states(12, seed=1))


@pytest.mark.parametrize("name", ["state_mass_damping", "everything", "mirror"])
def test_fast_terms_equal_autograd_on_trained_weights(name: str) -> None:
    adapter = HamiltonianAdapter(_trained(OPTIONS[name], seed=3))
    assert adapter.fast_path
    _assert_same_terms(adapter, _states(12, seed=4))


def test_untrained_model_is_nominal_and_matches() -> None:
    """Default initialisation (zero last layers): the terms are the nominal ones."""
    model = PortHamiltonianSE3(make_nominal(gravity=True), OPTIONS["everything"],
                               dtype=torch.float64)
    adapter = HamiltonianAdapter(model)
    _assert_same_terms(adapter, _states(5, seed=5))


def test_damping_bound_active_matches_eigvalsh_path() -> None:
    """A damping far above the rate bound: the exact top eigenvalue scales D, as torch."""
    model = _perturbed(OPTIONS["state_mass_damping"], seed=7)
    with torch.no_grad():
        model.damping_term.raw[model.is_diag.bool()] += 2.0   # D about 55x the nominal
    adapter = HamiltonianAdapter(model)
    _assert_same_terms(adapter, _states(12, seed=8))
    p, R, zeta = _states(1, seed=9)[0]
    t = adapter.terms(p, R, zeta)
    rho = np.linalg.eigvals(np.linalg.solve(t.M, t.D)).real.max()
    assert model.options.damping_rate_knee * 50.0 < rho <= 50.0 + 1e-9


def test_float32_model_agrees_to_float32_rounding() -> None:
    model = _perturbed(OPTIONS["everything"], seed=11).float()
    adapter = HamiltonianAdapter(model)
    assert adapter.fast_path
    _assert_same_terms(adapter, _states(6, seed=12), rtol=2e-5, atol=2e-5)


def test_terms_are_new_arrays_each_call() -> None:
    adapter = HamiltonianAdapter(_perturbed(OPTIONS["everything"], seed=13))
    p, R, zeta = _states(1, seed=14)[0]
    a, b = adapter.terms(p, R, zeta), adapter.terms(p, R, zeta)
    for name in ("M", "D", "g", "dV_dp", "dV_dR"):
        assert not np.shares_memory(getattr(a, name), getattr(b, name))


def test_refresh_picks_up_new_weights() -> None:
    model = _perturbed(OPTIONS["state_mass_damping"], seed=15)
    adapter = HamiltonianAdapter(model)
    p, R, zeta = _states(1, seed=16)[0]
    before = adapter.terms(p, R, zeta).M
    with torch.no_grad():
        model.mass_term.net[-1].bias.add_(0.5)
    adapter.refresh()
    after = adapter.terms(p, R, zeta)
    assert not np.allclose(before, after.M)
    np.testing.assert_allclose(after.M, adapter.reference_terms(p, R, zeta).M, rtol=RTOL)


# -- fallback to the torch path ------------------------------------------------------------
class _Subclass(PortHamiltonianSE3):
    def gain(self, q=None):  # a model that changes a term: the numpy path cannot know
        return 2.0 * super().gain(q)


def test_subclass_falls_back_to_torch() -> None:
    model = _Subclass(make_nominal(), OPTIONS["state_mass_damping"], dtype=torch.float64)
    adapter = HamiltonianAdapter(model)
    assert not adapter.fast_path and "not PortHamiltonianSE3" in adapter.fast_unsupported
    p, R, zeta = _states(1, seed=17)[0]
    t = adapter.terms(p, R, zeta)
    np.testing.assert_array_equal(t.g, adapter.reference_terms(p, R, zeta).g)
    np.testing.assert_allclose(t.g, 2.0 * HamiltonianAdapter(
        PortHamiltonianSE3(make_nominal(), OPTIONS["state_mass_damping"], dtype=torch.float64)
    ).terms(p, R, zeta).g)


def test_unknown_network_falls_back_to_torch() -> None:
    model = _perturbed(OPTIONS["state_mass_damping"], seed=18)
    model.mass_term.net = nn.Sequential(nn.Linear(12, 8), nn.ReLU(), nn.Linear(8, 21)).double()
    with pytest.raises(Unsupported, match="ReLU"):
        FastTerms(model)
    adapter = HamiltonianAdapter(model)
    assert not adapter.fast_path
    p, R, zeta = _states(1, seed=19)[0]
    np.testing.assert_array_equal(adapter.terms(p, R, zeta).M,
                                  adapter.reference_terms(p, R, zeta).M)


def test_fast_false_takes_the_torch_path() -> None:
    adapter = HamiltonianAdapter(_perturbed(OPTIONS["everything"], seed=20), fast=False)
    assert not adapter.fast_path
    p, R, zeta = _states(1, seed=21)[0]
    np.testing.assert_array_equal(adapter.terms(p, R, zeta).dV_dR,
                                  adapter.reference_terms(p, R, zeta).dV_dR)


# -- the MLPs' closed-form derivatives ----------------------------------------------------
@pytest.mark.parametrize("depth,n_out", [(1, 21), (2, 21), (3, 4), (2, 1)])
def test_mlp_forward_and_jacobian_equal_torch(depth: int, n_out: int) -> None:
    torch.manual_seed(depth + n_out)
    net = mlp(18, n_out, 24, depth).double()
    with torch.no_grad():
        net[-1].weight.normal_(0.0, 0.5)
        net[-1].bias.normal_(0.0, 0.5)
    fast = NumpyMlp.from_torch(net)
    for x in np.random.default_rng(depth).normal(size=(5, 18)) * 2.0:
        xt = torch.tensor(x)
        y, J = fast.jacobian(x)
        np.testing.assert_allclose(fast.forward(x), net(xt).detach().numpy(), rtol=1e-13,
                                   atol=1e-14)
        np.testing.assert_allclose(y, net(xt).detach().numpy(), rtol=1e-13, atol=1e-14)
        np.testing.assert_allclose(J, torch.func.jacrev(net)(xt).detach().numpy(), rtol=1e-12,
                                   atol=1e-13)
        if n_out == 1:
            v, g = fast.gradient(x)
            np.testing.assert_allclose(g, J[0], rtol=1e-12, atol=1e-14)
            assert v == pytest.approx(float(y[0]), rel=1e-14)


def test_potential_gradient_equals_autograd_on_batched_states() -> None:
    """dV/dq of the learned potential (numpy vector-Jacobian product) against autograd."""
    model = _perturbed(OPTIONS["everything"], seed=22, scale=0.4)
    fast = FastTerms(model)
    x = random_states(8, seed=23)
    dVdp, dVdR = model.potential_gradient(x[:, :12], create_graph=False)
    for b in range(8):
        xb = x[b].numpy()
        _, _, _, fp, fR = fast.terms(xb[:3], xb[3:12].reshape(3, 3), xb[12:])
        np.testing.assert_allclose(fp, dVdp[b].numpy(), rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(fR, dVdR[b].numpy(), rtol=1e-12, atol=1e-14)
