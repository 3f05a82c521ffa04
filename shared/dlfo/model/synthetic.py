"""Synthetic data through the observation pipeline, from a known port-Hamiltonian system.

Trajectories start at rest at random planar poses and are driven by wheel torques
tau_L = c - d, tau_R = c + d with c, d Ornstein-Uhlenbeck processes. Each pair of
consecutive samples gets P random body-frame points y_n and their correspondences
y_{n+1} = T_{n+1}^-1 T_n y_n, optionally with noise, gross outliers and missing pairs.
"""

from __future__ import annotations

import numpy as np
import torch

from dlfo.geometry.tensor import rot_z
from dlfo.model.data import TrajectorySet
from dlfo.model.hamiltonian import ModelOptions, PortHamiltonianSE3
from dlfo.model.integrate import IntegratorParams, rollout
from dlfo.physics.nominal import NominalParams, make_nominal

#: OU process of the common torque: (time constant [s], stationary std [N m], clip [N m]).
COMMON_TORQUE_OU = (0.6, 1.6, 3.0)
#: OU process of the differential torque.
DIFF_TORQUE_OU = (0.4, 0.7, 1.5)
#: Half-size of the square of random start positions [m].
START_EXTENT_M = 5.0
#: Typical range of the observed points from the sensor [m].
POINT_EXTENT_M = 8.0
#: Height band of the observed points in the body frame [m].
POINT_HEIGHT_RANGE_M = (-0.3, 2.0)
#: Sub-steps of the ground-truth RK4 integration per sample interval.
TRUTH_SUBSTEPS = 4


def perturbed_truth(mass_scale: float = 1.38, forward_damping_scale: float = 2.5,
                    base: NominalParams | None = None) -> NominalParams:
    """A known system off the nominal: M x mass_scale, D_vx and D_wz x forward_damping_scale."""
    base = base or make_nominal()
    M, D, g = base.arrays()
    D = D.copy()
    D[0, 0] *= forward_damping_scale
    D[5, 5] *= forward_damping_scale
    return NominalParams(mass=(M * mass_scale).tolist(), damping=D.tolist(), gain=g.tolist(),
                         input_mode=base.input_mode,
                         name=f"truth-m{mass_scale}-d{forward_damping_scale}")


def ou_torques(rng: np.random.Generator, n_traj: int, n_steps: int, dt: float) -> np.ndarray:
    """(D, N, 2) wheel torques (tau_L, tau_R) [N m] from two clipped OU processes."""
    out = np.zeros((n_traj, n_steps, 2))
    for k, (tau, sigma, clip) in enumerate((COMMON_TORQUE_OU, DIFF_TORQUE_OU)):
        a = np.exp(-dt / tau)
        z = np.zeros(n_traj)
        for n in range(n_steps):
            z = a * z + sigma * np.sqrt(1 - a * a) * rng.standard_normal(n_traj)
            out[:, n, k] = np.clip(z, -clip, clip)
    c, d = out[..., 0].copy(), out[..., 1].copy()
    return np.stack((c - d, c + d), -1)


def simulate(truth: NominalParams, u: torch.Tensor, dt: float, rng: np.random.Generator
             ) -> torch.Tensor:
    """(D, N + 1, 18) float64 states of the truth system from rest at random planar poses."""
    model = PortHamiltonianSE3(truth, ModelOptions(max_damping_rate=None), dtype=torch.float64)
    n = u.shape[0]
    yaw = torch.tensor(rng.uniform(-np.pi, np.pi, n))
    p = torch.zeros(n, 3, dtype=torch.float64)
    p[:, :2] = torch.tensor(rng.uniform(-START_EXTENT_M, START_EXTENT_M, (n, 2)))
    x0 = torch.cat((p, rot_z(yaw).reshape(n, 9), torch.zeros(n, 6, dtype=torch.float64)), -1)
    with torch.no_grad():
        return rollout(model, x0, u.to(torch.float64), dt,
                       IntegratorParams(substeps=TRUTH_SUBSTEPS))


def correspondences(states: torch.Tensor, n_points: int, rng: np.random.Generator,
                    noise_std_m: float = 0.0, outlier_fraction: float = 0.0,
                    missing_fraction: float = 0.0
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Pairs src (D, N, P, 3), dst (D, N, P, 3), mask (D, N, P) for states (D, N + 1, 18).

    Outliers replace a target by a random point; missing pairs are zero-filled and masked.
    """
    D, N1 = states.shape[:2]
    N = N1 - 1
    shape = (D, N, n_points, 3)
    src = torch.tensor(rng.uniform(-POINT_EXTENT_M, POINT_EXTENT_M, shape))
    src[..., 2] = torch.tensor(rng.uniform(*POINT_HEIGHT_RANGE_M, shape[:-1]))
    R = states[..., 3:12].reshape(D, N1, 3, 3)
    p = states[..., :3]
    world = src @ R[:, :-1].transpose(-1, -2) + p[:, :-1, None, :]
    dst = (world - p[:, 1:, None, :]) @ R[:, 1:]
    dst = dst + noise_std_m * torch.tensor(rng.standard_normal(shape))
    outlier = torch.tensor(rng.random(shape[:-1]) < outlier_fraction)
    junk = torch.tensor(rng.uniform(-POINT_EXTENT_M, POINT_EXTENT_M, shape))
    dst = torch.where(outlier.unsqueeze(-1), junk, dst)
    mask = torch.tensor(rng.random(shape[:-1]) >= missing_fraction)
    dst = torch.where(mask.unsqueeze(-1), dst, torch.zeros_like(dst))
    return src, dst, mask


def target_normals(states: torch.Tensor, n_points: int, rng: np.random.Generator) -> torch.Tensor:
    """(D, N, P, 3) random unit surface normals, drawn in body frame n, expressed in frame n+1."""
    D, N1 = states.shape[:2]
    n = torch.tensor(rng.standard_normal((D, N1 - 1, n_points, 3)))
    n = n / n.norm(dim=-1, keepdim=True)
    R = states[..., 3:12].reshape(D, N1, 3, 3)
    R_rel = R[:, 1:].transpose(-1, -2) @ R[:, :-1]  # (D, N, 3, 3) frame n -> frame n+1
    return n @ R_rel.transpose(-1, -2)


def make_dataset(truth: NominalParams | None = None, n_traj: int = 32, n_steps: int = 250,
                 n_points: int = 40, dt: float = 0.05, seed: int = 0, noise_std_m: float = 0.01,
                 outlier_fraction: float = 0.075, missing_fraction: float = 0.0,
                 with_normals: bool = False) -> TrajectorySet:
    """A dataset of the paper's shape (defaults (N, D, M, dt) = (250, 32, 40, 0.05)), float64,
    with the true states (no stamps: ``stamps`` is None)."""
    rng = np.random.default_rng(seed)
    truth = truth or perturbed_truth()
    u = torch.tensor(ou_torques(rng, n_traj, n_steps, dt))
    states = simulate(truth, u, dt, rng)
    src, dst, mask = correspondences(states, n_points, rng, noise_std_m, outlier_fraction,
                                     missing_fraction)
    normals = target_normals(states, n_points, rng) if with_normals else None
    return TrajectorySet(u=u.numpy(), src=src.numpy(), dst=dst.numpy(), dt=dt, mask=mask.numpy(),
                         normals=None if normals is None else normals.numpy(),
                         x0=states[:, 0].numpy().copy(), states=states.numpy())
