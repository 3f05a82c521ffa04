"""The memory estimate of a training pass and the chunk plan the budget decides."""

from __future__ import annotations

import math
import sys

import pytest
import torch

from dlfo.model.bench import measure_pass_mb
from dlfo.model.fitting import FitParams, fit, make_segments, plan_for
from dlfo.model.hamiltonian import ModelOptions, PortHamiltonianSE3
from dlfo.model.integrate import IntegratorParams, rollout
from dlfo.model.memory import CHUNKED_SLACK, FIXED_MB, estimate_pass_mb, network_units, plan_chunks
from dlfo.model.synthetic import make_dataset
from dlfo.physics.nominal import make_nominal


def test_estimate_grows_with_the_batch_shape_and_the_networks() -> None:
    base = estimate_pass_mb(1000, 10, 40)
    assert base > FIXED_MB
    assert estimate_pass_mb(2000, 10, 40) - FIXED_MB == pytest.approx(2 * (base - FIXED_MB))
    assert estimate_pass_mb(1000, 10, 80) > base and estimate_pass_mb(1000, 10, 40, plane=True) > base
    assert estimate_pass_mb(1000, 10, 40, dtype_bytes=8) - FIXED_MB == pytest.approx(2 * (base - FIXED_MB))
    assert estimate_pass_mb(1000, 10, 40, network=100) > base
    assert network_units(PortHamiltonianSE3(make_nominal())) == 0
    assert network_units(PortHamiltonianSE3(make_nominal(), ModelOptions(damping="state"))) > 0


def test_budget_decides_the_number_of_chunks() -> None:
    """One pass when the estimate fits; otherwise the fewest equal chunks whose estimate
    (times the chunked slack) fits; at least one window per chunk."""
    windows, steps, points = 3872, 10, 40
    whole = estimate_pass_mb(windows, steps, points)
    one = plan_chunks(windows, steps, points, whole)
    assert (one.chunks, one.windows_per_chunk, one.chunk_estimate_mb) == (1, windows, whole)
    last = 1
    for budget in sorted((whole * 0.9, whole / 2, whole / 4, whole / 10, 1.5 * FIXED_MB), reverse=True):
        plan = plan_chunks(windows, steps, points, budget)
        assert plan.chunks >= max(2, last)  # a smaller budget never takes fewer chunks
        last = plan.chunks
        assert plan.chunk_estimate_mb <= budget
        assert (plan.chunks - 1) * plan.windows_per_chunk < windows <= plan.chunks * plan.windows_per_chunk
        assert plan.windows_per_chunk - (windows - (plan.chunks - 1) * plan.windows_per_chunk) < plan.chunks
        # one chunk fewer would not fit: its pieces hold at least ceil(windows / (n - 1)) windows
        bigger = math.ceil(windows / (plan.chunks - 1)) if plan.chunks > 1 else windows
        per_window = (whole - FIXED_MB) / windows
        assert FIXED_MB + CHUNKED_SLACK * per_window * bigger > budget
    tiny = plan_chunks(windows, steps, points, 1.0)
    assert (tiny.chunks, tiny.windows_per_chunk) == (windows, 1)


def test_fit_chunks_as_planned_and_trains_in_one_pass_under_the_default_budget() -> None:
    data = make_dataset(n_traj=3, n_steps=30, n_points=8, seed=1)
    model = PortHamiltonianSE3(make_nominal())
    params = FitParams(iterations=2, device="cpu")
    assert fit(model, data, params).chunks == 1
    seg = make_segments(data, params)
    whole = plan_for(model, seg, params, IntegratorParams()).estimate_mb
    small = FitParams(iterations=2, device="cpu", memory_budget_mb=0.95 * whole)
    plan = plan_for(model, seg, small, IntegratorParams())
    assert plan.chunks > 1
    res = fit(model, data, small)
    assert res.chunks == plan.chunks and res.memory_estimate_mb == pytest.approx(plan.chunk_estimate_mb)


def test_written_out_rk4_is_torchdiffeqs(monkeypatch: pytest.MonkeyPatch) -> None:
    """Rollouts step RK4 themselves: the same states and gradients as ``odeint``'s rk4."""
    from torchdiffeq import odeint

    import dlfo.model.integrate as integrate

    def via_odeint(func, xs, h, n):
        t = torch.tensor([0.0, h * n], dtype=xs.dtype)
        return odeint(func, xs, t, method="rk4", options={"step_size": h})[-1]

    data = make_dataset(n_traj=2, n_steps=12, n_points=4, seed=3)
    x0 = torch.as_tensor(data.states[:, 0], dtype=torch.float64)
    u = torch.as_tensor(data.u, dtype=torch.float64)
    out = []
    for patch in (False, True):
        if patch:
            monkeypatch.setattr(integrate, "_rk4_steps", via_odeint)
        for params in (IntegratorParams(), IntegratorParams(substeps=3), IntegratorParams(damping="implicit")):
            torch.manual_seed(0)  # the same network weights
            model = PortHamiltonianSE3(make_nominal(), ModelOptions(damping="state"), dtype=torch.float64)
            X = rollout(model, x0, u, data.dt, params)
            X.square().sum().backward()
            out.append((X.detach(), [p.grad for p in model.parameters() if p.grad is not None]))
    for (xa, ga), (xb, gb) in zip(out[:3], out[3:], strict=True):
        torch.testing.assert_close(xa, xb, rtol=1e-12, atol=1e-12)
        for a, b in zip(ga, gb, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="peak resident size from /proc")
def test_estimate_covers_the_measured_peak_of_one_pass() -> None:
    """Calibration: a fresh process's peak over one iteration stays under the estimate
    (with room: the allocator's pages vary) and the plan is the one fit() uses."""
    got = measure_pass_mb(8, 120, 40)
    assert got["chunks"] == 1
    assert 0.3 * got["estimate_mb"] < got["peak_mb"] <= 1.3 * got["estimate_mb"]
