"""Fitting: the paper's rollout scheme, multiple shooting, and two baselines.

Schemes (DLFO paper Sec. 3.2 and Eq. (8)):
- ``rollout``: the paper's scheme, one open-loop rollout per trajectory from its x0.
- ``multiple_shooting``: windows of K steps starting every ``stride`` steps, all in one
  batch; each window starts from the registration-odometry state (pose chained from the
  relative poses, twist from their central difference), or from the true state.
Supervision: ``observation`` (the observation-space loss) or ``state`` (pose/twist errors
against true states, the state-supervised baseline). The black-box baseline is
:class:`dlfo.model.blackbox.BlackBoxODE` trained with the same function.

The data term is a sum over correspondences (the paper's normalisation; overlapping windows
are reweighted so each pair counts once), plus ``g_l1`` ||g||_1.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from dlfo.model.data import TrajectorySet
from dlfo.model.hamiltonian import RK4_STABILITY_LIMIT
from dlfo.model.integrate import IntegratorParams, rollout
from dlfo.model.loss import gain_l1, observation_loss, state_loss
from dlfo.model.memory import ChunkPlan, network_units, plan_chunks
from dlfo.model.odometry import odometry_states
from dlfo.model.params import FitParams


@dataclass
class Batch:
    """Segments integrated together: x0 (B, 18), u (B, K, m), pairs (B, K, P, 3)."""

    x0: torch.Tensor
    u: torch.Tensor
    src: torch.Tensor
    dst: torch.Tensor
    mask: torch.Tensor | None
    normals: torch.Tensor | None
    states: torch.Tensor | None
    weight: float  # distinct pairs / pairs in the batch (overlap correction)
    span: torch.Tensor | None = None  # (B, K) int64 steps each interval's pairs span (None: 1)

    @property
    def size(self) -> int:
        return int(self.x0.shape[0])

    def chunks(self, n: int) -> list[Batch]:
        """Consecutive pieces of at most ``n`` segments (views, no copies), each keeping the
        whole batch's ``weight``: their data losses sum to the batch's."""
        if self.size <= n:
            return [self]
        cut = lambda t, a: None if t is None else t[a:a + n]  # noqa: E731
        return [Batch(self.x0[a:a + n], self.u[a:a + n], self.src[a:a + n], self.dst[a:a + n], cut(self.mask, a),
                      cut(self.normals, a), cut(self.states, a), self.weight, cut(self.span, a))
                for a in range(0, self.size, n)]


@dataclass
class FitResult:
    """Outcome of :func:`fit`; ``losses`` per iteration, identifiable terms as numpy."""

    losses: list[float] = field(default_factory=list)
    iterations: int = 0
    wall_s: float = 0.0
    diverged: bool = False
    identifiable: dict[str, np.ndarray] = field(default_factory=dict)
    chunks: int = 1  # pieces each iteration's gradient was accumulated over
    memory_estimate_mb: float = 0.0  # estimated peak of one chunk's pass [MiB]


class FitError(RuntimeError):
    """Training could not run on the given data and settings."""


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise FitError("device 'cuda' requested but CUDA is not available")
    return torch.device(name)


def window_starts(n_steps: int, window: int, stride: int) -> list[int]:
    """Start indices 0, stride, ... of windows of ``window`` intervals inside n_steps."""
    if window > n_steps:
        raise FitError(f"window {window} longer than the trajectories ({n_steps} steps)")
    return list(range(0, n_steps - window + 1, stride))


@dataclass
class Segments:
    """The multiple-shooting windows of a data set, cut on demand: ``data`` holds the
    trajectories' tensors once, ``traj`` and ``start`` (S,) say where each window lies.
    The windows overlap (``window`` / ``stride`` times, 5 with the defaults), so a full
    :class:`Batch` of them holds every pair that many times; :meth:`chunks` gathers one
    chunk's windows at a time instead."""

    data: Any  # TrajectorySet.to_torch() tensors
    x0: torch.Tensor  # (S, 18) window start states
    traj: torch.Tensor  # (S,) int64 trajectory of each window
    start: torch.Tensor  # (S,) int64 its first interval
    window: int  # K
    normals: bool  # cut the normals too (point-to-plane residual)
    states: bool  # cut the true states too
    weight: float

    @property
    def size(self) -> int:
        return int(self.x0.shape[0])

    def take(self, sel: slice | torch.Tensor) -> Batch:
        """The windows ``sel`` as a :class:`Batch` (copies of their data)."""
        d, K = self.data, self.window
        ti, st = self.traj[sel], self.start[sel]
        rows = ti[:, None]
        idx = st[:, None] + torch.arange(K)  # (B, K)
        cut = lambda t: t[rows, idx]  # noqa: E731
        states = d.states[rows, st[:, None] + torch.arange(K + 1)] if self.states else None
        return Batch(self.x0[sel], cut(d.u), cut(d.src), cut(d.dst), cut(d.mask),
                     cut(d.normals) if self.normals else None, states, self.weight,
                     cut(d.span) if d.span is not None else None)

    def batch(self) -> Batch:
        """Every window in one :class:`Batch`."""
        return self.take(slice(None))

    def chunks(self, n: int) -> Iterator[Batch]:
        """Consecutive pieces of at most ``n`` windows, each cut when it is reached and each
        keeping the whole batch's ``weight``: their data losses sum to the batch's."""
        for a in range(0, self.size, n):
            yield self.take(slice(a, a + n))


def make_segments(data: TrajectorySet, params: FitParams, device: torch.device | str | None = None,
                  dtype: torch.dtype | None = None) -> Segments | Batch:
    """The data set as the chosen scheme integrates it: the multiple-shooting windows as
    :class:`Segments` (cut on demand), or the ``rollout`` scheme's whole trajectories as a
    :class:`Batch`; tensors of ``dtype`` (None: as stored) on ``device`` (None: the CPU)."""
    d = data.to_torch(dtype, device)
    if params.residual == "plane" and d.normals is None:
        raise FitError("point-to-plane residual needs target normals in the data")
    needs_states = params.supervision == "state" or params.initial_state == "true"
    if needs_states and d.states is None:
        raise FitError("state supervision / true initial states need data.states")
    normals = d.normals if params.residual == "plane" else None
    if params.scheme == "rollout":
        x0 = d.x0
        if x0 is None and d.states is not None:
            x0 = d.states[:, 0]
        if x0 is None:
            raise FitError("the rollout scheme needs x0 (or states) for every trajectory")
        mask = d.mask
        if d.u_mask is not None:  # nothing after the first unknown input is predictable
            known = torch.cumprod(d.u_mask.to(torch.int8), dim=1).bool()
            mask = mask & known[..., None]
        return Batch(x0, d.u, d.src, d.dst, mask, normals, d.states, 1.0, d.span)
    K = params.window
    starts = torch.tensor(window_starts(d.n_steps, K, params.stride))  # (S0,)
    if params.initial_state == "true" and d.states is not None:
        init = d.states
    else:
        # pairs over several intervals (d.span) cannot be fitted one interval at a time: their
        # motion, shared out over the intervals they span, is the registration's
        use_motion = params.odometry == "registration" or d.span is not None
        init = odometry_states(d.src, d.dst, d.mask, d.dt, d.x0, d.motion if use_motion else None)
    D = d.n_trajectories
    x0 = init[:, starts].flatten(0, 1)  # (D*S0, 18)
    keep = (torch.isfinite(x0).all(-1) & (x0[:, 12:15].norm(dim=-1) <= params.max_initial_speed)
            & (x0[:, 15:18].norm(dim=-1) <= params.max_initial_rate))
    if d.u_mask is not None:  # windows through an unknown input are left out
        keep &= d.u_mask[:, starts[:, None] + torch.arange(K)].all(-1).flatten(0, 1)
    if not keep.any():
        raise FitError("no window has a plausible initial twist (registration failed?)")
    traj = torch.arange(D).repeat_interleave(starts.numel())
    start = starts.repeat(D)
    weight = D * d.n_steps / (int(keep.sum()) * K)
    return Segments(d, x0[keep], traj[keep], start[keep], K, normals is not None, d.states is not None, weight)


def make_batch(data: TrajectorySet, params: FitParams, device: torch.device | str | None = None,
               dtype: torch.dtype | None = None) -> Batch:
    """Cut the data set into the batch of the chosen scheme, as tensors of ``dtype`` (None:
    as stored) on ``device`` (None: the CPU); see :meth:`TrajectorySet.to_torch`. Every
    window at once (:func:`fit` cuts them chunk by chunk when the batch is chunked)."""
    seg = make_segments(data, params, device, dtype)
    return seg.batch() if isinstance(seg, Segments) else seg


def batch_loss(model: nn.Module, batch: Batch, dt: float, params: FitParams,
               integrator: IntegratorParams, gain_share: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
    """(total loss, predicted states (B, K + 1, 18)) for one pass over the batch.

    For a chunk of a larger batch, ``gain_share`` is its share of the segments: the ||g||_1
    term is counted with that factor, so the chunks' losses sum to the whole batch's."""
    X = rollout(model, batch.x0, batch.u, dt, integrator)
    if params.supervision == "state":
        data = state_loss(X, batch.states)
    else:
        data = observation_loss(X, batch.src, batch.dst, batch.mask, batch.normals,
                                params.penalty, params.penalty_scale_m, batch.span)
    loss = batch.weight * data
    if params.g_l1 > 0.0 and hasattr(model, "gain"):
        loss = loss + (gain_share * params.g_l1) * gain_l1(model, batch.x0[..., :12])
    return loss, X


def _check_step_stability(model: nn.Module, dt: float, integrator: IntegratorParams) -> None:
    bound = getattr(getattr(model, "options", None), "max_damping_rate", None)
    h = dt / integrator.substeps
    if (integrator.method == "rk4" and integrator.damping == "explicit" and bound is not None
            and h * bound >= RK4_STABILITY_LIMIT):
        raise FitError(f"max_damping_rate {bound} 1/s is beyond the RK4 limit "
                            f"{RK4_STABILITY_LIMIT / h:.1f} 1/s at step {h} s")


def plan_for(model: nn.Module, batch: Segments | Batch, params: FitParams, integrator: IntegratorParams,
             dtype: torch.dtype = torch.float32) -> ChunkPlan:
    """How :func:`fit` splits ``batch`` to keep one pass within ``params.memory_budget_mb``
    (:func:`dlfo.model.memory.plan_chunks`, from the batch's shape and the model's networks)."""
    steps = batch.window if isinstance(batch, Segments) else int(batch.u.shape[1])
    points = int(batch.data.src.shape[-2] if isinstance(batch, Segments) else batch.src.shape[-2])
    plane = batch.normals if isinstance(batch, Segments) else batch.normals is not None
    return plan_chunks(batch.size, steps, points, params.memory_budget_mb,
                       dtype_bytes=torch.finfo(dtype).bits // 8, network=network_units(model),
                       plane=bool(plane) and params.supervision == "observation",
                       method=integrator.method, substeps=integrator.substeps)


def prepared_batch(batch: Segments | Batch, plan: ChunkPlan) -> Segments | Batch:
    """What :func:`run_pass` iterates over: a batch trained in one pass is cut once (and
    reused by every iteration); a chunked one keeps its windows cut chunk by chunk."""
    if plan.chunks == 1 and isinstance(batch, Segments):
        return batch.batch()
    return batch


def run_pass(model: nn.Module, batch: Segments | Batch, plan: ChunkPlan, dt: float, params: FitParams,
             integrator: IntegratorParams) -> torch.Tensor:
    """One training pass: the loss of the whole batch (detached) with its gradient
    accumulated in the parameters' ``.grad``, over ``plan.chunks`` chunks. Stops at the
    first non-finite chunk loss and returns it."""
    total = batch.size
    if plan.chunks == 1:
        whole = batch.batch() if isinstance(batch, Segments) else batch
        loss, _ = batch_loss(model, whole, dt, params, integrator)
        if torch.isfinite(loss):
            loss.backward()
        return loss.detach()
    loss = None
    for chunk in batch.chunks(plan.windows_per_chunk):
        part, _ = batch_loss(model, chunk, dt, params, integrator, chunk.size / total)
        if not torch.isfinite(part):
            return part.detach()
        part.backward()  # frees this chunk's graph before the next one is built
        loss = part.detach() if loss is None else loss + part.detach()
    assert loss is not None
    return loss


def fit(model: nn.Module, data: TrajectorySet, params: FitParams | None = None,
          integrator: IntegratorParams | None = None) -> FitResult:
    """Fit ``model`` to ``data`` in place (full batch, Adam, cosine decay); see the module doc.

    Each iteration's gradient is the full batch's. When the estimated memory of one pass
    over it (:func:`plan_for`) exceeds ``params.memory_budget_mb`` it is accumulated over
    the fewest equal chunks that fit, and the multiple-shooting windows of a chunk are cut
    from the trajectories when it is reached (:class:`Segments`), so their overlapping
    copies are never all held at once; otherwise the windows are cut once and each
    iteration is one pass. ``FitResult.chunks`` says which.

    The model is moved to ``params.device`` and cast to ``params.dtype``. On a non-finite
    loss or gradient the last finite parameters are restored and training stops with
    ``diverged=True``. ``FitResult.identifiable`` holds M^-1 g and M^-1 D for models with
    constant terms (state-dependent models: use ``model.identifiable(x)``).
    """
    params = params or FitParams()
    integrator = integrator or IntegratorParams()
    device = resolve_device(params.device)
    dtype = torch.float64 if params.dtype == "float64" else torch.float32
    _check_step_stability(model, data.dt, integrator)
    model.to(device=device, dtype=dtype)
    segments = make_segments(data, params, device, dtype)
    plan = plan_for(model, segments, params, integrator, dtype)
    batch = prepared_batch(segments, plan)
    opt = torch.optim.Adam(model.parameters(), lr=params.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(
        opt, T_max=params.iterations, eta_min=params.lr * params.lr_final_fraction)
    result = FitResult(chunks=plan.chunks, memory_estimate_mb=plan.chunk_estimate_mb)
    last_good = {k: v.detach().clone() for k, v in model.state_dict().items()}
    t0 = time.perf_counter()
    for it in range(params.iterations):
        opt.zero_grad(set_to_none=True)
        loss = run_pass(model, batch, plan, data.dt, params, integrator)
        grads = [p.grad for p in model.parameters() if p.grad is not None]
        finite = torch.isfinite(loss) and all(torch.isfinite(g).all() for g in grads)
        if not finite:
            model.load_state_dict(last_good)
            result.diverged = True
            break
        last_good = {k: v.detach().clone() for k, v in model.state_dict().items()}
        if params.grad_clip is not None:
            nn.utils.clip_grad_norm_(model.parameters(), params.grad_clip)
        opt.step()
        sched.step()
        result.losses.append(float(loss))
        result.iterations = it + 1
        if _converged(result.losses, params):
            break
    result.wall_s = time.perf_counter() - t0
    if hasattr(model, "identifiable") and getattr(model, "constant_gain", False):
        with torch.no_grad():
            try:
                result.identifiable = {k: v.cpu().double().numpy()
                                       for k, v in model.identifiable().items()}
            except ValueError:
                result.identifiable = {}
    return result


def _converged(losses: list[float], params: FitParams) -> bool:
    w = params.convergence_window
    if params.convergence_rtol is None or len(losses) <= w:
        return False
    old, new = losses[-w - 1], losses[-1]
    return math.isfinite(old) and (old - new) <= params.convergence_rtol * abs(old)
