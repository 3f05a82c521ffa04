"""Observation-space loss on point correspondences (DLFO paper Sec. 3.2, Eq. (8)).

A body-frame point y_n seen at t_n is carried to the next body frame by the predicted poses:

    y~_{n+1} = R~_{n+1}^T (R~_n y_n + p~_n - p~_{n+1})

and compared with its observed correspondence y_{n+1}. The residual is point-to-point
(paper) or point-to-plane along the target normal n_{n+1}; a robust penalty rho(e^2) is
summed over the valid correspondences (a mask marks missing ones). The sum, not the mean,
is the paper's normalisation, and the L1 weight on g (1e-3) is calibrated against it.
"""

from __future__ import annotations

import torch

from dlfo.model.params import Penalty

#: Default scale of the robust penalties [m] (Geman-McClure sigma, Huber delta).
DEFAULT_PENALTY_SCALE_M = 0.02


def predict_points(R: torch.Tensor, p: torch.Tensor, y: torch.Tensor,
                   span: torch.Tensor | None = None) -> torch.Tensor:
    """Carry body-frame points of step n into body frame n+1 (n + span) using predicted poses.

    Args:
        R: (..., K + 1, 3, 3) predicted rotations at t_0..t_K (body to world).
        p: (..., K + 1, 3) predicted positions [m].
        y: (..., K, P, 3) points observed at t_n in body frame n, for n = 0..K-1.
        span: (..., K) int64 steps each interval's pairs span (None: 1); an end beyond t_K
            is clamped to it (the caller masks those pairs, see :func:`span_mask`).
    Returns:
        (..., K, P, 3) predicted points y~_{n+span} in body frame n + span.
    """
    Rn, pn = R[..., :-1, :, :], p[..., :-1, :]
    if span is None:
        Rn1, pn1 = R[..., 1:, :, :], p[..., 1:, :]
    else:
        K = y.shape[-3]
        end = (torch.arange(K, device=span.device) + span).clamp(max=K)  # (..., K)
        Rn1 = torch.take_along_dim(R, end[..., None, None].expand(*end.shape, 3, 3), dim=-3)
        pn1 = torch.take_along_dim(p, end[..., None].expand(*end.shape, 3), dim=-2)
    R_rel = Rn1.transpose(-1, -2) @ Rn  # (..., K, 3, 3) = R_{n+1}^T R_n
    t_rel = (Rn1.transpose(-1, -2) @ (pn - pn1).unsqueeze(-1)).squeeze(-1)
    return y @ R_rel.transpose(-1, -2) + t_rel.unsqueeze(-2)


def span_mask(span: torch.Tensor) -> torch.Tensor:
    """(..., K) bool: the intervals whose pairs end inside t_0..t_K."""
    K = span.shape[-1]
    return torch.arange(K, device=span.device) + span <= K


def squared_residuals(pred: torch.Tensor, target: torch.Tensor,
                      normals: torch.Tensor | None = None) -> torch.Tensor:
    """e^2 per correspondence: ||pred - target||^2, or (n . (pred - target))^2 with normals.

    pred, target, normals: (..., P, 3) -> (..., P) [m^2].
    """
    r = pred - target
    if normals is None:
        return (r * r).sum(-1)
    return (r * normals).sum(-1) ** 2


def penalty(e2: torch.Tensor, kind: Penalty = "geman_mcclure",
            scale: float = DEFAULT_PENALTY_SCALE_M) -> torch.Tensor:
    """rho(e^2) elementwise [m^2].

    - squared: e^2 (biased by gross outliers);
    - huber: e^2 / 2 for e <= delta, delta (e - delta / 2) beyond (constant pull of outliers);
    - geman_mcclure: sigma^2 e^2 / (sigma^2 + e^2), redescending (outliers lose influence).
    """
    if kind == "squared":
        return e2
    s2 = scale * scale
    if kind == "huber":
        e = torch.sqrt(e2.clamp_min(s2))  # only used where e2 > delta^2: finite gradient
        return torch.where(e2 <= s2, 0.5 * e2, scale * (e - 0.5 * scale))
    if kind == "geman_mcclure":
        return s2 * e2 / (s2 + e2)
    raise ValueError(f"unknown penalty {kind!r}; expected squared, huber or geman_mcclure")


def observation_loss(states: torch.Tensor, src: torch.Tensor, dst: torch.Tensor,
                     mask: torch.Tensor | None = None, normals: torch.Tensor | None = None,
                     kind: Penalty = "geman_mcclure", scale: float = DEFAULT_PENALTY_SCALE_M,
                     span: torch.Tensor | None = None) -> torch.Tensor:
    """Sum of robust penalties of the observation residuals (paper Eq. (8), summed).

    Args:
        states: (..., K + 1, 18) predicted states (p, R row-major, zeta) at t_0..t_K.
        src: (..., K, P, 3) points y_n in body frame n [m].
        dst: (..., K, P, 3) their observed correspondences y_{n+1} in body frame n+1 [m].
        mask: (..., K, P) bool, True where a correspondence exists (None: all valid).
        normals: (..., K, P, 3) unit target normals for the point-to-plane residual.
        span: (..., K) int64 steps each interval's pairs span (their targets are in body
            frame n + span); pairs ending beyond t_K are left out. None: 1.
    Returns:
        scalar loss [m^2].
    """
    if src.shape != dst.shape or src.shape[-1] != 3:
        raise ValueError(f"src and dst must both be (..., K, P, 3), got {tuple(src.shape)} "
                         f"and {tuple(dst.shape)}")
    if states.shape[-2] != src.shape[-3] + 1:
        raise ValueError(f"states need K + 1 = {src.shape[-3] + 1} samples, got {states.shape[-2]}")
    R = states[..., 3:12].reshape(*states.shape[:-1], 3, 3)
    pred = predict_points(R, states[..., :3], src, span)
    rho = penalty(squared_residuals(pred, dst, normals), kind, scale)
    if mask is not None:
        if mask.shape != src.shape[:-1]:
            raise ValueError(f"mask must be {tuple(src.shape[:-1])}, got {tuple(mask.shape)}")
        rho = torch.where(mask, rho, torch.zeros_like(rho))
    if span is not None:
        rho = torch.where(span_mask(span)[..., None], rho, torch.zeros_like(rho))
    return rho.sum()


def state_loss(pred: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
    """State-supervised baseline: ||p - p*||^2 + ||R - R*||_F^2 + ||zeta - zeta*||^2, summed.

    pred, true: (..., K + 1, 18); the first sample (the given initial state) is skipped.
    """
    d = pred[..., 1:, :] - true[..., 1:, :]
    return (d * d).sum()


def gain_l1(model: torch.nn.Module, q: torch.Tensor | None = None) -> torch.Tensor:
    """||g||_1 (paper Sec. 5.1 regulariser): constant g, or the mean over states q (..., 12)."""
    if getattr(model, "constant_gain", True):
        return model.gain().abs().sum()
    return model.gain(q).abs().sum((-1, -2)).mean()
