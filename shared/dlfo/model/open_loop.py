"""Held-out evaluation: open-loop position error and identifiable quantities."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from dlfo.model.integrate import IntegratorParams, rollout

#: Default open-loop horizon [s] of the held-out metric.
DEFAULT_HORIZON_S = 2.0
#: Default spacing of the evaluation windows [steps].
DEFAULT_EVAL_STRIDE = 10


@torch.no_grad()
def open_loop_error(model: nn.Module, states: torch.Tensor | np.ndarray, u: torch.Tensor | np.ndarray, dt: float,
                    horizon_s: float = DEFAULT_HORIZON_S, stride: int = DEFAULT_EVAL_STRIDE,
                    integrator: IntegratorParams | None = None) -> dict[str, float]:
    """Position error [m] after an open-loop rollout of ``horizon_s`` from true states.

    Args:
        states: (D, N + 1, 18) true states (tensor or array, e.g. ``TrajectorySet.states``);
            windows start at n = 0, stride, ...
        u: (D, N, m) controls (tensor or array).
    Returns:
        ``mean_m``, ``median_m``, ``max_m`` of ||p_pred - p_true|| at the horizon, and
        ``n_windows``.
    """
    K = int(round(horizon_s / dt))
    N = u.shape[1]
    if K < 1 or K > N:
        raise ValueError(f"horizon of {K} steps does not fit trajectories of {N} steps")
    p = next(model.parameters(), None)
    dtype = p.dtype if p is not None else torch.float64
    device = p.device if p is not None else torch.device("cpu")
    states, u = torch.as_tensor(states).to(device, dtype), torch.as_tensor(u).to(device, dtype)
    starts = torch.arange(0, N - K + 1, stride)
    idx = starts[:, None] + torch.arange(K)
    X = rollout(model, states[:, starts].flatten(0, 1), u[:, idx].flatten(0, 1), dt, integrator)
    err = (X[:, -1, :3] - states[:, starts + K].flatten(0, 1)[:, :3]).norm(dim=-1)
    return {"mean_m": float(err.mean()), "median_m": float(err.median()),
            "max_m": float(err.max()), "n_windows": int(err.numel())}
