"""Registration odometry from point correspondences: relative poses and body twists.

Each correspondence pair satisfies y_{n+1} = T_{n+1}^-1 T_n y_n, so a robust rigid fit
y_{n+1} ~ A_n y_n gives the relative pose Delta T_n = T_n^-1 T_{n+1} = A_n^-1. The twist at
t_n is the central difference of the se(3) logs of the neighbouring relative poses; these
twists start the multiple-shooting windows of the trainer.

Live odometry (:mod:`dlfo.registration.odometry`) gives each step its own interval's twist
(one-sided: the next scan is not there yet); here the whole trajectory is known, and the
central difference puts the twist at the sample instead of the interval's midpoint.
"""

from __future__ import annotations

import math

import torch

from dlfo.geometry.tensor import kabsch, se3_log

#: Geman-McClure scale of the final rigid fit [m].
IRLS_SCALE_M = 0.02
#: Graduated non-convexity: the scale starts here [m] and halves each pass down to the final.
GNC_START_SCALE_M = 2.0
#: IRLS passes at the final scale.
IRLS_FINAL_ITERATIONS = 3


def robust_rigid_fit(src: torch.Tensor, dst: torch.Tensor, mask: torch.Tensor | None = None,
                     scale: float = IRLS_SCALE_M, start_scale: float = GNC_START_SCALE_M
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """Geman-McClure rigid fit dst ~ R src + t, batched over leading dims.

    Graduated non-convexity: IRLS with the GM scale halved from ``start_scale`` to ``scale``,
    so gross outliers cannot trap the fit in the basin of a least-squares start.
    """
    valid = torch.ones_like(src[..., 0]) if mask is None else mask.to(src.dtype)
    R, t = kabsch(src, dst, valid)
    n_anneal = max(0, math.ceil(math.log2(start_scale / scale)))
    scales = [max(scale, start_scale / 2**k) for k in range(n_anneal)]
    for s in scales + [scale] * IRLS_FINAL_ITERATIONS:
        e2 = ((src @ R.transpose(-1, -2) + t.unsqueeze(-2) - dst) ** 2).sum(-1)
        w = valid * (s * s / (s * s + e2)) ** 2
        R, t = kabsch(src, dst, w)
    return R, t


def relative_poses(src: torch.Tensor, dst: torch.Tensor, mask: torch.Tensor | None = None
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """Delta T_n = T_n^-1 T_{n+1} from pairs (..., N, P, 3) -> R (..., N, 3, 3), p (..., N, 3)."""
    RA, tA = robust_rigid_fit(src, dst, mask)
    R = RA.transpose(-1, -2)
    return R, -(R @ tA.unsqueeze(-1)).squeeze(-1)


def twists_from_relative_poses(R: torch.Tensor, p: torch.Tensor, dt: float) -> torch.Tensor:
    """Body twists at t_0..t_N (..., N + 1, 6) from relative poses (..., N, ...) [m/s, rad/s].

    Interval twist xi_n = log(Delta T_n) / dt; sample twist = mean of the two neighbouring
    intervals (one-sided at the ends).
    """
    xi = se3_log(R, p) / dt  # (..., N, 6)
    mid = 0.5 * (xi[..., :-1, :] + xi[..., 1:, :])
    return torch.cat((xi[..., :1, :], mid, xi[..., -1:, :]), -2)


def chain_poses(R0: torch.Tensor, p0: torch.Tensor, R: torch.Tensor, p: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """Absolute poses T_{n+1} = T_n Delta T_n from T_0 (R0 (..., 3, 3), p0 (..., 3))."""
    Rs, ps = [R0], [p0]
    for n in range(R.shape[-3]):
        ps.append(ps[-1] + (Rs[-1] @ p[..., n, :].unsqueeze(-1)).squeeze(-1))
        Rs.append(Rs[-1] @ R[..., n, :, :])
    return torch.stack(Rs, -3), torch.stack(ps, -2)


def odometry_states(src: torch.Tensor, dst: torch.Tensor, mask: torch.Tensor | None, dt: float,
                    x0: torch.Tensor | None = None, motion: torch.Tensor | None = None) -> torch.Tensor:
    """Odometry estimate of the states at t_0..t_N, (D, N + 1, 18), from pairs (D, N, P, 3).

    ``motion`` (D, N, 4, 4): the relative poses Delta T_n the scan registration estimated
    (NaN where none); where given they are used as they are, elsewhere Delta T_n is fitted
    from the pairs (:func:`relative_poses`). Poses are chained from x0's pose (identity if
    None); twists from :func:`twists_from_relative_poses`.
    """
    known = None if motion is None else torch.isfinite(motion).flatten(-2).all(-1)  # (D, N)
    if known is not None and bool(known.all()):
        # every interval has the registration's motion: nothing to fit from the pairs
        R, p = motion[..., :3, :3].to(src.dtype), motion[..., :3, 3].to(src.dtype)
    else:
        R, p = relative_poses(src, dst, mask)
        if known is not None:
            R = torch.where(known[..., None, None], motion[..., :3, :3].to(R.dtype), R)
            p = torch.where(known[..., None], motion[..., :3, 3].to(p.dtype), p)
    batch = src.shape[:-3]
    if x0 is None:
        R0 = torch.eye(3, dtype=src.dtype, device=src.device).expand(*batch, 3, 3)
        p0 = torch.zeros(*batch, 3, dtype=src.dtype, device=src.device)
    else:
        R0, p0 = x0[..., 3:12].reshape(*batch, 3, 3), x0[..., :3]
    Rs, ps = chain_poses(R0, p0, R, p)
    zeta = twists_from_relative_poses(R, p, dt)
    return torch.cat((ps, Rs.flatten(-2), zeta), -1)
