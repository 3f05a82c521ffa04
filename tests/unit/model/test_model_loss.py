"""Observation-space loss: zero at the truth, growing with pose error, masking, robustness."""

from __future__ import annotations

import pytest
import torch

from dlfo.geometry.tensor import so3_exp
from dlfo.model.loss import observation_loss, penalty, predict_points, state_loss

F64 = torch.float64


def _trajectory(K: int, seed: int) -> torch.Tensor:
    """(K + 1, 18) poses along a random smooth path (twists left 0, unused by the loss)."""
    gen = torch.Generator().manual_seed(seed)
    w = 0.1 * torch.randn(K + 1, 3, generator=gen, dtype=F64).cumsum(0)
    p = 0.2 * torch.randn(K + 1, 3, generator=gen, dtype=F64).cumsum(0)
    return torch.cat((p, so3_exp(w).reshape(K + 1, 9), torch.zeros(K + 1, 6, dtype=F64)), -1)


def _correspondences(states: torch.Tensor, n_points: int, seed: int
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact pairs y_{n+1} = T_{n+1}^-1 T_n y_n for random body-frame points."""
    gen = torch.Generator().manual_seed(seed)
    K = states.shape[0] - 1
    src = 5.0 * torch.randn(K, n_points, 3, generator=gen, dtype=F64)
    R = states[:, 3:12].reshape(K + 1, 3, 3)
    p = states[:, :3]
    world = src @ R[:-1].transpose(-1, -2) + p[:-1, None, :]
    dst = (world - p[1:, None, :]) @ R[1:]
    return src, dst


@pytest.mark.parametrize("kind", ["squared", "huber", "geman_mcclure"])
def test_loss_is_zero_at_true_poses_and_grows_with_pose_error(kind: str) -> None:
    X = _trajectory(8, seed=0)
    src, dst = _correspondences(X, 30, seed=1)
    assert observation_loss(X, src, dst, kind=kind) < 1e-20
    losses = []
    for err in (0.002, 0.01, 0.05):
        Xe = X.clone()
        Xe[1:, 0] += err * torch.arange(1, 9, dtype=F64)  # drifting x error
        losses.append(observation_loss(Xe, src, dst, kind=kind).item())
    assert 0 < losses[0] < losses[1] < losses[2]
    Xr = X.clone()
    Xr[4, 3:12] = (so3_exp(torch.tensor([0.0, 0.0, 0.01], dtype=F64))
                   @ X[4, 3:12].reshape(3, 3)).reshape(9)
    assert observation_loss(Xr, src, dst, kind=kind) > 0


def test_predicted_points_match_relative_transform() -> None:
    X = _trajectory(3, seed=2)
    src, dst = _correspondences(X, 10, seed=3)
    pred = predict_points(X[:, 3:12].reshape(4, 3, 3), X[:, :3], src)
    torch.testing.assert_close(pred, dst, rtol=1e-12, atol=1e-12)


def test_mask_removes_missing_correspondences() -> None:
    X = _trajectory(5, seed=4)
    src, dst = _correspondences(X, 20, seed=5)
    mask = torch.ones(5, 20, dtype=torch.bool)
    garbage = dst.clone()
    garbage[2, :7] = 0.0  # zero-filled missing pairs
    mask[2, :7] = False
    assert observation_loss(X, src, garbage, kind="squared") > 1.0
    assert observation_loss(X, src, garbage, mask, kind="squared") < 1e-20


def test_point_to_plane_ignores_motion_along_the_surface() -> None:
    X = _trajectory(4, seed=6)
    src, dst = _correspondences(X, 15, seed=7)
    normals = torch.zeros_like(dst)
    normals[..., 2] = 1.0
    slid = dst.clone()
    slid[..., 0] += 0.05  # tangential offset: the plane residual does not see it
    assert observation_loss(X, src, slid, normals=normals, kind="squared") < 1e-20
    assert observation_loss(X, src, slid, kind="squared") > 0.1


def test_geman_mcclure_bounds_outlier_influence() -> None:
    e2 = torch.tensor([0.0, 1e-4, 1.0, 100.0], dtype=F64)
    gm = penalty(e2, "geman_mcclure", 0.02)
    assert gm[-1] < 0.02**2 and gm[-1] > gm[-2] > gm[1] > gm[0] == 0
    hub = penalty(e2.requires_grad_(True), "huber", 0.02)
    (g,) = torch.autograd.grad(hub.sum(), e2)
    assert torch.isfinite(g).all()
    with pytest.raises(ValueError, match="unknown penalty"):
        penalty(e2, "cauchy")  # type: ignore[arg-type]


def test_loss_gradient_finite_at_exact_fit() -> None:
    X = _trajectory(4, seed=8).requires_grad_(True)
    src, dst = _correspondences(X.detach(), 10, seed=9)
    for kind in ("squared", "huber", "geman_mcclure"):
        (g,) = torch.autograd.grad(observation_loss(X, src, dst, kind=kind), X)
        assert torch.isfinite(g).all()


def test_bad_shapes_raise() -> None:
    X = _trajectory(3, seed=10)
    src, dst = _correspondences(X, 5, seed=11)
    with pytest.raises(ValueError, match="K \\+ 1"):
        observation_loss(X[:3], src, dst)
    with pytest.raises(ValueError, match="mask"):
        observation_loss(X, src, dst, torch.ones(3, 4, dtype=torch.bool))
    assert state_loss(X, X) == 0


def test_pairs_over_two_intervals_compare_the_motion_over_both() -> None:
    """A LiDAR at half the control rate: the pairs of interval n reach body frame n + 2."""
    K = 8
    X = _trajectory(K, seed=6)
    gen = torch.Generator().manual_seed(7)
    src = 5.0 * torch.randn(K, 12, 3, generator=gen, dtype=F64)
    R, p = X[:, 3:12].reshape(K + 1, 3, 3), X[:, :3]
    end = torch.arange(K).clamp(max=K - 2) + 2  # targets in frame n + 2 (the last two: past the end)
    world = src @ R[:-1].transpose(-1, -2) + p[:-1, None, :]
    dst = (world - p[end][:, None, :]) @ R[end]
    span = torch.full((K,), 2, dtype=torch.long)
    pred = predict_points(R, p, src, span)
    torch.testing.assert_close(pred[:K - 2], dst[:K - 2], rtol=1e-12, atol=1e-12)
    # the last interval's pairs would end beyond t_K: left out, whatever they hold
    dst[K - 1] = 100.0
    assert observation_loss(X, src, dst, kind="squared", span=span) < 1e-20
    # read as one-interval pairs, the same data is far off
    assert observation_loss(X, src, dst, kind="squared") > 1.0
    Xe = X.clone()
    Xe[4, 0] += 0.02  # a pose error in the middle of a span shows up through the pairs that end there
    assert observation_loss(Xe, src, dst, kind="squared", span=span) > 1e-4
