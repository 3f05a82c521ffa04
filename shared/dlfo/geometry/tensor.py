"""Rotations and rigid transforms in torch, batched over any leading shape, differentiable.

The torch twin of :mod:`dlfo.geometry` (same conventions, same thresholds): R (..., 3, 3)
maps body to world; a pose (R, p) maps body points y to world points R y + p. Rows of R are
r1, r2, r3 (DLFO paper Sec. 2: q = (p, r1, r2, r3)), so a row-major flatten of R gives the 9
rotation entries of q. Twists are xi = (v, omega) (translation first). Every function keeps
the dtype and device of its inputs.
"""

from __future__ import annotations

import torch

from dlfo.geometry import SMALL_ANGLE_RAD

#: Newton-Schulz polar iterations used by :func:`project_newton` (quadratic convergence).
NEWTON_ITERATIONS = 2


def hat(w: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3, 3) skew-symmetric matrix with hat(w) x = w x x."""
    wx, wy, wz = w.unbind(-1)
    z = torch.zeros_like(wx)
    return torch.stack(
        (torch.stack((z, -wz, wy), -1), torch.stack((wz, z, -wx), -1),
         torch.stack((-wy, wx, z), -1)),
        -2,
    )


def vee(W: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 3), inverse of :func:`hat` (uses the skew part of W)."""
    return 0.5 * torch.stack(
        (W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0], W[..., 1, 0] - W[..., 0, 1]), -1
    )


def project_to_so3(R: torch.Tensor) -> torch.Tensor:
    """Nearest rotation (Frobenius) to each (..., 3, 3) matrix via SVD, det fixed to +1.

    Not for use inside a differentiated path near SO(3): the SVD backward divides by
    differences of singular values, which are all ~1 there (use :func:`project_newton`).
    """
    U, _, Vh = torch.linalg.svd(R)
    d = torch.linalg.det(U @ Vh)
    S = torch.ones_like(R[..., 0])  # (..., 3)
    S = torch.cat((S[..., :2], d.unsqueeze(-1)), -1)
    return U @ torch.diag_embed(S) @ Vh


def project_newton(R: torch.Tensor, iterations: int = NEWTON_ITERATIONS) -> torch.Tensor:
    """Orthogonal polar factor of a near-rotation by Newton-Schulz: R <- R (3 I - R^T R) / 2.

    Converges quadratically when ||R^T R - I|| < 1 (integration drift is ~1e-5 per sample) and
    is smooth, so it can sit inside a trained rollout. (..., 3, 3) -> (..., 3, 3).
    """
    eye3 = torch.eye(3, dtype=R.dtype, device=R.device)
    for _ in range(iterations):
        R = 0.5 * R @ (3.0 * eye3 - R.transpose(-1, -2) @ R)
    return R


def orthogonality_error(R: torch.Tensor) -> torch.Tensor:
    """max-abs entry of R R^T - I over the last two axes, (..., 3, 3) -> (...,)."""
    eye3 = torch.eye(3, dtype=R.dtype, device=R.device)
    return (R @ R.transpose(-1, -2) - eye3).abs().amax((-1, -2))


def _angle_and_axis_terms(w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    theta2 = (w * w).sum(-1)
    theta = torch.sqrt(theta2.clamp_min(SMALL_ANGLE_RAD**2))
    return theta, theta2


def so3_exp(w: torch.Tensor) -> torch.Tensor:
    """Rodrigues: (..., 3) rotation vector [rad] -> (..., 3, 3) rotation.

    Taylor coefficients below SMALL_ANGLE_RAD, so the gradient is finite at w = 0.
    """
    theta, theta2 = _angle_and_axis_terms(w)
    small = theta2 < SMALL_ANGLE_RAD**2
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / theta**2)
    W = hat(w)
    eye3 = torch.eye(3, dtype=w.dtype, device=w.device)
    return eye3 + a[..., None, None] * W + b[..., None, None] * (W @ W)


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation -> (..., 3) rotation vector, atan2 form (finite gradient at 0).

    Accurate for angles below pi - 1e-3; at exactly pi the axis is ambiguous (the numpy
    :func:`dlfo.geometry.so3_log` handles the neighbourhood of pi).
    """
    s = vee(R)  # sin(theta) * axis
    sin_t = torch.linalg.norm(s, dim=-1)
    cos_t = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    theta = torch.atan2(sin_t, cos_t)
    small = sin_t < SMALL_ANGLE_RAD
    scale = torch.where(small, 1.0 + theta**2 / 6.0, theta / sin_t.clamp_min(SMALL_ANGLE_RAD))
    return scale[..., None] * s


def left_jacobian_inverse(w: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3, 3) inverse left Jacobian V^-1 of SO(3) (se3_log translation: V^-1 t)."""
    theta, theta2 = _angle_and_axis_terms(w)
    small = theta2 < SMALL_ANGLE_RAD**2
    half = 0.5 * theta
    c = torch.where(
        small, 1.0 / 12.0 + theta2 / 720.0,
        (1.0 - half * torch.cos(half) / torch.sin(half)) / theta**2,
    )
    W = hat(w)
    eye3 = torch.eye(3, dtype=w.dtype, device=w.device)
    return eye3 - 0.5 * W + c[..., None, None] * (W @ W)


def se3_log(R: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """Pose (R (..., 3, 3), p (..., 3)) -> body twist xi = (v, omega) (..., 6) with exp(xi^) = T."""
    w = so3_log(R)
    v = (left_jacobian_inverse(w) @ p.unsqueeze(-1)).squeeze(-1)
    return torch.cat((v, w), -1)


def rot_z(yaw: torch.Tensor) -> torch.Tensor:
    """(...,) yaw [rad] -> (..., 3, 3) rotation about the world z axis."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    z, o = torch.zeros_like(yaw), torch.ones_like(yaw)
    return torch.stack(
        (torch.stack((c, -s, z), -1), torch.stack((s, c, z), -1), torch.stack((z, z, o), -1)), -2
    )


def kabsch(src: torch.Tensor, dst: torch.Tensor, weights: torch.Tensor
           ) -> tuple[torch.Tensor, torch.Tensor]:
    """Weighted least-squares rigid fit ``dst ~ R src + t`` (Kabsch), batched.

    src, dst (..., P, 3), weights (..., P) -> R (..., 3, 3) with det = +1, t (..., 3).
    """
    w = weights
    wsum = w.sum(-1, keepdim=True).clamp_min(torch.finfo(w.dtype).tiny)
    cs = (w.unsqueeze(-1) * src).sum(-2) / wsum
    ct = (w.unsqueeze(-1) * dst).sum(-2) / wsum
    H = ((src - cs.unsqueeze(-2)) * w.unsqueeze(-1)).transpose(-1, -2) @ (dst - ct.unsqueeze(-2))
    U, _, Vh = torch.linalg.svd(H)
    d = torch.linalg.det(Vh.transpose(-1, -2) @ U.transpose(-1, -2))
    S = torch.ones_like(cs)
    S = torch.cat((S[..., :2], d.unsqueeze(-1)), -1)
    R = Vh.transpose(-1, -2) @ torch.diag_embed(S) @ U.transpose(-1, -2)
    t = ct - (R @ cs.unsqueeze(-1)).squeeze(-1)
    return R, t
