"""Checkpoint round trips, tamper detection, stability checks and the controller adapter."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dlfo.geometry.tensor import rot_z
from dlfo.model.adapter import HamiltonianAdapter
from dlfo.model.blackbox import BlackBoxODE
from dlfo.model.checkpoint import (
    CheckpointError,
    check_stability,
    fingerprint,
    load_weights,
    save_weights,
    weights_sha256,
)
from dlfo.model.hamiltonian import ModelOptions, PortHamiltonianSE3
from dlfo.physics.nominal import make_nominal
from dlfo.physics.terms import HamiltonianModelLike, ModelTerms

from ._helpers import random_states


def _perturbed(options: ModelOptions | None = None, seed: int = 0) -> PortHamiltonianSE3:
    model = PortHamiltonianSE3(make_nominal(gravity=True), options, dtype=torch.float64)
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0.0, 0.05, generator=gen)
    return model


@pytest.mark.parametrize("options", [ModelOptions(), ModelOptions(
    mass="state", damping="state", gain="state", potential=True, mirror_symmetric=True)])
def test_save_load_round_trip_reproduces_dynamics(options: ModelOptions) -> None:
    model = _perturbed(options)
    blob = save_weights(model)
    assert blob[:8] != b"\x80\x04\x95" and b"pickle" not in blob[:200]  # safetensors, not pickle
    restored = load_weights(blob, expected_sha256=weights_sha256(blob))
    assert fingerprint(restored) == fingerprint(model)
    x = random_states(5, seed=1)
    u = torch.randn(5, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(2))
    torch.testing.assert_close(restored.f(x, u), model.f(x, u), rtol=0, atol=0)


def test_black_box_round_trip() -> None:
    bb = BlackBoxODE(n_inputs=2, hidden=16, dtype=torch.float64)
    with torch.no_grad():
        bb.net[-1].weight.normal_(0.0, 0.1, generator=torch.Generator().manual_seed(3))
    back = load_weights(save_weights(bb))
    x = random_states(3, seed=4)
    torch.testing.assert_close(back.f(x, torch.zeros(3, 2, dtype=torch.float64)),
                               bb.f(x, torch.zeros(3, 2, dtype=torch.float64)))


def test_tampered_or_foreign_checkpoints_are_refused() -> None:
    model = _perturbed()
    blob = save_weights(model)
    digest = weights_sha256(blob)
    tampered = bytearray(blob)
    tampered[-1] ^= 0xFF
    with pytest.raises(CheckpointError, match="sha256"):
        load_weights(bytes(tampered), expected_sha256=digest)
    other = PortHamiltonianSE3(make_nominal(gravity=True), ModelOptions(gain_rows=(0, 1, 5)),
                               dtype=torch.float64)
    with pytest.raises(CheckpointError, match="fingerprint"):
        load_weights(blob, into=other)
    with pytest.raises(CheckpointError):
        load_weights(b"\x00" * 4)
    with pytest.raises(CheckpointError):
        load_weights((10).to_bytes(8, "little") + b"not json!!")


def test_stability_check_flags_stiff_damping_and_passes_nominal() -> None:
    good = check_stability(PortHamiltonianSE3(make_nominal()), dt=0.05)
    assert good.ok and good.finite_rollouts and good.max_orthogonality_error < 1e-4
    assert good.damping_rate == pytest.approx(20.0, rel=1e-4)
    stiff = PortHamiltonianSE3(make_nominal(), ModelOptions(max_damping_rate=None))
    with torch.no_grad():
        stiff.damping_term.raw[2].fill_(1.0)  # M^-1 D_vy = 20 e^2 = 148 1/s
    bad = check_stability(stiff, dt=0.05)
    assert not bad.ok and any("RK4 limit" in r for r in bad.reasons)
    broken = PortHamiltonianSE3(make_nominal())
    with torch.no_grad():
        broken.gain_term.raw[0] = float("nan")
    assert "non-finite parameters" in check_stability(broken, dt=0.05).reasons


def test_adapter_satisfies_contract_and_matches_model() -> None:
    model = _perturbed()
    adapter = HamiltonianAdapter(model, version="v1")
    assert isinstance(adapter, HamiltonianModelLike)
    R = rot_z(torch.tensor(0.3, dtype=torch.float64)).numpy()
    t = adapter.terms(np.array([1.0, 2.0, 0.0]), R, np.array([0.5, 0, 0, 0, 0, 0.2]))
    assert isinstance(t, ModelTerms) and t.M.dtype == np.float64 and t.n_inputs == 2
    with torch.no_grad():
        terms = model.prepare()
    np.testing.assert_allclose(t.M, terms.M.numpy(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(t.D, terms.D.numpy(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(t.g, terms.g.numpy(), rtol=0, atol=1e-12)
    np.testing.assert_allclose(t.dV_dp, [0.0, 0.0, 16.0 * 9.81])
    assert np.all(np.linalg.eigvalsh(t.M) > 0) and np.allclose(t.M, t.M.T)
    t.M[0, 0] = -1.0  # callers cannot corrupt the cache
    assert adapter.terms(np.zeros(3), np.eye(3), np.zeros(6)).M[0, 0] > 0
    with pytest.raises(ValueError, match="expected p"):
        adapter.terms(np.zeros(2), np.eye(3), np.zeros(6))


def test_adapter_serves_constant_terms_without_evaluating_the_model(monkeypatch) -> None:
    model = PortHamiltonianSE3(make_nominal())
    adapter = HamiltonianAdapter(model)
    expected = adapter.terms(np.zeros(3), np.eye(3), np.zeros(6))

    def forbidden(*args, **kwargs):
        raise AssertionError("constant terms must come from the cache")

    for name in ("mass_factor", "raw_damping", "bound_damping", "gain", "potential_gradient"):
        monkeypatch.setattr(model, name, forbidden)
    t = adapter.terms(np.array([1.0, 2.0, 0.0]), np.eye(3), np.array([0.5, 0, 0, 0, 0, 0.2]))
    np.testing.assert_array_equal(t.D, expected.D)
    np.testing.assert_array_equal(t.g, expected.g)


def test_adapter_bounds_damping_like_the_model_where_the_bound_acts() -> None:
    model = PortHamiltonianSE3(make_nominal(), ModelOptions(damping="state"), dtype=torch.float64)
    with torch.no_grad():
        model.damping_term.raw[2].fill_(1.0)  # M^-1 D_vy = 20 e^2 = 148 1/s: far above the 50 1/s bound
    adapter = HamiltonianAdapter(model)
    x = random_states(1, seed=3)[0]
    t = adapter.terms(x[:3].numpy(), x[3:12].reshape(3, 3).numpy(), x[12:].numpy())
    with torch.no_grad():
        L = model.mass_factor()
        raw = model.raw_damping(x[:12], (L @ L.T) @ x[12:])
        power = model.bound_damping(raw, L)              # what training uses (power iteration)
        rho = model.damping_rate(torch.as_tensor(t.D), L, exact=True)
    assert float(rho) < model.options.max_damping_rate
    assert not np.allclose(t.D, raw.numpy())                 # the bound acted
    np.testing.assert_allclose(t.D, power.numpy(), rtol=1e-6, atol=1e-9)


def test_adapter_state_dependent_terms_match_model() -> None:
    opts = ModelOptions(mass="state", damping="state", gain="state", potential=True)
    model = _perturbed(opts, seed=5)
    adapter = HamiltonianAdapter(model)
    x = random_states(1, seed=6)[0]
    t = adapter.terms(x[:3].numpy(), x[3:12].reshape(3, 3).numpy(), x[12:].numpy())
    q = x[:12].clone().requires_grad_(True)
    dV = torch.autograd.grad(model.potential(q), q)[0]
    np.testing.assert_allclose(t.dV_dp, dV[:3].numpy(), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(t.dV_dR.reshape(9), dV[3:].numpy(), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(t.M, model.mass(x[:12]).detach().numpy(), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(t.g, model.gain(x[:12]).detach().numpy(), rtol=1e-12, atol=1e-12)
