"""Black-box neural ODE baseline: x_dot = MLP(x, u) on the same (p, R, zeta) state."""

from __future__ import annotations

import torch
from torch import nn

from dlfo.model.terms import mlp


class BlackBoxODE(nn.Module):
    """Unstructured vector field; its last layer is zero, so it starts as x_dot = 0.

    Args:
        n_inputs: control dimension m.
        hidden, depth: MLP width and number of hidden layers.
        dtype: parameter dtype.
    """

    uses_momentum_state = False
    constant_gain = True

    def __init__(self, n_inputs: int = 2, hidden: int = 64, depth: int = 2,
                 dtype: torch.dtype = torch.float32) -> None:
        super().__init__()
        self.n_inputs = n_inputs
        self.net = mlp(18 + n_inputs, 18, hidden, depth).to(dtype)

    def prepare(self) -> None:
        return None

    def to_ode_state(self, x: torch.Tensor) -> torch.Tensor:
        return x

    def from_ode_state(self, xs: torch.Tensor) -> torch.Tensor:
        return xs

    def ode_rhs(self, xs: torch.Tensor, u: torch.Tensor, terms: None = None,
                include_damping: bool = True) -> torch.Tensor:
        return self.net(torch.cat((xs, u), -1))

    def f(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """x_dot (..., 18) for x (..., 18), u (..., m)."""
        return self.ode_rhs(x, u)
