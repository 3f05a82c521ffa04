"""Structure options (gauge pin, mirror tying, block structure) and integrator options."""

from __future__ import annotations

import pytest
import torch

from dlfo.model.hamiltonian import ModelOptions, PortHamiltonianSE3
from dlfo.model.integrate import IntegratorParams, rollout
from dlfo.physics.nominal import make_nominal

from ._helpers import random_states

F64 = torch.float64


def _randomise(model: torch.nn.Module, seed: int, std: float = 0.1) -> None:
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0.0, std, generator=gen)


def test_gauge_pins_keep_mass_at_nominal() -> None:
    Mbar = torch.tensor(make_nominal().mass, dtype=F64)
    vx = PortHamiltonianSE3(make_nominal(), ModelOptions(gauge="mass_vx"), dtype=F64)
    _randomise(vx, 0)
    M = vx.mass()
    assert M[0, 0] == Mbar[0, 0] and not torch.allclose(M, Mbar)
    fixed = PortHamiltonianSE3(make_nominal(), ModelOptions(gauge="mass"), dtype=F64)
    assert fixed.mass_term.raw is None and fixed.mass_term.net is None
    _randomise(fixed, 1)
    torch.testing.assert_close(fixed.mass(), Mbar, rtol=0, atol=1e-12)
    free = PortHamiltonianSE3(make_nominal(), ModelOptions(gauge="none"), dtype=F64)
    _randomise(free, 2)
    assert free.mass()[0, 0] != Mbar[0, 0]


def test_mirror_symmetry_ties_gain_and_removes_parity_couplings() -> None:
    opts = ModelOptions(mirror_symmetric=True, gain_rows=(0, 1, 5), gauge="none")
    model = PortHamiltonianSE3(make_nominal(), opts, dtype=F64)
    _randomise(model, 3)
    g = model.gain()
    assert g[0, 0] == g[0, 1] and g[5, 0] == -g[5, 1] and g[1, 0] == -g[1, 1]
    assert g[5, 1] != torch.tensor(make_nominal().gain)[5, 1]
    even, odd = [0, 2, 4], [1, 3, 5]
    for A in (model.mass(), model.raw_damping()):
        assert A[even][:, odd].abs().max() == 0 and A[odd][:, even].abs().max() == 0
        assert A[0, 2] != 0  # couplings inside a parity class remain learnable


def test_block_diagonal_mass_and_damping() -> None:
    opts = ModelOptions(block_diagonal_mass=True, block_diagonal_damping=True, gauge="none")
    model = PortHamiltonianSE3(make_nominal(), opts, dtype=F64)
    _randomise(model, 4)
    for A in (model.mass(), model.raw_damping()):
        assert A[:3, 3:].abs().max() == 0 and A[3:, :3].abs().max() == 0
        assert A[0, 1] != 0 and A[3, 5] != 0


def test_gain_row_mask_restricts_learned_rows() -> None:
    model = PortHamiltonianSE3(make_nominal(), dtype=F64)  # default rows v_x, omega_z
    _randomise(model, 5)
    g, gbar = model.gain(), torch.tensor(make_nominal().gain, dtype=F64)
    torch.testing.assert_close(g[1:5], gbar[1:5], rtol=0, atol=0)
    assert (g[[0, 5]] != gbar[[0, 5]]).all()


def test_rollout_over_any_batch_shape_matches_flat_batch() -> None:
    model = PortHamiltonianSE3(make_nominal(), dtype=F64)
    _randomise(model, 6, std=0.05)
    x0 = random_states(6, seed=7).reshape(2, 3, 18)
    u = torch.randn(2, 3, 5, 2, dtype=F64, generator=torch.Generator().manual_seed(8))
    with torch.no_grad():
        nd = rollout(model, x0, u, 0.05)
        flat = rollout(model, x0.reshape(6, 18), u.reshape(6, 5, 2), 0.05)
    assert nd.shape == (2, 3, 6, 18)
    torch.testing.assert_close(nd.reshape(6, 6, 18), flat, rtol=1e-12, atol=1e-12)


def test_adjoint_gradient_matches_direct_backprop() -> None:
    """The adjoint gives the continuous-time gradient: equal once the steps are fine."""
    model = PortHamiltonianSE3(make_nominal(), ModelOptions(gauge="none"), dtype=F64)
    _randomise(model, 9, std=0.05)
    x0 = random_states(3, seed=10, twist_scale=0.5)
    u = torch.randn(3, 4, 2, dtype=F64, generator=torch.Generator().manual_seed(11))
    grads = []
    for adjoint in (False, True):
        model.zero_grad()
        X = rollout(model, x0, u, 0.05, IntegratorParams(adjoint=adjoint, reproject="none",
                                                         substeps=8))
        X[..., :3].square().sum().backward()
        grads.append(torch.cat([p.grad.flatten() for p in model.parameters()]))
    torch.testing.assert_close(grads[1], grads[0], rtol=1e-4, atol=1e-7)


def test_adaptive_solver_agrees_with_fine_rk4() -> None:
    model = PortHamiltonianSE3(make_nominal(), dtype=F64)
    x0 = random_states(2, seed=12)
    u = torch.randn(2, 10, 2, dtype=F64, generator=torch.Generator().manual_seed(13))
    with torch.no_grad():
        rk4 = rollout(model, x0, u, 0.05, IntegratorParams(substeps=8))
        dopri = rollout(model, x0, u, 0.05,
                        IntegratorParams(method="dopri5", rtol=1e-9, atol=1e-11))
    torch.testing.assert_close(dopri, rk4, rtol=1e-6, atol=1e-6)


def test_nominal_structure_conflict_is_reported() -> None:
    import numpy as np
    M = np.array(make_nominal().mass)
    M[0, 4] = M[4, 0] = 0.5
    coupled = make_nominal().model_copy(update={"mass": M.tolist()})
    with pytest.raises(ValueError, match="violates"):
        PortHamiltonianSE3(coupled, ModelOptions(block_diagonal_mass=True))
    with pytest.raises(ValueError, match="two inputs"):
        PortHamiltonianSE3(make_nominal().model_copy(update={"gain": [[1.0]] * 6}),
                           ModelOptions(mirror_symmetric=True))
