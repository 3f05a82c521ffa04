"""Helpers shared by the model tests."""

from __future__ import annotations

import torch

from dlfo.geometry.tensor import so3_exp


def random_states(n: int, seed: int, dtype: torch.dtype = torch.float64,
                  twist_scale: float = 1.0) -> torch.Tensor:
    """(n, 18) random states (p, R row-major, zeta) with random rotations."""
    gen = torch.Generator().manual_seed(seed)
    p = torch.randn(n, 3, generator=gen, dtype=dtype)
    R = so3_exp(torch.randn(n, 3, generator=gen, dtype=dtype))
    zeta = twist_scale * torch.randn(n, 6, generator=gen, dtype=dtype)
    return torch.cat((p, R.reshape(n, 9), zeta), -1)
