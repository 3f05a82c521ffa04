"""Learning recovers a known port-Hamiltonian system from correspondences."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dlfo.model.blackbox import BlackBoxODE
from dlfo.model.data import TrajectorySet
from dlfo.model.fitting import FitError, FitParams, fit, make_batch, make_segments, plan_for
from dlfo.model.hamiltonian import ModelOptions, PortHamiltonianSE3
from dlfo.model.integrate import IntegratorParams
from dlfo.model.odometry import odometry_states
from dlfo.model.open_loop import open_loop_error
from dlfo.model.synthetic import make_dataset, perturbed_truth
from dlfo.physics.nominal import make_nominal

#: Identifiable entries compared with the truth: (row, column) of M^-1 g and of M^-1 D.
GAIN_ENTRIES = [(0, 0), (0, 1), (5, 0), (5, 1)]
DAMPING_ENTRIES = [(0, 0), (5, 5)]


@pytest.fixture(scope="module")
def dataset():
    """1.38x mass and 2.5x forward damping; 1 cm noise, 7.5 % outliers, 5 % missing pairs."""
    data = make_dataset(perturbed_truth(1.38, 2.5), n_traj=12, n_steps=100, n_points=20,
                        seed=0, noise_std_m=0.01, outlier_fraction=0.075, missing_fraction=0.05)
    return data.select(slice(0, 8)), data.select(slice(8, 12))


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_learning_recovers_identifiable_terms_and_prediction(dataset) -> None:
    train_set, test_set = dataset
    truth = PortHamiltonianSE3(perturbed_truth(1.38, 2.5), dtype=torch.float64).identifiable()
    model = PortHamiltonianSE3(make_nominal())
    nominal_err = open_loop_error(model, test_set.states, test_set.u, test_set.dt)["mean_m"]
    result = fit(model, train_set, FitParams(iterations=150))
    assert not result.diverged
    assert result.losses[-1] < 0.6 * result.losses[0]  # the rest is noise and outliers
    learned = result.identifiable
    for name, entries in (("Minv_g", GAIN_ENTRIES), ("Minv_D", DAMPING_ENTRIES)):
        want = truth[name].detach().numpy()
        for r, c in entries:
            rel = abs(learned[name][r, c] - want[r, c]) / abs(want[r, c])
            assert rel < 0.10, (name, r, c, learned[name][r, c], want[r, c])
    err = open_loop_error(model, test_set.states, test_set.u, test_set.dt)["mean_m"]
    assert err * 10.0 <= nominal_err, (err, nominal_err)


@pytest.mark.parametrize("seed", range(5))
def test_default_training_stays_finite(seed: int) -> None:
    data = make_dataset(n_traj=3, n_steps=40, n_points=12, seed=100 + seed)
    model = PortHamiltonianSE3(make_nominal())
    result = fit(model, data, FitParams(iterations=25))
    assert not result.diverged and result.iterations == 25
    assert all(math.isfinite(v) for v in result.losses)
    assert all(torch.isfinite(p).all() for p in model.parameters())
    assert result.losses[-1] < result.losses[0]


def test_paper_rollout_scheme_improves_on_nominal(dataset) -> None:
    train_set, test_set = dataset
    model = PortHamiltonianSE3(make_nominal())
    before = open_loop_error(model, test_set.states, test_set.u, test_set.dt)["mean_m"]
    sub = train_set.select(slice(0, 4))
    short = TrajectorySet(u=sub.u[:, :50], src=sub.src[:, :50], dst=sub.dst[:, :50],
                          mask=sub.mask[:, :50], dt=sub.dt, x0=sub.x0)
    result = fit(model, short, FitParams(scheme="rollout", iterations=20))
    after = open_loop_error(model, test_set.states, test_set.u, test_set.dt)["mean_m"]
    assert not result.diverged
    assert after < 0.5 * before


def test_state_supervised_and_black_box_baselines_train(dataset) -> None:
    train_set, test_set = dataset
    small = train_set.select(slice(0, 3))
    ph = PortHamiltonianSE3(make_nominal())
    res = fit(ph, small, FitParams(supervision="state", initial_state="true", iterations=40))
    assert res.losses[-1] < 0.2 * res.losses[0]
    bb = BlackBoxODE(n_inputs=2, hidden=32)
    res_bb = fit(bb, small, FitParams(iterations=20, lr=0.003))
    assert not res_bb.diverged and res_bb.losses[-1] < res_bb.losses[0]
    assert math.isfinite(open_loop_error(bb, test_set.states, test_set.u, test_set.dt)["mean_m"])


def test_odometry_recovers_true_states_from_exact_pairs() -> None:
    data = make_dataset(n_traj=2, n_steps=30, n_points=15, seed=3, noise_std_m=0.0,
                        outlier_fraction=0.0)
    t = data.to_torch()
    est = odometry_states(t.src, t.dst, t.mask, t.dt, t.x0)
    torch.testing.assert_close(est[..., :12], t.states[..., :12], rtol=0, atol=1e-9)
    # twists by central differences: the error follows the (piecewise constant) acceleration
    err = est[:, 1:-1, 12:] - t.states[:, 1:-1, 12:]
    assert err.abs().max() < 0.15 and err.square().mean().sqrt() < 0.03


def _true_motion(states: np.ndarray) -> np.ndarray:
    """Delta T_n = T_n^-1 T_{n+1} (D, N, 4, 4) of true states (D, N + 1, 18)."""
    D, N1 = states.shape[:2]
    T = np.tile(np.eye(4), (D, N1, 1, 1))
    T[..., :3, :3], T[..., :3, 3] = states[..., 3:12].reshape(D, N1, 3, 3), states[..., :3]
    return np.linalg.inv(T[:, :-1]) @ T[:, 1:]


def test_odometry_takes_the_registration_motion_where_the_data_carry_it() -> None:
    """Window starts chain the registration's relative poses where given (exact here),
    fall back to the fit of the correspondences where a motion is NaN, and ignore the
    motion with odometry="pairs"."""
    noisy = make_dataset(n_traj=2, n_steps=30, n_points=15, seed=3, noise_std_m=0.05, outlier_fraction=0.3)
    motion = _true_motion(noisy.states)
    t = noisy.to_torch()
    fitted = odometry_states(t.src, t.dst, t.mask, t.dt, t.x0)
    given = odometry_states(t.src, t.dst, t.mask, t.dt, t.x0, torch.as_tensor(motion))
    torch.testing.assert_close(given[..., :12], t.states[..., :12], rtol=0, atol=1e-9)
    assert (fitted[..., :3] - t.states[..., :3]).abs().max() > 1e-3  # the noisy fit is worse
    none = odometry_states(t.src, t.dst, t.mask, t.dt, t.x0, torch.full_like(torch.as_tensor(motion), np.nan))
    torch.testing.assert_close(none, fitted, rtol=0, atol=0)
    # through the data set and the fitting parameters
    noisy.motion = motion
    data = TrajectorySet(**noisy.arrays(), dt=noisy.dt)
    assert data.motion is not None and data.select(slice(0, 1)).motion.shape == (1, 30, 4, 4)
    x0_reg = make_batch(data, FitParams(window=10, stride=10)).x0
    x0_pairs = make_batch(data, FitParams(window=10, stride=10, odometry="pairs")).x0
    truth_x0 = t.states[:, [0, 10, 20], :12].flatten(0, 1)
    torch.testing.assert_close(x0_reg[:, :12], truth_x0, rtol=0, atol=1e-9)
    assert x0_pairs.shape != x0_reg.shape or (x0_pairs[:, :3] - x0_reg[:, :3]).abs().max() > 1e-3
    with pytest.raises(ValueError, match="TrajectorySet.motion must be"):
        TrajectorySet(**noisy.arrays() | {"motion": motion[:, :5]}, dt=noisy.dt)


def test_windows_weight_each_pair_once_and_bad_settings_raise() -> None:
    data = make_dataset(n_traj=2, n_steps=20, n_points=5, seed=4)
    batch = make_batch(data, FitParams(window=10, stride=5))
    assert batch.x0.shape == (2 * 3, 18) and batch.src.shape == (6, 10, 5, 3)
    assert batch.weight == pytest.approx(2 * 20 / (6 * 10))
    broken = make_dataset(n_traj=2, n_steps=20, n_points=5, seed=4)
    broken.dst[0, 5] += 3.0  # a failed registration: a 60 m/s jump
    kept = make_batch(broken, FitParams(window=10, stride=5))
    assert kept.x0.shape[0] < 6 and kept.x0[:, 12:15].norm(dim=-1).max() <= 5.0
    with pytest.raises(FitError, match="normals"):
        make_batch(data, FitParams(residual="plane"))
    with pytest.raises(FitError, match="window"):
        make_batch(data, FitParams(window=30))
    model = PortHamiltonianSE3(make_nominal(), ModelOptions(max_damping_rate=80.0))
    with pytest.raises(FitError, match="RK4 limit"):
        fit(model, data, FitParams(iterations=1))
    with pytest.raises(ValueError):
        FitParams(scheme="adjoint_rollout")
    np.testing.assert_equal(data.u.shape, (2, 20, 2))


def test_point_to_plane_training_improves_prediction() -> None:
    data = make_dataset(n_traj=5, n_steps=60, n_points=15, seed=7, with_normals=True)
    train_set, test_set = data.select(slice(0, 3)), data.select(slice(3, 5))
    model = PortHamiltonianSE3(make_nominal())
    before = open_loop_error(model, test_set.states, test_set.u, test_set.dt)["mean_m"]
    result = fit(model, train_set, FitParams(residual="plane", iterations=100))
    after = open_loop_error(model, test_set.states, test_set.u, test_set.dt)["mean_m"]
    assert not result.diverged and after < 0.3 * before


@pytest.mark.parametrize(("options", "integrator"), [
    (ModelOptions(mass="state", damping="state", gain="state", potential=True), None),
    (ModelOptions(mirror_symmetric=True, block_diagonal_mass=True, gauge="mass"),
     IntegratorParams(damping="implicit")),
])
def test_training_runs_for_structured_and_state_dependent_models(options, integrator) -> None:
    data = make_dataset(n_traj=2, n_steps=20, n_points=20, seed=9)
    model = PortHamiltonianSE3(make_nominal(), options)
    result = fit(model, data, FitParams(iterations=6), integrator)
    assert not result.diverged and result.losses[-1] < result.losses[0]
    assert all(torch.isfinite(p).all() for p in model.parameters())


@pytest.mark.parametrize(("scheme", "gain"), [("multiple_shooting", "constant"), ("multiple_shooting", "state"),
                                              ("rollout", "state")])
def test_chunked_gradient_is_the_full_batch_gradient(scheme: str, gain: str) -> None:
    """A memory budget too small for one pass accumulates the gradient over chunks of the
    batch and takes the very steps of one full-batch pass: same losses, same parameters
    (float64)."""
    data = make_dataset(n_traj=5, n_steps=30, n_points=10, seed=7)
    settings = dict(scheme=scheme, window=6, stride=3, iterations=4, dtype="float64", device="cpu", g_l1=0.1)
    full_batch = make_batch(data, FitParams(**settings))
    per_chunk = 8 if scheme == "multiple_shooting" else 2
    probe = PortHamiltonianSE3(make_nominal(), ModelOptions(gain=gain), dtype=torch.float64)
    budget = _budget_for(probe, full_batch, FitParams(**settings), per_chunk)
    plan = plan_for(probe, full_batch, FitParams(**settings, memory_budget_mb=budget), IntegratorParams(),
                    torch.float64)
    assert plan.chunks >= 2 and full_batch.size % plan.windows_per_chunk != 0  # uneven pieces
    results = []
    for budget_mb in (1e6, budget):
        torch.manual_seed(3)
        model = PortHamiltonianSE3(make_nominal(), ModelOptions(gain=gain), dtype=torch.float64)
        res = fit(model, data, FitParams(**settings, memory_budget_mb=budget_mb))
        results.append((res.losses, [p.detach().clone() for p in model.parameters()], res.chunks))
    (loss_a, params_a, chunks_a), (loss_b, params_b, chunks_b) = results
    assert (chunks_a, chunks_b) == (1, plan.chunks)
    assert len(loss_a) == 4 and np.allclose(loss_a, loss_b, rtol=1e-10, atol=0.0)
    assert loss_a[-1] != loss_a[0]  # the parameters moved
    for a, b in zip(params_a, params_b, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12)


def _budget_for(model, batch, params: FitParams, windows: int) -> float:
    """A budget under which :func:`plan_for` cuts chunks of ``windows`` windows."""
    from dlfo.model.memory import CHUNKED_SLACK, FIXED_MB

    whole = plan_for(model, batch, params, IntegratorParams(), torch.float64).estimate_mb
    per_window = (whole - FIXED_MB) / batch.size
    return FIXED_MB + CHUNKED_SLACK * per_window * (windows + 0.5)


def test_one_pass_gradient_matches_the_chunked_gradient_of_one_iteration() -> None:
    """One iteration's loss and gradient, one pass against 5 chunks (float64, tight)."""
    from dlfo.model.fitting import prepared_batch, run_pass
    from dlfo.model.memory import ChunkPlan

    data = make_dataset(n_traj=3, n_steps=40, n_points=12, seed=4)
    params = FitParams(window=8, stride=2, dtype="float64", device="cpu", g_l1=0.05)
    seg = make_segments(data, params, dtype=torch.float64)
    model = PortHamiltonianSE3(make_nominal(), ModelOptions(damping="state"), dtype=torch.float64)
    out = []
    for n in (1, 5):
        size = -(-seg.size // n)
        plan = ChunkPlan(seg.size, -(-seg.size // size), size, 0.0, 0.0, 0.0)
        model.zero_grad(set_to_none=True)
        loss = run_pass(model, prepared_batch(seg, plan), plan, data.dt, params, IntegratorParams())
        out.append((float(loss), [p.grad.clone() for p in model.parameters() if p.grad is not None]))
    (la, ga), (lb, gb) = out
    assert la == pytest.approx(lb, rel=1e-12)
    assert len(ga) == len(gb) > 0
    for a, b in zip(ga, gb, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-13)


def test_windows_cut_chunk_by_chunk_are_the_whole_batch() -> None:
    """The multiple-shooting windows cut on demand (what fit() trains on, chunk by chunk)
    are the data's own slices, in the full batch's order, with unknown-input windows left out."""
    import dataclasses

    data = make_dataset(n_traj=3, n_steps=24, n_points=6, seed=2)
    u_mask = np.ones((3, 24), bool)
    u_mask[1, 9] = False  # an input lost on the way
    data = dataclasses.replace(data, u_mask=u_mask)
    seg = make_segments(data, FitParams(window=6, stride=2, initial_state="true"))
    whole = seg.batch()
    assert seg.size == whole.size == 3 * 10 - 3  # windows starting at 4, 6, 8 of trajectory 1 cross step 9
    for j in range(seg.size):
        d, a = int(seg.traj[j]), int(seg.start[j])
        assert not (d == 1 and a <= 9 < a + 6)
        np.testing.assert_array_equal(whole.src[j].numpy(), data.src[d, a:a + 6])
        np.testing.assert_array_equal(whole.dst[j].numpy(), data.dst[d, a:a + 6])
        np.testing.assert_array_equal(whole.u[j].numpy(), data.u[d, a:a + 6])
        np.testing.assert_array_equal(whole.states[j].numpy(), data.states[d, a:a + 7])
        np.testing.assert_array_equal(whole.x0[j].numpy(), data.states[d, a])
    pieces = list(seg.chunks(4))
    assert [p.size for p in pieces] == [4] * 6 + [3]
    for name in ("x0", "u", "src", "dst", "mask", "states"):
        torch.testing.assert_close(torch.cat([getattr(p, name) for p in pieces]), getattr(whole, name), rtol=0, atol=0)
    assert all(p.weight == whole.weight == pytest.approx(3 * 24 / (27 * 6)) for p in pieces)
