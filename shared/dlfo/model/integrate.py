"""Zero-order-hold rollouts of a dynamics model with torchdiffeq.

Controls are held constant over each sample interval [t_n, t_n+1) (DLFO paper Problem 1);
every interval is one ``odeint`` call over [0, dt] (fixed-step RK4 with ``substeps`` steps by
default; adaptive solvers and the adjoint method as options). R is re-projected onto SO(3)
at every sample time.
"""

from __future__ import annotations

from typing import Any, Literal, Protocol

import torch
from pydantic import BaseModel, ConfigDict, field_validator
from torch import nn
from torchdiffeq import odeint, odeint_adjoint

from dlfo.geometry.tensor import project_newton, project_to_so3

#: Solvers of torchdiffeq that take a fixed ``step_size``.
FIXED_STEP_METHODS = ("rk4", "euler", "midpoint", "explicit_adams", "implicit_adams")


class IntegratorParams(BaseModel):
    """How rollouts integrate the model.

    Attributes:
        method: torchdiffeq method (``rk4`` fixed-step; ``dopri5`` etc. adaptive).
        substeps: fixed steps per sample interval (step = dt / substeps).
        adjoint: use ``odeint_adjoint`` (memory O(1) in the horizon, slower). It returns the
            continuous-time gradient, which matches backprop through the steps only as the
            step size goes to 0.
        rtol, atol: tolerances for adaptive methods.
        damping: ``explicit`` keeps -D zeta in the vector field; ``implicit`` splits it off
            (Strang: exact damping flow over h/2, conservative step, damping over h/2), which
            is stable for any M^-1 D.
        reproject: ``newton`` (smooth polar iteration, fine inside training), ``svd``, ``none``.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    method: str = "rk4"
    substeps: int = 1
    adjoint: bool = False
    rtol: float = 1e-6
    atol: float = 1e-8
    damping: Literal["explicit", "implicit"] = "explicit"
    reproject: Literal["newton", "svd", "none"] = "newton"

    @field_validator("substeps")
    @classmethod
    def _positive(cls, value: int) -> int:
        if value < 1:
            raise ValueError("substeps must be >= 1")
        return value


class DynamicsModel(Protocol):
    """What a rollout needs from a model (the pH model and the black-box baseline)."""

    def prepare(self) -> Any: ...
    def to_ode_state(self, x: torch.Tensor) -> torch.Tensor: ...
    def from_ode_state(self, xs: torch.Tensor) -> torch.Tensor: ...
    def ode_rhs(self, xs: torch.Tensor, u: torch.Tensor, terms: Any,
                include_damping: bool = True) -> torch.Tensor: ...


class _HeldInput(nn.Module):
    """ODE function with the control u held constant (a module, as odeint_adjoint needs).

    With ``recompute`` the constant terms are rebuilt from the parameters at every
    evaluation: the adjoint method only differentiates what the function computes itself.
    """

    def __init__(self, model: nn.Module, terms: Any, include_damping: bool,
                 recompute: bool = False) -> None:
        super().__init__()
        self.model = model
        self.terms = terms
        self.include_damping = include_damping
        self.recompute = recompute
        self.u: torch.Tensor | None = None

    def forward(self, t: torch.Tensor, xs: torch.Tensor) -> torch.Tensor:
        terms = self.model.prepare() if self.recompute else self.terms
        return self.model.ode_rhs(xs, self.u, terms, self.include_damping)


def reproject_state(x: torch.Tensor, mode: str) -> torch.Tensor:
    """Replace R in x (..., 18) by its projection onto SO(3)."""
    if mode == "none":
        return x
    R = x[..., 3:12].reshape(*x.shape[:-1], 3, 3)
    R = project_newton(R) if mode == "newton" else project_to_so3(R)
    return torch.cat((x[..., :3], R.flatten(-2), x[..., 12:]), -1)


def _rk4_steps(func: _HeldInput, xs: torch.Tensor, h: float, n: int) -> torch.Tensor:
    """``n`` steps of ``h`` of torchdiffeq's ``rk4`` (the 3/8 rule), written out: the same
    arithmetic, without ``odeint``'s per-call set-up (its input checks, time grid and
    wrappers cost as much as the vector field on small batches)."""
    t = torch.zeros((), dtype=xs.dtype, device=xs.device)  # the field is autonomous
    hs = torch.tensor(h, dtype=xs.dtype, device=xs.device)  # the step as odeint forms it
    for _ in range(n):
        k1 = func(t, xs)
        k2 = func(t, xs + hs * k1 * _ONE_THIRD)
        k3 = func(t, xs + hs * (k2 - k1 * _ONE_THIRD))
        k4 = func(t, xs + hs * (k1 - k2 + k3))
        xs = xs + (k1 + 3 * (k2 + k3) + k4) * hs * 0.125
    return xs


_ONE_THIRD = 1 / 3


def _interval(func: _HeldInput, xs: torch.Tensor, dt: float, params: IntegratorParams,
              model: nn.Module) -> torch.Tensor:
    """Integrate the ODE state over one hold interval of length dt."""
    direct = params.method == "rk4" and not params.adjoint
    if direct and params.damping == "explicit":
        return _rk4_steps(func, xs, dt / params.substeps, params.substeps)
    t = torch.tensor([0.0, dt], dtype=xs.dtype, device=xs.device)
    opts = {"step_size": dt / params.substeps} if params.method in FIXED_STEP_METHODS else None
    solve = odeint_adjoint if params.adjoint else odeint
    kw: dict[str, Any] = dict(method=params.method, options=opts, rtol=params.rtol,
                              atol=params.atol)
    if params.adjoint:
        kw["adjoint_params"] = tuple(model.parameters())
    if params.damping == "explicit":
        return solve(func, xs, t, **kw)[-1]
    h = dt / params.substeps
    t1 = torch.tensor([0.0, h], dtype=xs.dtype, device=xs.device)
    if opts is not None:
        kw["options"] = {"step_size": h}
    for _ in range(params.substeps):
        xs = model.damp_exact(xs, 0.5 * h, func.terms)
        xs = _rk4_steps(func, xs, h, 1) if direct else solve(func, xs, t1, **kw)[-1]
        xs = model.damp_exact(xs, 0.5 * h, func.terms)
    return xs


def rollout(model: nn.Module, x0: torch.Tensor, u: torch.Tensor, dt: float,
            params: IntegratorParams | None = None) -> torch.Tensor:
    """Open-loop rollout under zero-order-hold controls.

    Args:
        model: a :class:`DynamicsModel` (e.g. ``PortHamiltonianSE3``).
        x0: (..., 18) initial states (p, R row-major, zeta).
        u: (..., K, m) controls, u[..., k, :] held over [t_k, t_k + dt).
        dt: sample interval [s].
    Returns:
        (..., K + 1, 18) states at t_0 .. t_K, with R re-projected at each sample time.
    """
    params = params or IntegratorParams()
    if x0.shape[-1] != 18:
        raise ValueError(f"x0 must have last dimension 18, got {tuple(x0.shape)}")
    if u.dim() < 2 or u.shape[:-2] != x0.shape[:-1]:
        raise ValueError(f"u must be (*batch, K, m) with batch {tuple(x0.shape[:-1])}, "
                         f"got {tuple(u.shape)}")
    if dt <= 0.0:
        raise ValueError("dt must be positive")
    if params.damping == "implicit" and not hasattr(model, "damp_exact"):
        raise ValueError("implicit damping needs a port-Hamiltonian model")
    terms = model.prepare()
    xs = model.to_ode_state(x0)
    out = [x0]
    for k in range(u.shape[-2]):
        # one function per interval: the adjoint re-evaluates it during backward
        func = _HeldInput(model, terms, params.damping == "explicit", params.adjoint)
        func.u = u[..., k, :]
        xs = _interval(func, xs, dt, params, model)
        x = reproject_state(model.from_ode_state(xs), params.reproject)
        if params.reproject != "none":
            xs = model.to_ode_state(x)
        out.append(x)
    return torch.stack(out, -2)
