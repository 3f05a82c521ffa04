"""Evaluation of a registration result and its quality flag (DLFO paper Sec. 3.2).

Every result is evaluated the same way whatever the method: fitness and inlier RMSE of
nearest-neighbour pairs within ``eval_distance`` under the final transform, the conditioning
of the point-to-plane information matrix (a degenerate scene such as a featureless corridor
leaves a direction unconstrained), and a plausibility bound on the motion. A result that fails
any check carries a non-good :class:`RegistrationQuality`; it is never silently passed.

Frames and units: ``T_n_next`` (4, 4) maps body(n+1) points into body(n),
``p_n = R @ p_next + t`` with ``t`` in metres; distances and RMSE in metres, rotation bounds in
degrees, fitness and conditioning dimensionless, elapsed time in milliseconds.
"""

from __future__ import annotations

import enum
import time
from dataclasses import dataclass

import numpy as np

from dlfo.geometry import rotation_angle
from dlfo.registration.params import RegistrationParams
from dlfo.registration.prepare import PreparedScan


class RegistrationQuality(enum.StrEnum):
    """Outcome of a registration; only ``GOOD`` and ``REINITIALISED`` are usable."""

    GOOD = "good"
    REINITIALISED = "reinitialised"  # local method failed, the FGR re-initialisation passed
    LOW_FITNESS = "low_fitness"
    HIGH_RMSE = "high_rmse"
    DEGENERATE = "degenerate"
    IMPLAUSIBLE = "implausible_motion"
    FAILED = "failed"


@dataclass(frozen=True)
class MethodOutput:
    """What a back-end returns before the common evaluation."""

    T_n_next: np.ndarray
    converged: bool = True
    reinitialised: bool = False
    detail: str = ""
    stats: tuple[float, float, float] | None = None  # (fitness, RMSE, conditioning) if known


@dataclass(frozen=True)
class RegistrationResult:
    """Result of registering scan n+1 against scan n.

    Attributes:
        T_n_next: (4, 4) body(n+1) -> body(n) (see the module docstring).
        fitness: fraction of scan n+1 voxel points with a scan-n neighbour within
            ``eval_distance_m`` under ``T_n_next``, in [0, 1].
        inlier_rmse_m: RMS point-to-plane residual of those inliers with a planar scan-n
            neighbour [m] (~ the range noise when aligned).
        conditioning: smallest / largest eigenvalue of the 6x6 point-to-plane information
            matrix of the inliers (rotation scaled by the inliers' RMS radius); ~0 = degenerate.
        quality: outcome; usable only if :attr:`ok`.
        method: back-end name.
        converged: the back-end reported convergence.
        elapsed_ms: wall time of the back-end plus evaluation [ms].
        detail: human-readable reason for a non-good quality.
    """

    T_n_next: np.ndarray
    fitness: float
    inlier_rmse_m: float
    conditioning: float
    quality: RegistrationQuality
    method: str
    converged: bool
    elapsed_ms: float
    detail: str = ""

    @property
    def ok(self) -> bool:
        """Whether the transform may be used (quality GOOD or REINITIALISED)."""
        return self.quality in (RegistrationQuality.GOOD, RegistrationQuality.REINITIALISED)


def inlier_stats(
    scan_n: PreparedScan, scan_next: PreparedScan, T: np.ndarray, p: RegistrationParams
) -> tuple[float, float, float]:
    """(fitness, inlier RMSE [m], conditioning) of ``T`` (see :class:`RegistrationResult`).

    Inliers are scan n+1 voxel points (an evenly strided subset of at most
    ``eval_max_points``) with a scan n voxel point within ``eval_distance_m`` after mapping by
    ``T``. The RMSE is the point-to-plane residual over inliers whose scan n
    neighbour is planar: two voxelisations of the same surface have centroids ~v/2 apart
    along it, so a point-to-point RMSE would measure the voxel size, not the misalignment.
    """
    stride = max(1, -(-scan_next.down_points.shape[0] // p.eval_max_points))  # ceil division
    moved = scan_next.down_points[::stride] @ T[:3, :3].T + T[:3, 3]  # (K', 3) in body(n)
    dist, idx = scan_n.tree.query(moved, distance_upper_bound=p.eval_distance_m)
    inl = np.isfinite(dist)  # (K',)
    n_in = int(inl.sum())
    if n_in < 6:
        return n_in / max(len(moved), 1), float("inf"), 0.0
    q, nrm = moved[inl], scan_n.normals[idx[inl]]  # (I, 3) each
    residual = np.einsum("ij,ij->i", q - scan_n.down_points[idx[inl]], nrm)  # (I,) [m]
    planar = scan_n.planar[idx[inl]]
    rmse = float(np.sqrt(np.mean(residual[planar] ** 2))) if planar.any() else float("inf")
    centred = q - q.mean(axis=0)
    scale = float(np.sqrt(np.mean(np.einsum("ij,ij->i", centred, centred)))) or 1.0
    J = np.concatenate([np.cross(centred, nrm) / scale, nrm], axis=1)  # (I, 6)
    ev = np.linalg.eigvalsh(J.T @ J / n_in)  # (6,) ascending
    return n_in / len(moved), rmse, float(ev[0] / max(ev[-1], 1e-12))


def evaluate(
    scan_n: PreparedScan,
    scan_next: PreparedScan,
    out: MethodOutput,
    method: str,
    p: RegistrationParams,
    t_start: float,
) -> RegistrationResult:
    """Score a back-end's output and set the quality flag (worst problem first)."""
    T = out.T_n_next
    if T.shape != (4, 4) or not np.isfinite(T).all():
        return RegistrationResult(
            np.eye(4),
            0.0,
            float("inf"),
            0.0,
            RegistrationQuality.FAILED,
            method,
            False,
            _ms(t_start),
            "non-finite transform",
        )
    fit, rmse, cond = out.stats if out.stats is not None else inlier_stats(scan_n, scan_next, T, p)
    trans, rot = float(np.linalg.norm(T[:3, 3])), float(np.rad2deg(rotation_angle(T[:3, :3])))
    checks = [
        (not out.converged, RegistrationQuality.FAILED, "back-end did not converge"),
        (
            trans > p.max_translation_m or rot > p.max_rotation_deg,
            RegistrationQuality.IMPLAUSIBLE,
            f"motion {trans:.3f} m / {rot:.2f} deg exceeds bounds",
        ),
        (fit < p.min_fitness, RegistrationQuality.LOW_FITNESS, f"fitness {fit:.3f}"),
        (rmse > p.max_inlier_rmse_m, RegistrationQuality.HIGH_RMSE, f"inlier RMSE {rmse:.3f} m"),
        (cond < p.min_conditioning, RegistrationQuality.DEGENERATE, f"conditioning {cond:.4f}"),
    ]
    quality, detail = (
        (RegistrationQuality.REINITIALISED, out.detail)
        if out.reinitialised
        else (RegistrationQuality.GOOD, out.detail)
    )
    for failed, q, why in checks:
        if failed:
            quality, detail = q, why
            break
    return RegistrationResult(
        T, fit, rmse, cond, quality, method, out.converged, _ms(t_start), detail
    )


def _ms(t_start: float) -> float:
    return (time.perf_counter() - t_start) * 1e3
