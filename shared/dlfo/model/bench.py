"""Benchmark of the model core: one training iteration, f throughput, a full training run.

``run_bench()`` builds a synthetic dataset of the paper's shape ((D, N, M, dt) =
(32, 250, 40, 0.05), 1.38x mass, 2.5x forward damping, 1 cm noise, 7.5 % outliers), then
measures with the default training settings. A trajectory-step is one RK4 step of one
window (or trajectory). ``iter_s`` is one pass over the whole batch; ``iter_chunked_s`` the
same gradient accumulated over chunks of ``chunk_windows`` windows, as :func:`fit` runs it
(memory bounded by one chunk; each chunk adds a rollout's fixed per-operation cost).
"""

from __future__ import annotations

import time

import numpy as np
import torch

from dlfo.model.adapter import HamiltonianAdapter
from dlfo.model.fitting import FitParams, Segments, batch_loss, fit, make_segments, resolve_device
from dlfo.model.hamiltonian import PortHamiltonianSE3
from dlfo.model.integrate import IntegratorParams
from dlfo.model.nominal import make_nominal
from dlfo.model.open_loop import open_loop_error
from dlfo.model.synthetic import make_dataset, perturbed_truth

#: Untimed warm-up iterations (the allocator settles), timed iterations, timed f calls.
ITER_WARMUP, ITER_REPEATS, F_REPEATS = 3, 3, 20
#: States in the batched f benchmark.
F_BATCH = 1024
#: Held-out trajectories evaluated after training.
HELD_OUT_TRAJECTORIES = 8


def _time_iteration(model: PortHamiltonianSE3, data, params: FitParams, chunk_windows: int | None = None
                    ) -> tuple[float, float, float, int, int]:
    """(forward s, backward s, cold iteration s, trajectory-steps, chunks) of one training
    iteration, its gradient accumulated over chunks of ``chunk_windows`` (None: one pass)."""
    device = resolve_device(params.device)
    model.to(device=device, dtype=torch.float32)
    batch = make_segments(data, params, device, torch.float32)
    whole = batch.batch() if isinstance(batch, Segments) else batch  # one pass: cut once, outside the timing
    integ = IntegratorParams()
    fwd, bwd = [], []
    n_chunks = 0
    for _rep in range(ITER_WARMUP + ITER_REPEATS):
        model.zero_grad(set_to_none=True)
        t_f = t_b = 0.0
        t0 = time.perf_counter()
        # as fit() runs it: each chunk's windows cut when it is reached (counted as forward time)
        pieces = batch.chunks(chunk_windows) if chunk_windows is not None else [whole]
        n_chunks = 0
        for chunk in pieces:
            n_chunks += 1
            loss, _ = batch_loss(model, chunk, data.dt, params, integ, chunk.size / batch.size)
            if device.type == "cuda":
                torch.cuda.synchronize()
            t1 = time.perf_counter()
            loss.backward()
            if device.type == "cuda":
                torch.cuda.synchronize()
            t_f, t_b = t_f + t1 - t0, t_b + time.perf_counter() - t1
            t0 = time.perf_counter()
        fwd.append(t_f)
        bwd.append(t_b)
    cold = fwd[0] + bwd[0]
    steps = int(batch.size * (batch.window if isinstance(batch, Segments) else batch.u.shape[1]))
    return min(fwd[ITER_WARMUP:]), min(bwd[ITER_WARMUP:]), cold, steps, n_chunks


def _time_f(model: PortHamiltonianSE3, seed: int) -> float:
    gen = torch.Generator().manual_seed(seed)
    x = torch.zeros(F_BATCH, 18)
    x[:, 3:12] = torch.eye(3).reshape(9)
    x[:, 12:] = torch.randn(F_BATCH, 6, generator=gen)
    u = torch.randn(F_BATCH, 2, generator=gen)
    device = next(model.parameters()).device
    x, u = x.to(device), u.to(device)
    with torch.no_grad():
        model.f(x, u)
        t0 = time.perf_counter()
        for _ in range(F_REPEATS):
            model.f(x, u)
        if device.type == "cuda":
            torch.cuda.synchronize()
    return (time.perf_counter() - t0) / F_REPEATS * 1e3


def _time_adapter(model: PortHamiltonianSE3, calls: int = 2000) -> float:
    adapter = HamiltonianAdapter(model.cpu())
    p, R, z = np.zeros(3), np.eye(3), np.zeros(6)
    t0 = time.perf_counter()
    for _ in range(calls):
        adapter.terms(p, R, z)
    return (time.perf_counter() - t0) / calls * 1e3


def run_bench(n_traj: int = 32, n_steps: int = 250, n_points: int = 40, dt: float = 0.05,
              threads: int = 2, seed: int = 0, device: str = "auto", full_training: bool = True
              ) -> dict[str, float | int | str]:
    """Measure and return one flat dict (see the module docstring for the setting)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        truth = perturbed_truth()
        data = make_dataset(truth, n_traj, n_steps, n_points, dt, seed=seed)
        params = FitParams(device=device)
        model = PortHamiltonianSE3(make_nominal())
        fwd, bwd, cold, steps, _ = _time_iteration(model, data, params)
        iter_s = fwd + bwd
        c_fwd, c_bwd, _, _, n_chunks = _time_iteration(model, data, params, params.chunk_windows)
        out: dict[str, float | int | str] = {
            "device": str(resolve_device(device)), "threads": threads,
            "scheme": params.scheme, "window": params.window, "stride": params.stride,
            "traj_steps_per_iter": steps, "iter_s": iter_s, "forward_s": fwd,
            "backward_s": bwd, "cold_iter_s": cold, "traj_steps_per_s": steps / iter_s,
            # what fit() runs: the same gradient, accumulated over chunks (bounded memory)
            "chunk_windows": params.chunk_windows, "chunks": n_chunks, "iter_chunked_s": c_fwd + c_bwd,
            "chunked_over_one_pass": (c_fwd + c_bwd) / iter_s,
            "f_eval_1024_ms": _time_f(model, seed),
            "adapter_terms_ms": _time_adapter(PortHamiltonianSE3(make_nominal())),
        }
        if full_training:
            out.update(_full_training(data, truth, params, seed))
        return out
    finally:
        torch.set_num_threads(previous)


def _full_training(data, truth, params: FitParams, seed: int) -> dict[str, float | int]:
    test = make_dataset(truth, HELD_OUT_TRAJECTORIES, data.n_steps, 8, data.dt, seed=seed + 1)
    model = PortHamiltonianSE3(make_nominal())
    nominal_err = open_loop_error(model, test.states, test.u, test.dt)["mean_m"]
    t0 = time.perf_counter()
    result = fit(model, data, params)
    wall = time.perf_counter() - t0
    err = open_loop_error(model, test.states, test.u, test.dt)["mean_m"]
    with torch.no_grad():
        true_id = PortHamiltonianSE3(truth, dtype=torch.float64).identifiable()
    def rel(name: str, r: int, c: int) -> float:
        return float(abs(result.identifiable[name][r, c] / float(true_id[name][r, c]) - 1.0))

    return {
        "train_paper_dataset_s": wall, "train_iterations": result.iterations,
        "train_diverged": int(result.diverged), "final_loss": result.losses[-1],
        "heldout_2s_error_m": err, "nominal_2s_error_m": nominal_err,
        "improvement_over_nominal": nominal_err / err,
        "rel_err_Minv_g_vx": max(rel("Minv_g", 0, 0), rel("Minv_g", 0, 1)),
        "rel_err_Minv_g_wz": max(rel("Minv_g", 5, 0), rel("Minv_g", 5, 1)),
        "rel_err_Minv_D_vx": rel("Minv_D", 0, 0), "rel_err_Minv_D_wz": rel("Minv_D", 5, 5),
    }
