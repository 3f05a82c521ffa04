"""The registration back-ends (FGR, ICP, GICP), their registry and one-shot registration.

**Convention.** Registration of scan ``n+1`` against scan ``n`` returns ``T_n_next`` (4, 4):
it maps points expressed in the body frame of scan n+1 into the body frame of scan n,

    p_n = T_n_next[:3, :3] @ p_next + T_n_next[:3, 3],

translation in metres. In open3d/small_gicp terms scan n+1 is the *source* and scan n the
*target*; correspondence distances and kernel widths are in metres (body frame).

**Methods** (selected by name from :data:`REGISTRATION_METHODS`):
- ``"fgr"``: FPFH features + fast global registration (Zhou et al. 2016), as in the paper.
  Global (needs no initial guess), ~1.5-2 cm / 0.2 deg accurate and ~10x slower than ICP.
  ``use_absolute_scale=True`` is required for metric thresholds.
- ``"fgr+icp"``: FGR, then point-to-plane ICP from the FGR estimate.
- ``"icp"``: point-to-plane ICP from the initial guess (the previous motion when streaming);
  when its fitness is poor, FGR re-initialises and ICP is rerun from the FGR estimate.
  A 0.05 s step (a few cm, a few degrees) lies well inside ICP's basin of convergence.
- ``"gicp"``: generalised ICP of ``small_gicp`` (optional package), same fallback as ``"icp"``.

Each back-end's output is scored by :func:`~dlfo.registration.quality.evaluate`.
"""

from __future__ import annotations

import importlib.util
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from dlfo.registration.errors import MissingDependencyError, UnknownMethodError
from dlfo.registration.filtering import check_transform
from dlfo.registration.params import RegistrationParams
from dlfo.registration.prepare import PreparedScan
from dlfo.registration.quality import MethodOutput, RegistrationResult, evaluate, inlier_stats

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
            src, tgt, max_corr, T, estimation,
            reg.ICPConvergenceCriteria(relative_fitness=p.icp_relative_tolerance,
                                       relative_rmse=p.icp_relative_tolerance, max_iteration=iters),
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
    stats = inlier_stats(scan_n, scan_next, T, p)
    if stats[0] >= p.reinit_fitness:
        return MethodOutput(T, stats=stats)
    T2 = local(_run_fgr(scan_n, scan_next, p))
    stats2 = inlier_stats(scan_n, scan_next, T2, p)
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
