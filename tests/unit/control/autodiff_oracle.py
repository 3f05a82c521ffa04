"""Torch (float64) autograd versions of the shaped potentials: the test oracle for the
analytic gradients of :mod:`dlfo.control.potentials` (imports torch).

The potentials are written once more in torch from their definitions (not from the
analytic gradients): V_d(p_e, R_e exp(hat(eps))) is differentiated with respect to p_e and
at eps = 0 with respect to eps, which gives the world-frame dV_d/dp_e and the body torque
J_1^T dV_d/dq_e directly. The parking selectors R_D1, R_D2 are piecewise constant, so they
are computed once (numpy) and held fixed, as in the analytic gradient.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from dlfo.control.errors import ControlInputError
from dlfo.control.potentials import BEARING_EPS_M, PotentialValue, parking_selectors

if TYPE_CHECKING:  # pragma: no cover
    from dlfo.control.ida_pbc import ResolvedGains


def _torch():
    import torch

    return torch


def _exp_t(eps):
    """Rodrigues exp of a (3,) torch vector, smooth at 0 (Taylor below 1e-6 rad)."""
    torch = _torch()
    W = torch.zeros(3, 3, dtype=eps.dtype)
    W = W.index_put((torch.tensor([0, 0, 1, 1, 2, 2]), torch.tensor([1, 2, 0, 2, 0, 1])),
                    torch.stack((-eps[2], eps[1], eps[2], -eps[0], -eps[1], eps[0])))
    th2 = eps @ eps
    if float(th2.detach()) < 1e-12:
        a, b = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0
    else:
        th = torch.sqrt(th2)
        a, b = torch.sin(th) / th, (1.0 - torch.cos(th)) / th2
    return torch.eye(3, dtype=eps.dtype) + a * W + b * (W @ W)


def _smoothstep_t(x):
    torch = _torch()
    return torch.where(x >= 1.0, torch.ones_like(x), x * x * (3.0 - 2.0 * x))


def parking_potential_torch(p_e, R_e, R_star: np.ndarray, k_p: float, k_R1: float,
                            k_R2: float, fade_radius_m: float | None):
    """V_d (scalar tensor) of the parking potential; p_e (3,), R_e (3, 3) torch float64."""
    torch = _torch()
    sel = parking_selectors(p_e.detach().numpy(), R_star)
    Rs, D1, D2 = (torch.as_tensor(a, dtype=torch.float64) for a in (R_star, sel.R_D1, sel.R_D2))
    U = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    ph = torch.stack((p_e[0], p_e[1], torch.zeros((), dtype=torch.float64)))
    rho = torch.sqrt(ph @ ph)
    n = -ph / rho
    R_pe = torch.stack((n, U @ n, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)), dim=1)
    I3 = torch.eye(3, dtype=torch.float64)
    VR1 = 0.5 * torch.trace(I3 - D2.T @ R_pe.T @ D1 @ Rs @ R_e)
    VR2 = 0.5 * k_R1 * torch.trace(I3 - Rs.T @ D1.T @ R_pe)
    VR3 = 0.5 * k_R2 * torch.trace(I3 - R_pe.T @ D1 @ Rs @ R_e)
    s = 1.0 if fade_radius_m is None else _smoothstep_t(rho / fade_radius_m)
    return 0.5 * k_p * (p_e @ p_e) + s * (VR1 * VR2 + VR3)


def tracking_potential_torch(p_e, R_e, R_star: np.ndarray, k_p: float, k_psi: float, k_y: float):
    """V_d (scalar tensor) of the tracking potential; p_e (3,), R_e (3, 3) torch float64."""
    torch = _torch()
    Rs = torch.as_tensor(R_star, dtype=torch.float64)
    chi = -torch.atan(k_y * (Rs[:, 1] @ p_e))
    c, s = torch.cos(chi), torch.sin(chi)
    z, o = torch.zeros((), dtype=torch.float64), torch.ones((), dtype=torch.float64)
    Rc = torch.stack((torch.stack((c, -s, z)), torch.stack((s, c, z)), torch.stack((z, z, o))))
    return 0.5 * k_p * (p_e @ p_e) + 0.5 * k_psi * torch.trace(torch.eye(3, dtype=torch.float64)
                                                               - Rc.T @ R_e)


def potential_autograd(kind: str, p_e: np.ndarray, R_e: np.ndarray, R_star: np.ndarray,
                       gains: ResolvedGains, fade_radius_m: float | None) -> PotentialValue:
    """V_d, dV_d/dp_e (3,) and a dV_d/dR_e (3, 3) whose J_1^T image is the autograd torque.

    The returned dV_dRe is the Euclidean matrix G = 1/2 R_e hat(tau) (any G with
    sum_i hat(r_ei)^T G_i = tau works for the control law).
    """
    torch = _torch()
    pe = torch.tensor(np.asarray(p_e, dtype=float), dtype=torch.float64, requires_grad=True)
    eps = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    Re = torch.as_tensor(np.asarray(R_e, dtype=float), dtype=torch.float64) @ _exp_t(eps)
    if kind == "parking":
        if math.hypot(p_e[0], p_e[1]) < BEARING_EPS_M:   # bearing undefined: faded out
            V = 0.5 * gains.k_p * (pe @ pe)
        else:
            V = parking_potential_torch(pe, Re, R_star, gains.k_p, gains.k_R1, gains.k_R2,
                                        fade_radius_m)
    elif kind == "tracking":
        V = tracking_potential_torch(pe, Re, R_star, gains.k_p, gains.k_psi, gains.k_y)
    else:
        raise ControlInputError(f"unknown potential kind {kind!r}")
    dpe, deps = torch.autograd.grad(V, (pe, eps), allow_unused=True)
    tau = np.zeros(3) if deps is None else deps.numpy()
    G = 0.5 * np.asarray(R_e) @ _hat_np(tau)
    return PotentialValue(float(V.detach()), dpe.numpy().copy(), G)


def _hat_np(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
