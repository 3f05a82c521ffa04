"""Checkpoints saved by earlier releases load and reproduce their stored outputs exactly.

``fixtures/legacy_<case>.safetensors`` are float64 checkpoints written before M, D and g
became :class:`dlfo.model.terms.NominalResidual` modules (module names ``mass_raw``,
``mass_net.*``, ``Lbar_M``, ..., which stay the checkpoint format's tensor names);
``fixtures/reference_<case>.npz`` holds the vector fields, energies and rollouts those
weights gave then (same states and inputs as :func:`_inputs`). Loading must give the same
outputs to 1e-12 and saving again the same tensors under the same names.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load as st_load

from dlfo.geometry.tensor import rot_z
from dlfo.model.checkpoint import fingerprint, load_weights, save_weights
from dlfo.model.integrate import IntegratorParams, rollout

FIXTURES = Path(__file__).parent / "fixtures"
CASES = ("constant", "state_all", "mirror_gauge_mass", "state_mass_only")


def _metadata(blob: bytes) -> dict[str, str]:
    n = int.from_bytes(blob[:8], "little")
    return json.loads(blob[8:8 + n])["__metadata__"]


def _inputs() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """States x (5, 18), inputs u (5, 2) and an input sequence U (5, 4, 2), float64."""
    g = torch.Generator().manual_seed(3)
    n = 5
    x = torch.zeros(n, 18, dtype=torch.float64)
    x[:, :3] = torch.randn(n, 3, generator=g, dtype=torch.float64)
    x[:, 3:12] = rot_z(torch.randn(n, generator=g, dtype=torch.float64)).reshape(n, 9)
    x[:, 12:] = 0.5 * torch.randn(n, 6, generator=g, dtype=torch.float64)
    u = torch.randn(n, 2, generator=g, dtype=torch.float64)
    U = torch.randn(5, 4, 2, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    return x, u, U


def _outputs(m) -> dict[str, np.ndarray]:
    x, u, U = _inputs()
    out = {"f": m.f(x, u)}
    terms = m.prepare()
    xs = m.to_ode_state(x)
    out["ode_state"] = xs
    out["ode_rhs"] = m.ode_rhs(xs, u, terms)
    out["ode_rhs_nodamp"] = m.ode_rhs(xs, u, terms, include_damping=False)
    out["damp_exact"] = m.damp_exact(xs, 0.01, terms)
    out["hamiltonian"] = m.hamiltonian(x)
    for k, v in m.identifiable(x).items():
        out["identifiable_" + k] = v
    q = x[:, :12]
    out["mass"] = m.mass(q) if not m.constant_mass else m.mass()
    out["gain"] = m.gain(q)
    out["rollout"] = rollout(m, x, U, 0.05, IntegratorParams())
    return {k: v.detach().numpy() for k, v in out.items()}


@pytest.mark.parametrize("case", CASES)
def test_legacy_checkpoint_loads_and_reproduces_outputs(case: str) -> None:
    model = load_weights((FIXTURES / f"legacy_{case}.safetensors").read_bytes())
    ref = np.load(FIXTURES / f"reference_{case}.npz")
    got = _outputs(model)
    assert sorted(got) == sorted(ref.files)
    for key in ref.files:
        assert got[key].shape == ref[key].shape, key
        np.testing.assert_allclose(got[key], ref[key], rtol=0.0, atol=1e-12, err_msg=key)


@pytest.mark.parametrize("case", CASES)
def test_legacy_checkpoint_saves_back_to_the_same_bytes(case: str) -> None:
    blob = (FIXTURES / f"legacy_{case}.safetensors").read_bytes()
    model = load_weights(blob)
    assert any(k.startswith(("mass_term.", "damping_term.")) for k in model.state_dict())
    saved = save_weights(model)
    assert _metadata(saved) == _metadata(blob)  # same format, config and fingerprint
    old, new = st_load(blob), st_load(saved)
    assert sorted(new) == sorted(old)  # the format's tensor names
    assert all(torch.equal(new[k], old[k]) for k in old)
    again = load_weights(save_weights(model))
    assert fingerprint(again) == fingerprint(model)
    for (k, a), (k2, b) in zip(model.state_dict().items(), again.state_dict().items(), strict=False):
        assert k == k2
        assert torch.equal(a, b), k
