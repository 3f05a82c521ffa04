"""Benchmark of the model core: one training iteration, f throughput, a full training run.

``run_bench()`` builds a synthetic dataset of the paper's shape ((D, N, M, dt) =
(32, 250, 40, 0.05), 1.38x mass, 2.5x forward damping, 1 cm noise, 7.5 % outliers), then
measures with the default training settings. A trajectory-step is one RK4 step of one
window (or trajectory). ``iter_s`` is one pass over the whole batch. ``chunks`` is how many
pieces :func:`fit` splits it into under ``memory_budget_mb`` (1: one pass), with
``memory_estimate_mb`` the estimate of a pass over one piece and ``memory_measured_mb``
the peak one iteration adds to a fresh process (:func:`measure_pass_mb`).
``iter_chunked_s`` is the same gradient accumulated over ``forced_chunks`` chunks (a budget
of a quarter of the one-pass estimate, as on a small machine), ``chunked_over_one_pass``
its cost over ``iter_s`` (each chunk adds a rollout's fixed per-operation cost).
"""

from __future__ import annotations

import math
import time

import numpy as np
import torch

from dlfo.model.adapter import HamiltonianAdapter
from dlfo.model.fitting import (
    FitParams,
    Segments,
    batch_loss,
    fit,
    make_segments,
    plan_for,
    prepared_batch,
    resolve_device,
    run_pass,
)
from dlfo.model.hamiltonian import PortHamiltonianSE3
from dlfo.model.integrate import IntegratorParams
from dlfo.model.open_loop import open_loop_error
from dlfo.model.synthetic import make_dataset, perturbed_truth
from dlfo.physics.nominal import make_nominal

#: Untimed warm-up iterations (the allocator settles), timed iterations, timed f calls.
ITER_WARMUP, ITER_REPEATS, F_REPEATS = 3, 3, 20
#: States in the batched f benchmark.
F_BATCH = 1024
#: Held-out trajectories evaluated after training.
HELD_OUT_TRAJECTORIES = 8


def _time_iteration(model: PortHamiltonianSE3, data, params: FitParams) -> tuple[float, float, float, int, int]:
    """(forward s, backward s, cold iteration s, trajectory-steps, chunks) of one training
    iteration as :func:`fit` runs it under ``params.memory_budget_mb``; a chunked
    iteration's time is all counted as forward time."""
    device = resolve_device(params.device)
    model.to(device=device, dtype=torch.float32)
    integ = IntegratorParams()
    segments = make_segments(data, params, device, torch.float32)
    plan = plan_for(model, segments, params, integ)
    batch = prepared_batch(segments, plan)  # one pass: cut once, outside the timing
    fwd, bwd = [], []
    for _rep in range(ITER_WARMUP + ITER_REPEATS):
        model.zero_grad(set_to_none=True)
        t0 = time.perf_counter()
        if plan.chunks == 1:
            loss, _ = batch_loss(model, batch, data.dt, params, integ)
            _sync(device)
            t1 = time.perf_counter()
            loss.backward()
        else:
            run_pass(model, batch, plan, data.dt, params, integ)
            t1 = time.perf_counter()
        _sync(device)
        fwd.append(t1 - t0)
        bwd.append(time.perf_counter() - t1)
    cold = fwd[0] + bwd[0]
    steps = int(batch.size * (batch.window if isinstance(batch, Segments) else batch.u.shape[1]))
    return min(fwd[ITER_WARMUP:]), min(bwd[ITER_WARMUP:]), cold, steps, plan.chunks


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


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
        fwd, bwd, cold, steps, n_chunks = _time_iteration(model, data, params)
        iter_s = fwd + bwd
        integ = IntegratorParams()
        plan = plan_for(model, make_segments(data, params), params, integ)
        forced = params.model_copy(update={"memory_budget_mb": plan.estimate_mb / 4})
        c_fwd, c_bwd, _, _, forced_chunks = _time_iteration(model, data, forced)
        measured = measure_pass_mb(n_traj, n_steps, n_points, seed=seed)["peak_mb"]
        out: dict[str, float | int | str] = {
            "device": str(resolve_device(device)), "threads": threads,
            "scheme": params.scheme, "window": params.window, "stride": params.stride,
            "traj_steps_per_iter": steps, "iter_s": iter_s, "forward_s": fwd,
            "backward_s": bwd, "cold_iter_s": cold, "traj_steps_per_s": steps / iter_s,
            # what fit() runs under the memory budget (chunks 1: one pass)
            "memory_budget_mb": params.memory_budget_mb, "chunks": n_chunks,
            "memory_estimate_mb": plan.chunk_estimate_mb, "memory_measured_mb": measured,
            # the same gradient over chunks, as a budget a quarter of the estimate makes it
            "forced_chunks": forced_chunks, "iter_chunked_s": c_fwd + c_bwd,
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
        "train_paper_dataset_s": wall, "train_iterations": result.iterations, "train_chunks": result.chunks,
        "train_diverged": int(result.diverged), "final_loss": result.losses[-1],
        "heldout_2s_error_m": err, "nominal_2s_error_m": nominal_err,
        "improvement_over_nominal": nominal_err / err,
        "rel_err_Minv_g_vx": max(rel("Minv_g", 0, 0), rel("Minv_g", 0, 1)),
        "rel_err_Minv_g_wz": max(rel("Minv_g", 5, 0), rel("Minv_g", 5, 1)),
        "rel_err_Minv_D_vx": rel("Minv_D", 0, 0), "rel_err_Minv_D_wz": rel("Minv_D", 5, 5),
    }


def measure_pass_mb(n_traj: int, n_steps: int, n_points: int, *, budget_mb: float | None = None,
                    options: dict | None = None, seed: int = 0, timeout_s: float = 600.0) -> dict[str, float]:
    """Peak memory [MB] one training iteration adds to a fresh process (Linux: its peak
    resident size ``VmHWM`` over the iteration, minus its size before it, with the data set
    built), on a synthetic data set of that shape with the default settings (``budget_mb``
    overrides ``memory_budget_mb``; ``options``: :class:`ModelOptions` fields). Returns
    ``peak_mb``, ``estimate_mb`` (the estimate of the chunk trained at once) and ``chunks``;
    NaN where the peak cannot be read."""
    import json
    import subprocess
    import sys

    arg = json.dumps({"n_traj": n_traj, "n_steps": n_steps, "n_points": n_points, "budget_mb": budget_mb,
                      "options": options or {}, "seed": seed})
    code = "import sys; from dlfo.model.bench import _measure_child; _measure_child(sys.argv[1])"
    proc = subprocess.run([sys.executable, "-c", code, arg], capture_output=True, text=True, timeout=timeout_s,
                          check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"memory measurement failed: {proc.stderr.strip()[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _measure_child(arg: str) -> None:
    import ctypes
    import gc
    import json

    from dlfo.model.params import ModelOptions

    a = json.loads(arg)
    torch.set_num_threads(1)
    data = make_dataset(perturbed_truth(), a["n_traj"], a["n_steps"], a["n_points"], 0.05, seed=a["seed"])
    extra = {} if a["budget_mb"] is None else {"memory_budget_mb": a["budget_mb"]}
    params = FitParams(device="cpu", **extra)
    model = PortHamiltonianSE3(make_nominal(), ModelOptions(**a["options"]))
    model.to(dtype=torch.float32)
    integ = IntegratorParams()
    seg = make_segments(data, params, "cpu", torch.float32)
    plan = plan_for(model, seg, params, integ, torch.float32)
    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass
    ok = _reset_peak()
    before = _status_mib("VmRSS")
    run_pass(model, seg, plan, data.dt, params, integ)
    peak = _status_mib("VmHWM") if ok else math.nan
    print(json.dumps({"peak_mb": peak - before, "estimate_mb": plan.chunk_estimate_mb, "chunks": plan.chunks}))


def _status_mib(field: str) -> float:
    """``field`` of /proc/self/status [MiB] (NaN where there is none)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                key, _, rest = line.partition(":")
                if key == field:
                    return float(rest.split()[0]) / 1024.0
    except OSError:
        pass
    return math.nan


def _reset_peak() -> bool:
    """Start ``VmHWM`` again from the current resident size (Linux, see proc(5))."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False
