"""Preparation of a filtered scan for registration: voxels, normals, local shape.

Frames and units: every array is in the body frame of the scan it belongs to, in metres
(covariance eigenvalues in m^2); normals are unit vectors oriented towards the sensor
(``RegistrationParams.sensor_origin_m``, body frame [m]). Nothing here depends on a second
scan: a :class:`PreparedScan` is made once and reused as target and as source.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from dlfo.registration.filtering import as_points, drop_nonfinite, require_points
from dlfo.registration.params import RegistrationParams

#: Point normals are oriented towards when the sensor position is not given [m, body frame].
UNKNOWN_SENSOR_ORIGIN_M = (0.0, 0.0, 1.0)


@dataclass
class PreparedScan:
    """A body-frame scan prepared for registration (downsampled, with normals and local shape).

    Attributes:
        points: (N, 3) float64 full-resolution filtered points, body frame [m].
        down_points: (K, 3) float64 voxel centroids [m].
        normals: (K, 3) float64 unit normals at ``down_points``, oriented towards the viewpoint.
        eigenvalues: (K, 3) float64 ascending eigenvalues of each neighbourhood covariance
            [m^2]; ``eigenvalues[:, 0]`` ~ 0 on a plane, ``eigenvalues[:, 1]`` ~ 0 on a line.
        planar: (K,) bool, the neighbourhood is a well-spread plane (see :func:`planar_mask`).
        cache: back-end data computed on demand (open3d clouds, FPFH, KD-trees).
    """

    points: np.ndarray
    down_points: np.ndarray
    normals: np.ndarray
    eigenvalues: np.ndarray
    planar: np.ndarray
    cache: dict[str, Any] = field(default_factory=dict, repr=False)

    @property
    def tree(self) -> cKDTree:
        """KD-tree over ``down_points`` (built once)."""
        if "tree" not in self.cache:
            self.cache["tree"] = cKDTree(self.down_points)
        return self.cache["tree"]

    def o3d_cloud(
        self, planar_only: bool = False, max_points: int | None = None, min_planar: int = 6
    ) -> Any:
        """open3d ``PointCloud`` (with normals) of the voxel points: all of them, or the planar
        ones only (all when fewer than ``min_planar`` are planar), optionally an evenly strided
        subset of at most ``max_points``. Built once per argument combination."""
        key = ("o3d", planar_only, max_points, min_planar)
        if key not in self.cache:
            import open3d as o3d

            idx = np.flatnonzero(self.planar) if planar_only else np.arange(len(self.down_points))
            if idx.size < min_planar:
                idx = np.arange(len(self.down_points))
            if max_points is not None and idx.size > max_points:
                idx = idx[:: -(-idx.size // max_points)]
            pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.down_points[idx]))
            pcd.normals = o3d.utility.Vector3dVector(self.normals[idx])
            self.cache[key] = pcd
        return self.cache[key]


def symmetric_eigenvalues(C: np.ndarray) -> np.ndarray:
    """Ascending eigenvalues of symmetric 3x3 matrices in closed form, (K, 3, 3) -> (K, 3).

    Trigonometric solution of the characteristic cubic (O. K. Smith, 1961); about 10x faster
    than a batched ``numpy.linalg.eigvalsh`` for small matrices.
    """
    a00, a11, a22 = C[:, 0, 0], C[:, 1, 1], C[:, 2, 2]
    a01, a02, a12 = C[:, 0, 1], C[:, 0, 2], C[:, 1, 2]
    q = (a00 + a11 + a22) / 3.0  # (K,)
    p1 = a01**2 + a02**2 + a12**2
    p = np.sqrt(((a00 - q) ** 2 + (a11 - q) ** 2 + (a22 - q) ** 2 + 2.0 * p1) / 6.0)
    p_safe = np.where(p > 0.0, p, 1.0)
    b00, b11, b22 = (a00 - q) / p_safe, (a11 - q) / p_safe, (a22 - q) / p_safe
    b01, b02, b12 = a01 / p_safe, a02 / p_safe, a12 / p_safe
    det_b = (
        b00 * (b11 * b22 - b12**2) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02)
    )
    phi = np.arccos(np.clip(det_b / 2.0, -1.0, 1.0)) / 3.0
    lam_max = q + 2.0 * p * np.cos(phi)
    lam_min = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    lam_mid = 3.0 * q - lam_max - lam_min
    return np.stack([lam_min, lam_mid, lam_max], axis=1)


def planar_mask(
    eigenvalues: np.ndarray,
    incidence_cos: np.ndarray,
    max_surface_variation: float,
    min_line_ratio: float,
    min_incidence_cos: float,
) -> np.ndarray:
    """Which neighbourhoods are reliable planes, (K, 3), (K,) -> (K,) bool.

    Surface variation ``lambda_0 / (lambda_0 + lambda_1 + lambda_2)`` is ~0 on a plane and
    large on edges and corners, where a voxel centroid lies off the surface and its normal is
    meaningless. A neighbourhood of one scan line (``lambda_1 << lambda_2``) has no defined
    normal. A neighbourhood holding a single scan line that bends (around a far corner) looks
    planar, but its "plane" is the beam's cone, which contains the viewing ray: its normal is
    perpendicular to the ray (``incidence_cos`` ~ 0, the |cos| of the angle between normal and
    ray). All three are excluded from point-to-plane ICP and from correspondences: their
    centroids move with the sensor's sampling pattern and bias the motion estimate.
    """
    total = np.maximum(eigenvalues.sum(axis=1), 1e-18)
    variation = eigenvalues[:, 0] / total
    line = eigenvalues[:, 1] / np.maximum(eigenvalues[:, 2], 1e-18)
    return (
        (variation <= max_surface_variation)
        & (line >= min_line_ratio)
        & (incidence_cos >= min_incidence_cos)
    )


def prepare_scan(points_body: np.ndarray, params: RegistrationParams | None = None) -> PreparedScan:
    """Downsample a filtered body-frame scan and estimate normals and local shape.

    Each voxel centroid gets the covariance of its neighbourhood (open3d hybrid search,
    radius ``normal_radius_m``, at most ``normal_max_nn`` points); the normal is its
    smallest-eigenvalue eigenvector, oriented towards the sensor (``sensor_origin_m``; set it
    to the translation of ``T_body_sensor``, which also enables the grazing-incidence test).

    Args:
        points_body: (N, 3) float32/64 points in the body frame [m]; non-finite rows dropped.
        params: parameters; ``None`` = defaults.

    Raises:
        EmptyCloudError / TooFewPointsError: fewer than ``params.min_points`` before or after
            downsampling.
    """
    import open3d as o3d

    p = params if params is not None else RegistrationParams()
    pts = as_points(points_body)
    # a filtered scan (lidar_ingest, :class:`~dlfo.registration.pipeline.ScanFilter`) is
    # finite already: checked here, copied only when it is not
    pts = pts if np.isfinite(pts).all() else drop_nonfinite(pts).astype(np.float64)
    require_points(pts, p.min_points, "prepare")
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    down = pcd.voxel_down_sample(p.voxel_size_m)
    require_points(np.asarray(down.points), p.min_points, "prepare_downsample")
    search = o3d.geometry.KDTreeSearchParamHybrid(p.normal_radius_m, p.normal_max_nn)
    down.estimate_covariances(search)
    down.estimate_normals(search)  # reuses the covariances just computed
    known_origin = p.sensor_origin_m is not None
    origin = np.asarray(p.sensor_origin_m if known_origin else UNKNOWN_SENSOR_ORIGIN_M, float)
    down.orient_normals_towards_camera_location(origin)
    down_pts, normals = np.asarray(down.points).copy(), np.asarray(down.normals).copy()
    rays = down_pts - origin  # (K, 3) sensor -> point
    incidence = np.abs(np.einsum("ij,ij->i", rays, normals)) / np.maximum(
        np.linalg.norm(rays, axis=1), 1e-12
    )  # (K,) |cos| of the incidence angle
    if not known_origin:
        incidence = np.ones_like(incidence)  # test disabled
    evals = np.maximum(symmetric_eigenvalues(np.asarray(down.covariances)), 0.0)  # (K, 3) [m^2]
    planar = planar_mask(
        evals, incidence, p.max_surface_variation, p.min_line_ratio, p.min_incidence_cos
    )
    return PreparedScan(pts, down_pts, normals, evals, planar)
