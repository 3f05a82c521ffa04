"""SO(3)/SE(3) helpers: exact identities and projections."""

from __future__ import annotations

import torch

from dlfo.geometry.tensor import (
    hat,
    orthogonality_error,
    project_newton,
    project_to_so3,
    se3_log,
    so3_exp,
    so3_log,
    vee,
)

F64 = torch.float64


def _rotvecs(n: int, seed: int, max_angle: float = 3.0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    axis = torch.nn.functional.normalize(torch.randn(n, 3, generator=gen, dtype=F64), dim=-1)
    return axis * max_angle * torch.rand(n, 1, generator=gen, dtype=F64)


def test_exp_log_round_trip_and_hat_vee() -> None:
    tiny = 1e-7 * torch.ones(1, 3, dtype=F64)
    w = torch.cat((_rotvecs(50, 0), torch.zeros(1, 3, dtype=F64), tiny))
    R = so3_exp(w)
    assert orthogonality_error(R).max() < 1e-12
    torch.testing.assert_close(so3_log(R), w, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(vee(hat(w)), w)
    torch.testing.assert_close(R, torch.linalg.matrix_exp(hat(w)), rtol=1e-12, atol=1e-12)


def test_log_gradient_finite_at_identity() -> None:
    w = torch.zeros(3, dtype=F64, requires_grad=True)
    (g,) = torch.autograd.grad(so3_log(so3_exp(w)).sum(), w)
    assert torch.isfinite(g).all()
    torch.testing.assert_close(g, torch.ones(3, dtype=F64))


def test_log_se3_inverts_the_exponential() -> None:
    xi = torch.cat((torch.randn(20, 3, dtype=F64, generator=torch.Generator().manual_seed(1)),
                    _rotvecs(20, 2, 2.5)), -1)
    X = torch.zeros(20, 4, 4, dtype=F64)
    X[:, :3, :3] = hat(xi[:, 3:])
    X[:, :3, 3] = xi[:, :3]
    T = torch.linalg.matrix_exp(X)
    torch.testing.assert_close(se3_log(T[:, :3, :3], T[:, :3, 3]), xi, rtol=1e-9, atol=1e-9)


def test_projections_return_the_nearest_rotation() -> None:
    R = so3_exp(_rotvecs(10, 3))
    noisy = R + 1e-3 * torch.randn(10, 3, 3, dtype=F64, generator=torch.Generator().manual_seed(4))
    Pn, Ps = project_newton(noisy), project_to_so3(noisy)
    # two Newton-Schulz steps from a 1e-3 error: quadratic convergence to ~1e-9
    assert orthogonality_error(Pn).max() < 1e-8 and orthogonality_error(Ps).max() < 1e-12
    torch.testing.assert_close(Pn, Ps, rtol=1e-8, atol=1e-8)
    assert (torch.linalg.det(Ps) > 0).all()
    reflected = torch.diag(torch.tensor([1.0, 1.0, -1.0], dtype=F64))
    assert torch.linalg.det(project_to_so3(reflected)) > 0
