"""Nominal + residual terms of the learned model (DLFO paper Eq. (7)).

Each of M, D and g is its nominal value plus a learned residual. The residual lives in a
term-specific coordinate vector theta (n,): the 21 Cholesky coordinates of M or D, the
learned rows of g. :class:`NominalResidual` holds the nominal value, the constant part of
theta and, for a state-dependent term, an MLP of the state that adds ``scale`` times its
output:

    theta(s) = theta_0 + scale * net(s)      (state-dependent)
    theta    = theta_0                       (constant)

How theta changes the nominal value (Cholesky diagonal exp(theta), row-scaled g entries)
is the model's business (:class:`dlfo.model.hamiltonian.PortHamiltonianSE3`); this module
only owns the parameters.
"""

from __future__ import annotations

import torch
from torch import nn


def mlp(n_in: int, n_out: int, hidden: int, depth: int) -> nn.Sequential:
    """tanh MLP whose last layer is zero (so its output is exactly 0 until trained)."""
    layers: list[nn.Module] = []
    width = n_in
    for _ in range(depth):
        layers += [nn.Linear(width, hidden), nn.Tanh()]
        width = hidden
    last = nn.Linear(width, n_out)
    nn.init.zeros_(last.weight)
    nn.init.zeros_(last.bias)
    layers.append(last)
    return nn.Sequential(*layers)


class NominalResidual(nn.Module):
    """One term: a nominal value (buffer) and its residual coordinates theta.

    Args:
        nominal: the nominal value the residual modifies (any shape; e.g. L_bar (6, 6) or
            g_bar (6, m)); stored as the buffer ``nominal``.
        n_residual: length n of theta; None for a term fixed at its nominal value (no
            parameters, :meth:`residual` returns None).
        n_state: input width of the state MLP (12 for q, 18 for (q, momentum)); None for a
            constant residual.
        hidden, depth: MLP width and number of hidden layers.
        scale: factor on the MLP output (keeps Adam's first steps small).
        dtype: parameter dtype.

    Parameters: ``raw`` (n,) theta_0, initialised to 0; ``net`` the MLP (zero output until
    trained), or None. An untrained term therefore equals its nominal value.
    """

    def __init__(self, nominal: torch.Tensor, n_residual: int | None, n_state: int | None = None,
                 hidden: int = 32, depth: int = 2, scale: float = 0.1,
                 dtype: torch.dtype = torch.float32) -> None:
        super().__init__()
        self.register_buffer("nominal", nominal.to(dtype))
        self.scale = scale
        self.raw: nn.Parameter | None = None
        self.net: nn.Module | None = None
        if n_residual is not None:
            self.raw = nn.Parameter(torch.zeros(n_residual, dtype=dtype))
            if n_state is not None:
                self.net = mlp(n_state, n_residual, hidden, depth).to(dtype)

    @property
    def learned(self) -> bool:
        """True when the term has a residual (otherwise it is its nominal value)."""
        return self.raw is not None

    @property
    def constant(self) -> bool:
        """True when theta does not depend on the state."""
        return self.net is None

    def residual(self, s: torch.Tensor | None = None) -> torch.Tensor | None:
        """theta (n,) for a constant term, (..., n) from the state s (..., n_state) otherwise;
        None for a term without residual."""
        if self.net is None:
            return self.raw
        if s is None:
            raise ValueError("a state-dependent term needs the state")
        return self.raw + self.scale * self.net(s)
