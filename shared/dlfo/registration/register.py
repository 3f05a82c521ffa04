"""Scan-to-scan registration of consecutive LiDAR sweeps (DLFO paper Sec. 3.2 and 5.1).

**Convention.** Registration of scan ``n+1`` against scan ``n`` returns ``T_n_next`` (4, 4):
it maps points expressed in the body frame of scan n+1 into the body frame of scan n,

    p_n = T_n_next[:3, :3] @ p_next + T_n_next[:3, 3],

so ``T_world_body(n+1) = T_world_body(n) @ T_n_next``. For a robot driving forward at speed
``v`` for ``dt`` seconds, ``T_n_next[0, 3] ~ +v dt``. In open3d/small_gicp terms scan n+1 is
the *source* and scan n the *target*.

**Methods** (selected by name from :data:`REGISTRATION_METHODS`):
- ``"fgr"``: FPFH features + fast global registration (Zhou et al. 2016), as in the paper.
  Global (needs no initial guess), ~1.5-2 cm / 0.2 deg accurate and ~10x slower than ICP.
  ``use_absolute_scale=True`` is required for metric thresholds.
- ``"fgr+icp"``: FGR, then point-to-plane ICP from the FGR estimate.
- ``"icp"``: point-to-plane ICP from the initial guess (the previous motion when streaming);
  when its fitness is poor, FGR re-initialises and ICP is rerun from the FGR estimate.
  A 0.05 s step (a few cm, a few degrees) lies well inside ICP's basin of convergence.
- ``"gicp"``: generalised ICP of ``small_gicp`` (optional package), same fallback as ``"icp"``.

Every result is evaluated the same way whatever the method: fitness and inlier RMSE of
nearest-neighbour pairs within ``eval_distance`` under the final transform, the conditioning
of the point-to-plane information matrix (a degenerate scene such as a featureless corridor
leaves a direction unconstrained), and a plausibility bound on the motion. A result that fails
any check carries a non-good :class:`RegistrationQuality`; it is never silently passed.
"""

from __future__ import annotations

import enum
import importlib.util
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from dlfo.geometry import rotation_angle
from dlfo.registration.errors import MissingDependencyError, UnknownMethodError
from dlfo.registration.filtering import as_points, check_transform, drop_nonfinite, require_points
from dlfo.registration.params import RegistrationParams

#: Point normals are oriented towards when the sensor position is not given [m, body frame].
UNKNOWN_SENSOR_ORIGIN_M = (0.0, 0.0, 1.0)


class RegistrationQuality(enum.StrEnum):
    """Outcome of a registration; only ``GOOD`` and ``REINITIALISED`` are usable."""

    GOOD = "good"
    REINITIALISED = "reinitialised"  # local method failed, the FGR re-initialisation passed
    LOW_FITNESS = "low_fitness"
    HIGH_RMSE = "high_rmse"
    DEGENERATE = "degenerate"
    IMPLAUSIBLE = "implausible_motion"
    FAILED = "failed"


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
    pts = drop_nonfinite(as_points(points_body)).astype(np.float64)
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


RegistrationMethod = Callable[
    [PreparedScan, PreparedScan, np.ndarray, RegistrationParams], MethodOutput
]

#: Registered back-ends, name -> function(scan_n, scan_next, init_T_n_next, params).
REGISTRATION_METHODS: dict[str, RegistrationMethod] = {}
#: Optional package each back-end needs, name -> importable module name.
METHOD_REQUIREMENTS: dict[str, str] = {}


def register_method(
    name: str, requires: str | None = None
) -> Callable[[RegistrationMethod], RegistrationMethod]:
    """Decorator adding a back-end to :data:`REGISTRATION_METHODS` under ``name``; ``requires``
    names an optional module it imports (checked by :func:`get_method`)."""

    def deco(fn: RegistrationMethod) -> RegistrationMethod:
        REGISTRATION_METHODS[name] = fn
        if requires is not None:
            METHOD_REQUIREMENTS[name] = requires
        return fn

    return deco


def method_available(name: str) -> bool:
    """Whether a registered back-end's optional package (if any) is importable."""
    module = METHOD_REQUIREMENTS.get(name)
    return module is None or importlib.util.find_spec(module) is not None


def get_method(name: str) -> RegistrationMethod:
    """Look up a back-end by name.

    Raises:
        UnknownMethodError: the name is not registered (the message lists the valid names).
        MissingDependencyError: the back-end's optional package is not installed.
    """
    try:
        fn = REGISTRATION_METHODS[name]
    except KeyError:
        valid = ", ".join(sorted(REGISTRATION_METHODS))
        raise UnknownMethodError(f"unknown registration method '{name}'; valid: {valid}") from None
    if not method_available(name):
        raise MissingDependencyError(
            f"registration method '{name}' needs the package '{METHOD_REQUIREMENTS[name]}'"
        )
    return fn


def gicp_available() -> bool:
    """Whether the optional ``small_gicp`` package is importable (method ``"gicp"``)."""
    return method_available("gicp")


# --- back-ends --------------------------------------------------------------------------------


def _fpfh(scan: PreparedScan, p: RegistrationParams) -> Any:
    """FPFH features of the voxel points (computed once per scan)."""
    if "fpfh" not in scan.cache:
        import open3d as o3d

        scan.cache["fpfh"] = o3d.pipelines.registration.compute_fpfh_feature(
            scan.o3d_cloud(), o3d.geometry.KDTreeSearchParamHybrid(p.fpfh_radius_m, p.fpfh_max_nn)
        )
    return scan.cache["fpfh"]


def _run_fgr(scan_n: PreparedScan, scan_next: PreparedScan, p: RegistrationParams) -> np.ndarray:
    """FPFH + FGR of scan n+1 (source) onto scan n (target). Returns T_n_next (4, 4)."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    option = reg.FastGlobalRegistrationOption(
        maximum_correspondence_distance=p.fgr_max_correspondence_m, use_absolute_scale=True
    )
    res = reg.registration_fgr_based_on_feature_matching(
        scan_next.o3d_cloud(), scan_n.o3d_cloud(), _fpfh(scan_next, p), _fpfh(scan_n, p), option
    )
    return np.asarray(res.transformation).copy()


def _run_icp(
    scan_n: PreparedScan, scan_next: PreparedScan, init: np.ndarray, p: RegistrationParams
) -> tuple[np.ndarray, float]:
    """Point-to-plane ICP (open3d) of the planar voxels of scan n+1 onto those of scan n
    (all voxels of a scan with fewer than ``min_points`` planar ones).

    Two stages: a coarse one from ``init`` (correspondences within
    ``icp_max_correspondence_m``, Tukey width ``icp_robust_kernel_m``) and a refinement
    (``icp_fine_*``). The narrow Tukey kernel of the refinement discards pairs that straddle
    an edge or an occlusion boundary (residuals of several cm even at the true transform),
    which otherwise bias the estimate (e.g. pitch by ~0.3 mrad per 5 cm step); used alone it
    would also discard the true pairs of a poor initial guess, hence the coarse stage.

    Returns:
        (T_n_next (4, 4), open3d fitness of the last stage).
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    src = scan_next.o3d_cloud(True, p.icp_max_source_points, min_planar=p.min_points)
    tgt = scan_n.o3d_cloud(True, min_planar=p.min_points)
    stages = [(p.icp_max_correspondence_m, p.icp_robust_kernel_m, p.icp_max_iterations)]
    if p.icp_fine_robust_kernel_m is not None:
        stages.append(
            (p.icp_fine_max_correspondence_m, p.icp_fine_robust_kernel_m, p.icp_fine_max_iterations)
        )
    T, fitness = init, 0.0
    for max_corr, kernel, iters in stages:
        estimation = (
            reg.TransformationEstimationPointToPlane()
            if kernel is None
            else reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=kernel))
        )
        res = reg.registration_icp(
            src, tgt, max_corr, T, estimation, reg.ICPConvergenceCriteria(max_iteration=iters)
        )
        T, fitness = np.asarray(res.transformation).copy(), float(res.fitness)
    return T, fitness


def _with_fgr_fallback(
    local: Callable[[np.ndarray], np.ndarray],
    scan_n: PreparedScan,
    scan_next: PreparedScan,
    init: np.ndarray,
    p: RegistrationParams,
) -> MethodOutput:
    """Run a local method from ``init``; if its evaluated fitness is below ``reinit_fitness``,
    rerun it from the FGR estimate and keep the better of the two."""
    T = local(init)
    stats = _inlier_stats(scan_n, scan_next, T, p)
    if stats[0] >= p.reinit_fitness:
        return MethodOutput(T, stats=stats)
    T2 = local(_run_fgr(scan_n, scan_next, p))
    stats2 = _inlier_stats(scan_n, scan_next, T2, p)
    if stats2[0] > stats[0]:
        why = f"FGR re-init (fitness {stats[0]:.2f})"
        return MethodOutput(T2, reinitialised=True, detail=why, stats=stats2)
    return MethodOutput(
        T, detail=f"FGR re-init did not help (fitness {stats2[0]:.2f})", stats=stats
    )


@register_method("fgr")
def _method_fgr(
    scan_n: PreparedScan, scan_next: PreparedScan, init: np.ndarray, p: RegistrationParams
) -> MethodOutput:
    """FPFH + FGR (``use_absolute_scale=True``); ``init`` is ignored."""
    return MethodOutput(_run_fgr(scan_n, scan_next, p))


@register_method("fgr+icp")
def _method_fgr_icp(
    scan_n: PreparedScan, scan_next: PreparedScan, init: np.ndarray, p: RegistrationParams
) -> MethodOutput:
    """FGR, then point-to-plane ICP from the FGR estimate; ``init`` is ignored."""
    T, _ = _run_icp(scan_n, scan_next, _run_fgr(scan_n, scan_next, p), p)
    return MethodOutput(T)


@register_method("icp")
def _method_icp(
    scan_n: PreparedScan, scan_next: PreparedScan, init: np.ndarray, p: RegistrationParams
) -> MethodOutput:
    """Point-to-plane ICP from ``init``, FGR re-initialisation on poor fitness."""
    return _with_fgr_fallback(
        lambda T0: _run_icp(scan_n, scan_next, T0, p)[0], scan_n, scan_next, init, p
    )


def _gicp_cloud(scan: PreparedScan, p: RegistrationParams) -> tuple[Any, Any]:
    """small_gicp cloud with covariances and KD-tree of the voxel points (built once)."""
    if "gicp" not in scan.cache:
        try:
            import small_gicp
        except ImportError as exc:
            raise MissingDependencyError(
                "registration method 'gicp' needs the 'small_gicp' package (pip install small_gicp)"
            ) from exc
        cloud = small_gicp.PointCloud(scan.down_points)
        tree = small_gicp.KdTree(cloud, num_threads=p.num_threads)
        small_gicp.estimate_covariances(cloud, tree, p.gicp_num_neighbors, p.num_threads)
        scan.cache["gicp"] = (cloud, tree)
    return scan.cache["gicp"]


@register_method("gicp", requires="small_gicp")
def _method_gicp(
    scan_n: PreparedScan, scan_next: PreparedScan, init: np.ndarray, p: RegistrationParams
) -> MethodOutput:
    """small_gicp GICP from ``init``, FGR re-initialisation on poor fitness."""
    import small_gicp

    tgt, tgt_tree = _gicp_cloud(scan_n, p)
    src, _ = _gicp_cloud(scan_next, p)

    def local(T0: np.ndarray) -> np.ndarray:
        res = small_gicp.align(
            tgt,
            src,
            tgt_tree,
            init_T_target_source=T0,
            registration_type="GICP",
            max_correspondence_distance=p.icp_max_correspondence_m,
            num_threads=p.num_threads,
            max_iterations=p.icp_max_iterations,
        )
        return np.asarray(res.T_target_source).copy()

    return _with_fgr_fallback(local, scan_n, scan_next, init, p)


# --- evaluation ---------------------------------------------------------------------------------


def _inlier_stats(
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
    fit, rmse, cond = out.stats if out.stats is not None else _inlier_stats(scan_n, scan_next, T, p)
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


def register_scans(
    scan_n: PreparedScan,
    scan_next: PreparedScan,
    method: str,
    init_T_n_next: np.ndarray | None = None,
    params: RegistrationParams | None = None,
) -> RegistrationResult:
    """Register prepared scan n+1 against prepared scan n with the named method.

    Args:
        scan_n: the earlier scan (registration target).
        scan_next: the later scan (registration source).
        method: a key of :data:`REGISTRATION_METHODS`.
        init_T_n_next: (4, 4) initial guess of body(n+1) -> body(n); ``None`` = identity.
        params: parameters; ``None`` = defaults.

    Raises:
        UnknownMethodError: ``method`` is not registered.
        InvalidTransformError: ``init_T_n_next`` is not a rigid transform.
        MissingDependencyError: the method's optional package is missing.
    """
    p = params if params is not None else RegistrationParams()
    fn = get_method(method)
    init = np.eye(4) if init_T_n_next is None else check_transform(init_T_n_next, "init_T_n_next")
    t0 = time.perf_counter()
    return evaluate(scan_n, scan_next, fn(scan_n, scan_next, init, p), method, p, t0)


#: Default back-end (the fastest one meeting the accuracy targets in ``dlfo.registration.bench``).
DEFAULT_METHOD = "icp"


class Registrar:
    """Streaming scan-to-scan registration with a constant-velocity initial guess.

    Each scan given to :meth:`push` is registered against the previous one; the previous
    scan's preparation (voxels, normals, features) is reused, so each pair costs one
    preparation plus one registration. The initial guess is the last usable ``T_n_next``
    (constant velocity), or identity after a flagged result.

    Set ``RegistrationParams.sensor_origin_m`` to the translation of ``T_body_sensor``: it
    enables the grazing-incidence test of :func:`planar_mask`, without which far corners seen
    by a single beam bias the estimate (pitch by ~0.3 mrad per 5 cm step in tests).

    Example::

        params = RegistrationParams(sensor_origin_m=tuple(T_body_sensor[:3, 3]))
        reg = Registrar("icp", params)
        for points_body in scans:            # (N, 3) filtered, body frame
            result = reg.push(points_body)   # None for the first scan
            if result is not None and result.ok:
                use(result.T_n_next)
    """

    def __init__(
        self, method: str = DEFAULT_METHOD, params: RegistrationParams | None = None
    ) -> None:
        get_method(method)  # fail at construction, not on the first pair
        self.method = method
        self.params = params if params is not None else RegistrationParams()
        self.previous: PreparedScan | None = None
        self.motion_prior = np.eye(4)

    def prepare(self, points_body: np.ndarray) -> PreparedScan:
        """See :func:`prepare_scan`."""
        return prepare_scan(points_body, self.params)

    def register(
        self, scan_n: PreparedScan, scan_next: PreparedScan, init_T_n_next: np.ndarray | None = None
    ) -> RegistrationResult:
        """See :func:`register_scans` (with this registrar's method and parameters)."""
        return register_scans(scan_n, scan_next, self.method, init_T_n_next, self.params)

    def push(self, scan: np.ndarray | PreparedScan) -> RegistrationResult | None:
        """Add the next scan ((N, 3) body-frame points or a :class:`PreparedScan`).

        Returns:
            ``None`` for the first scan, else the registration of this scan (n+1) against the
            previous one (n).

        Raises:
            EmptyCloudError / TooFewPointsError: the scan is unusable; the previous scan is kept.
        """
        current = scan if isinstance(scan, PreparedScan) else self.prepare(scan)
        previous, self.previous = self.previous, current
        if previous is None:
            return None
        result = self.register(previous, current, self.motion_prior)
        self.motion_prior = result.T_n_next if result.ok else np.eye(4)
        return result

    def reset(self) -> None:
        """Forget the previous scan and the motion prior (e.g. at a trajectory boundary)."""
        self.previous = None
        self.motion_prior = np.eye(4)
