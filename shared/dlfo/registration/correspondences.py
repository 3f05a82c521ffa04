"""Point correspondences between consecutive scans for the observation-space loss.

The DLFO loss (paper Sec. 3.2, eq. for the predicted observation
``y~_{n+1,m} = R~_{n+1}^T (R~_n y_{n,m} + p~_n - p~_{n+1})``) compares M pairs
``(y_{n,m}, y_{n+1,m})`` of body-frame points that see the same surface point at t_n and
t_{n+1}; the paper picks M random correspondences from fast global registration (Sec. 5.1).

**Why not nearest-neighbour pairs.** A spinning LiDAR samples the scene in a pattern fixed to
the sensor: each beam sweeps a cone, and a flat floor is seen as rings at fixed distances
from the robot. Pairing a point of scan n, mapped into scan n+1 with the estimated transform,
with its *nearest measured point* of scan n+1 therefore snaps it back onto the ring pattern
of scan n+1, i.e. removes most of the motion component that lies along the surface. A
robust rigid fit to such pairs under-reports forward motion: by about 7-10 % on the
synthetic benchmark at 1 m/s and 20 Hz (``dlfo.registration.bench``, key
``nn_corr_speed_bias_pct``; 14 % has been seen on MuJoCo scans with GICP), and a model
trained on them learns too much damping.

**What is published instead (``pairing="plane_projection"``, the default).** For a point
``y_n`` sampled at random from scan n:

1. map it into body(n+1) with the refined transform: ``p = T_n_next^-1 y_n``;
2. take the nearest voxel centroid ``q`` of scan n+1 and its surface normal ``n`` (fitted to
   the neighbourhood of ``q`` in scan n+1; only well-spread planar neighbourhoods qualify);
3. publish ``y_{n+1} = p - n n^T (p - q)``, the projection of ``p`` onto the local plane
   of scan n+1, with the normal ``n``.

The component of ``y_{n+1}`` normal to the surface is measured by scan n+1 (it is ``q``'s);
the component along the surface, which a single surface point cannot measure, comes from
the registration, which uses thousands of surfaces in all directions. This is exactly the
point-to-plane ICP model, so the pairs are consistent with the refined transform and carry
no sampling-pattern bias; a point-to-plane residual ``n . (y~_{n+1} - y_{n+1})`` uses only
the measured component. (With a point-to-point residual, the along-surface components carry
the registration's estimate, as LiDAR odometry would: any registration bias passes through.)
Pairs whose point-to-plane distance exceeds ``max_plane_distance_m`` are outliers
(occlusions, moving objects, non-overlap) and dropped.

``pairing="nearest_point"`` gives the classic nearest-measured-point pairs for comparison.

Sampling: candidates are drawn without replacement in a random order from a seeded
``numpy.random.Generator``; the first M inliers are kept, so they are a uniform random sample
of all inliers. Fewer than M inliers gives fewer pairs (never zero-filled) and
``quality == "few_inliers"``.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from dlfo.geometry import invert_transform, kabsch, make_transform
from dlfo.registration.errors import RegistrationError
from dlfo.registration.filtering import as_points, check_transform
from dlfo.registration.params import CorrespondenceParams
from dlfo.registration.prepare import PreparedScan
from dlfo.registration.quality import RegistrationResult


class CorrespondenceQuality(enum.StrEnum):
    """Matches the ``quality`` field of the bus message ``Correspondences``."""

    GOOD = "good"  # M pairs under a usable registration
    FEW_INLIERS = "few_inliers"  # fewer than M inliers exist
    POOR = "poor"  # the registration is flagged; do not train on these


@dataclass(frozen=True)
class PointPairs:
    """Body-frame point pairs between scan n and scan n+1 (the paper's ``(y_n, y_{n+1})``;
    the same names as the bus message :class:`dlfo.wire.messages.Correspondences`).

    Attributes:
        src: (K, 3) float32 points ``y_n`` of scan n in body(n) [m].
        dst: (K, 3) float32 matches ``y_{n+1}`` in body(n+1) [m].
        dst_normals: (K, 3) float32 unit surface normals at ``dst`` in body(n+1), for
            point-to-plane residuals.
        requested: M.
        T_n_next: (4, 4) the transform the pairs are consistent with, body(n+1) -> body(n).
        quality: see :class:`CorrespondenceQuality`.
        inliers_available: inliers found among the candidates evaluated (>= K).
        candidates_evaluated: scan n points examined.
    """

    src: np.ndarray
    dst: np.ndarray
    dst_normals: np.ndarray
    requested: int
    T_n_next: np.ndarray
    quality: CorrespondenceQuality
    inliers_available: int
    candidates_evaluated: int

    @property
    def count(self) -> int:
        """K, the number of pairs (``<= requested``)."""
        return int(self.src.shape[0])

    @property
    def complete(self) -> bool:
        """Whether all ``requested`` pairs were found."""
        return self.count == self.requested


def _raw_tree(scan: PreparedScan) -> cKDTree:
    """KD-tree over the full-resolution points of a scan (built once)."""
    if "raw_tree" not in scan.cache:
        scan.cache["raw_tree"] = cKDTree(scan.points)
    return scan.cache["raw_tree"]


def _match(
    p: np.ndarray, scan_next: PreparedScan, prm: CorrespondenceParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Match predicted points ``p`` (C, 3) in body(n+1).

    Returns:
        (ok (C,) bool, y_next (C, 3), normals (C, 3)).
    """
    dist, j = scan_next.tree.query(p, distance_upper_bound=prm.max_neighbour_distance_m)
    ok = np.isfinite(dist)
    j = np.where(ok, j, 0)
    q, nrm = scan_next.down_points[j], scan_next.normals[j]  # (C, 3) each
    ok &= scan_next.planar[j]
    offset = np.einsum("ij,ij->i", p - q, nrm)  # (C,) signed point-to-plane distance [m]
    ok &= np.abs(offset) <= prm.max_plane_distance_m
    if prm.pairing == "plane_projection":
        y_next = p - offset[:, None] * nrm
    else:
        d_raw, k = _raw_tree(scan_next).query(p, distance_upper_bound=prm.max_neighbour_distance_m)
        ok &= np.isfinite(d_raw)
        y_next = scan_next.points[np.where(np.isfinite(d_raw), k, 0)]
    return ok, y_next, nrm


def sample_correspondences(
    scan_n: PreparedScan,
    scan_next: PreparedScan,
    registration: RegistrationResult | np.ndarray,
    m: int,
    rng: np.random.Generator,
    params: CorrespondenceParams | None = None,
) -> PointPairs:
    """Draw up to ``m`` random inlier correspondences (see the module docstring).

    Args:
        scan_n: prepared scan n (its full-resolution points are sampled).
        scan_next: prepared scan n+1 (its planes anchor the matches).
        registration: the registration of scan n+1 against scan n, or a bare (4, 4)
            ``T_n_next`` (then treated as usable).
        m: number of pairs wanted, M >= 1.
        rng: seeded generator (``np.random.default_rng(seed)``); no global state is used.
        params: parameters; ``None`` = defaults.

    Returns:
        :class:`PointPairs` with ``count <= m``; ``quality`` is ``poor`` when the
        registration is flagged, ``few_inliers`` when fewer than ``m`` inliers exist.

    Raises:
        RegistrationError: ``m < 1`` or ``rng`` is not a ``numpy.random.Generator``.
        InvalidTransformError: the transform is not rigid.
    """
    prm = params if params is not None else CorrespondenceParams()
    if isinstance(m, bool) or not isinstance(m, (int, np.integer)) or m < 1:
        raise RegistrationError(f"m must be a positive integer, got {m!r}")
    if not isinstance(rng, np.random.Generator):
        raise RegistrationError(
            "rng must be a numpy.random.Generator (np.random.default_rng(seed))"
        )
    usable = True
    if isinstance(registration, RegistrationResult):
        usable, T = registration.ok, registration.T_n_next
    else:
        T = registration
    T = check_transform(T, "T_n_next")
    T_next_n = invert_transform(T)  # body(n) -> body(n+1)
    order = rng.permutation(scan_n.points.shape[0])
    chunk = max(int(prm.candidates_per_pair * m), prm.min_candidates)
    found: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    n_found, evaluated = 0, 0
    for start in range(0, order.size, chunk):
        y = scan_n.points[order[start : start + chunk]]  # (C, 3) body(n)
        p = y @ T_next_n[:3, :3].T + T_next_n[:3, 3]  # (C, 3) predicted in body(n+1)
        ok, y_next, nrm = _match(p, scan_next, prm)
        evaluated += y.shape[0]
        found.append((y[ok], y_next[ok], nrm[ok]))
        n_found += int(ok.sum())
        if n_found >= m:
            break
    y_n, y_nx, normals = (
        np.concatenate(parts)[:m].astype(np.float32) for parts in zip(*found, strict=True)
    )
    quality = (
        CorrespondenceQuality.POOR
        if not usable
        else CorrespondenceQuality.GOOD
        if y_n.shape[0] == m
        else CorrespondenceQuality.FEW_INLIERS
    )
    return PointPairs(y_n, y_nx, normals, int(m), T, quality, n_found, evaluated)


def fit_rigid_transform(
    src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None
) -> np.ndarray:
    """Weighted least-squares rigid transform ``T`` with ``dst ~ R src + t`` (Kabsch/Umeyama).

    Args:
        src, dst: (K, 3) corresponding points, K >= 3 and not collinear.
        weights: (K,) non-negative weights; ``None`` = uniform.

    Returns:
        (4, 4) transform mapping ``src`` coordinates into ``dst`` coordinates.
    """
    a, b = as_points(src, "src"), as_points(dst, "dst")
    if a.shape != b.shape or a.shape[0] < 3:
        raise RegistrationError(
            f"need >= 3 matched points of equal count, got {a.shape}, {b.shape}"
        )
    R, t = kabsch(a, b, weights)
    return make_transform(R, t)


def implied_transform(
    y_n: np.ndarray, y_next: np.ndarray, scale_m: float = 0.02, iterations: int = 10
) -> np.ndarray:
    """Robust rigid fit of ``T_n_next`` to pairs (``y_n ~ T y_next``): the motion they imply.

    Iteratively reweighted Kabsch with Cauchy weights ``1 / (1 + (r / scale_m)^2)`` on the
    point-to-point residuals ``r`` [m]. Used to check correspondences for motion bias.

    Returns:
        (4, 4) body(n+1) -> body(n).
    """
    T = fit_rigid_transform(y_next, y_n)
    for _ in range(iterations):
        r = np.linalg.norm(as_points(y_next) @ T[:3, :3].T + T[:3, 3] - as_points(y_n), axis=1)
        T = fit_rigid_transform(y_next, y_n, 1.0 / (1.0 + (r / scale_m) ** 2))
    return T
