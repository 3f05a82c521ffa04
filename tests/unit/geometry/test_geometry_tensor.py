"""torch half of dlfo.geometry against the numpy half, SO(3) constraints and autograd."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dlfo import geometry as g
from dlfo.geometry import tensor as gt

F64 = torch.float64


def _rotvecs(seed: int) -> np.ndarray:
    """(N, 3) rotation vectors at 0, around the small-angle switch, generic and up to pi - 2e-3."""
    rng = np.random.default_rng(seed)
    angles = np.array([0.0, 1e-10, 0.5 * g.SMALL_ANGLE_RAD, 2.0 * g.SMALL_ANGLE_RAD, 1e-3, 0.3,
                       1.0, 2.0, 3.0, math.pi - 2.0 * g.NEAR_PI_RAD])
    axis = rng.normal(size=(angles.size, 4, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    return (angles[:, None, None] * axis).reshape(-1, 3)


def test_hat_vee_match_numpy() -> None:
    w = np.random.default_rng(0).normal(size=(2, 5, 3))
    np.testing.assert_array_equal(gt.hat(torch.tensor(w)).numpy(), g.hat(w))
    W = np.random.default_rng(1).normal(size=(4, 3, 3))
    np.testing.assert_array_equal(gt.vee(torch.tensor(W)).numpy(), g.vee(W))


def test_exp_log_match_numpy() -> None:
    w = _rotvecs(2)
    R = gt.so3_exp(torch.tensor(w)).numpy()
    R_np = np.stack([g.so3_exp(x) for x in w])
    np.testing.assert_allclose(R, R_np, atol=1e-15)
    w_back = gt.so3_log(torch.tensor(R_np)).numpy()
    np.testing.assert_allclose(w_back, np.stack([g.so3_log(x) for x in R_np]), atol=1e-9)
    np.testing.assert_allclose(w_back, w, atol=1e-9)


def test_se3_log_and_left_jacobian_match_numpy() -> None:
    phi = _rotvecs(3)
    rho = np.random.default_rng(4).normal(size=phi.shape)
    T = np.stack([g.se3_exp(np.concatenate([r, p])) for r, p in zip(rho, phi, strict=True)])
    xi = gt.se3_log(torch.tensor(T[:, :3, :3]), torch.tensor(T[:, :3, 3])).numpy()
    np.testing.assert_allclose(xi, np.stack([g.se3_log(x) for x in T]), atol=1e-9)
    np.testing.assert_allclose(gt.left_jacobian_inverse(torch.tensor(phi)).numpy(),
                               np.stack([g.left_jacobian_inverse(p) for p in phi]), atol=1e-12)


def test_rot_z_and_projection_match_numpy() -> None:
    yaw = np.linspace(-3.0, 3.0, 7)
    np.testing.assert_allclose(gt.rot_z(torch.tensor(yaw)).numpy(),
                               np.stack([g.rot_z(y) for y in yaw]), atol=1e-16)
    rng = np.random.default_rng(5)
    A = np.stack([g.so3_exp(x) for x in _rotvecs(6)]) + 1e-3 * rng.normal(size=(40, 3, 3))
    for P in (gt.project_to_so3(torch.tensor(A)), gt.project_newton(torch.tensor(A), 6)):
        np.testing.assert_allclose(P.numpy(), g.project_to_so3(A), atol=1e-12)
        assert gt.orthogonality_error(P).max().item() < 1e-14
        np.testing.assert_allclose(torch.linalg.det(P).numpy(), 1.0, atol=1e-14)
    reflected = torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=F64))
    assert torch.linalg.det(gt.project_to_so3(reflected)).item() == pytest.approx(1.0)


def test_kabsch_matches_numpy() -> None:
    rng = np.random.default_rng(7)
    src = rng.normal(size=(3, 20, 3))
    R = np.stack([g.so3_exp(x) for x in rng.normal(size=(3, 3))])
    dst = np.einsum("bij,bpj->bpi", R, src) + rng.normal(size=(3, 1, 3)) + 0.01 * rng.normal(size=src.shape)
    w = rng.uniform(0.1, 1.0, size=(3, 20))
    R_t, t_t = gt.kabsch(torch.tensor(src), torch.tensor(dst), torch.tensor(w))
    for b in range(3):
        R_n, t_n = g.kabsch(src[b], dst[b], w[b])
        np.testing.assert_allclose(R_t[b].numpy(), R_n, atol=1e-12)
        np.testing.assert_allclose(t_t[b].numpy(), t_n, atol=1e-12)


def test_exp_derivative_is_left_jacobian() -> None:
    """d/d delta log(exp(w + delta) exp(w)^T) at 0 is the left Jacobian J_l(w) (autograd)."""
    for w_np in _rotvecs(8)[4:]:
        w = torch.tensor(w_np)
        R0t = gt.so3_exp(w).detach().transpose(-1, -2)

        def f(delta: torch.Tensor, w: torch.Tensor = w, R0t: torch.Tensor = R0t) -> torch.Tensor:
            return gt.so3_log(gt.so3_exp(w + delta) @ R0t)

        J = torch.autograd.functional.jacobian(f, torch.zeros(3, dtype=F64))
        J_inv = torch.tensor(g.left_jacobian_inverse(w_np))
        torch.testing.assert_close(J_inv @ J, torch.eye(3, dtype=F64), atol=1e-9, rtol=0)


def test_exp_derivative_at_zero_is_hat_generators() -> None:
    """d exp(w) / d w_k at w = 0 is hat(e_k), exactly (the series branch is differentiable)."""
    J = torch.autograd.functional.jacobian(gt.so3_exp, torch.zeros(3, dtype=F64))  # (3, 3, 3)
    for k in range(3):
        e = torch.zeros(3, dtype=F64)
        e[k] = 1.0
        torch.testing.assert_close(J[..., k], gt.hat(e), atol=1e-15, rtol=0)
