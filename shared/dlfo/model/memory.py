"""Memory of one training pass, and how many chunks a batch is split into to fit a budget.

One pass of :func:`dlfo.model.fitting.fit` over B windows of K intervals with P
correspondences each holds, until its backward pass is done:

- the windows' data, cut from the trajectories (src, dst, normals, mask: per point-sample);
- the observation loss's autograd buffers (predicted points, residuals, penalties: per
  point-sample);
- the rollout's autograd buffers: per window-step, every RK stage's evaluation of the
  vector field (a fixed set of state-sized tensors, plus each state-dependent network's
  activations, ``hidden`` wide and ``depth`` deep) and the re-projection of R.

:func:`estimate_pass_mb` adds these up, per element, with coefficients measured on the CPU
(peak resident size of a fresh process over one float32 iteration,
:func:`dlfo.model.bench.measure_pass_mb`;
the estimate is kept above the measured peaks). :func:`plan_chunks` splits the batch only
when the estimate exceeds the budget: into the fewest equal chunks whose estimate fits.
Each further chunk costs a rollout's fixed per-operation overhead, so a batch that fits is
trained in one pass.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from torch import nn

#: Bytes per point-sample (one correspondence of one window interval) per scalar byte
#: (4 for float32): cut src/dst, the loss's predicted points, residuals and penalties,
#: and their gradients while backward runs. Measured: see the module docstring.
POINT_SCALARS = 24.0
#: The same for a point-to-plane residual's extra normals and dot products.
PLANE_POINT_SCALARS = 8.0
#: Scalars per window-step per RK stage held by the rollout of a constant-term model.
STEP_SCALARS_PER_STAGE = 110.0
#: Scalars per window-step per RK stage per hidden unit and layer of each state-dependent
#: network (activations and their gradients).
NETWORK_SCALARS_PER_UNIT = 3.0
#: A state-dependent mass is differentiated twice (dH/dq inside the rollout, then
#: backward): its units count this many times.
MASS_NETWORK_WEIGHT = 3
#: A chunked pass peaks this much above its chunk's estimate, beyond the fixed part (glibc
#: serves the next chunk's buffers partly from fresh pages while the last chunk's are freed).
CHUNKED_SLACK = 1.25
#: Fixed part of a pass [MB]: the parameters' graph, allocator slack.
FIXED_MB = 8.0
#: RK stages per step of the fixed-step methods (adaptive methods: counted as 6).
STAGES = {"euler": 1, "midpoint": 2, "rk4": 4, "explicit_adams": 1, "implicit_adams": 2}

_MB = 1024.0 * 1024.0


@dataclass(frozen=True)
class ChunkPlan:
    """How :func:`fit` runs a batch: ``chunks`` pieces of at most ``windows_per_chunk``
    windows; ``estimate_mb`` is the estimate of one pass over the whole batch, and
    ``chunk_estimate_mb`` that of one chunk (the training peak's estimate)."""

    windows: int
    chunks: int
    windows_per_chunk: int
    estimate_mb: float
    chunk_estimate_mb: float
    budget_mb: float


def network_units(model: nn.Module) -> int:
    """Units (outputs of each layer) summed over ``model``'s state-dependent networks, those
    of a state-dependent mass counted :data:`MASS_NETWORK_WEIGHT` times (0 for a model with
    constant terms only): what their activations scale with per evaluation."""
    total = 0
    for name, module in model.named_modules():
        if isinstance(module, nn.Linear):
            total += module.out_features * (MASS_NETWORK_WEIGHT if name.startswith("mass") else 1)
    return total


def estimate_pass_mb(windows: int, steps: int, points: int, *, dtype_bytes: int = 4,
                     network: int = 0, plane: bool = False, method: str = "rk4",
                     substeps: int = 1) -> float:
    """Estimated peak memory [MB] of one forward and backward pass over ``windows``
    windows of ``steps`` intervals with ``points`` correspondences each (``network``: see
    :func:`network_units`; ``plane``: point-to-plane residual)."""
    point_samples = windows * steps * points
    window_steps = windows * steps * substeps
    stages = STAGES.get(method, 6)
    point = POINT_SCALARS + (PLANE_POINT_SCALARS if plane else 0.0)
    step = stages * (STEP_SCALARS_PER_STAGE + NETWORK_SCALARS_PER_UNIT * network)
    return FIXED_MB + dtype_bytes * (point * point_samples + step * window_steps) / _MB


def plan_chunks(windows: int, steps: int, points: int, budget_mb: float, **shape: object) -> ChunkPlan:
    """The fewest equal chunks whose estimated pass fits ``budget_mb``: one when the whole
    batch's estimate does, else n = ceil(windows / w) chunks of ceil(windows / n) windows,
    w the most windows whose estimate (its part above :data:`FIXED_MB` times
    :data:`CHUNKED_SLACK`) fits (at least one).
    ``shape``: as :func:`estimate_pass_mb`."""
    whole = estimate_pass_mb(windows, steps, points, **shape)  # type: ignore[arg-type]
    if whole <= budget_mb or windows <= 1:
        return ChunkPlan(windows, 1, windows, whole, whole, budget_mb)
    per_window = (whole - FIXED_MB) / windows
    fit_windows = max(1, int((budget_mb - FIXED_MB) / CHUNKED_SLACK // per_window))
    n = min(windows, math.ceil(windows / fit_windows))
    size = math.ceil(windows / n)
    n = math.ceil(windows / size)
    return ChunkPlan(windows, n, size, whole, FIXED_MB + CHUNKED_SLACK * per_window * size, budget_mb)

