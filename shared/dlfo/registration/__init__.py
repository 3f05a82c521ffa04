"""LiDAR ingest and scan-to-scan registration, free of transport and global config.

Pipeline (DLFO paper Sec. 3.2 and 5.1): a sensor-frame sweep is filtered into the body frame
(:mod:`~dlfo.registration.filtering`, or decoded first from ROS 2 ``PointCloud2`` by
:mod:`~dlfo.registration.pointcloud2`), registered against the previous scan
(``T_n_next`` maps body(n+1) into body(n), see below; prepared by
:mod:`~dlfo.registration.prepare`, aligned by :mod:`~dlfo.registration.methods`, scored by
:mod:`~dlfo.registration.quality`, streamed by :mod:`~dlfo.registration.registrar`), turned into
M random point correspondences for the observation-space loss
(:mod:`~dlfo.registration.correspondences`) and composed into LiDAR odometry
(:mod:`~dlfo.registration.odometry`).

Example::

    import numpy as np
    from dlfo.registration import (
        FilterParams, LidarOdometry, Registrar, RegistrationParams, preprocess_scan,
        sample_correspondences,
    )

    params = RegistrationParams(sensor_origin_m=tuple(T_body_sensor[:3, 3]))
    reg, odo, rng = Registrar("icp", params), LidarOdometry(), np.random.default_rng(0)
    for points_sensor in sweeps:                     # (N, 3) sensor frame, NaN allowed
        body = preprocess_scan(points_sensor, T_body_sensor, FilterParams())
        scan_n = reg.previous
        result = reg.push(body)                      # None for the first scan
        if result is not None:
            pairs = sample_correspondences(scan_n, reg.previous, result, 64, rng)
            step = odo.update(result.T_n_next, dt=0.05, measured=result.ok)

**Convention.** Registration of scan ``n+1`` against scan ``n`` returns ``T_n_next`` (4, 4):
it maps points expressed in the body frame of scan n+1 into the body frame of scan n,

    p_n = T_n_next[:3, :3] @ p_next + T_n_next[:3, 3],

so ``T_world_body(n+1) = T_world_body(n) @ T_n_next``. For a robot driving forward at speed
``v`` for ``dt`` seconds, ``T_n_next[0, 3] ~ +v dt`` [m].
"""

from typing import TYPE_CHECKING

from dlfo.lazy import lazy_getattr
from dlfo.registration.errors import (
    EmptyCloudError,
    InvalidCloudError,
    InvalidTransformError,
    MissingDependencyError,
    PointCloud2Error,
    RegistrationError,
    TooFewPointsError,
    UnknownMethodError,
)
from dlfo.registration.filtering import (
    FilterParams,
    crop_box,
    crop_range,
    drop_nonfinite,
    preprocess_scan,
    transform_points,
    voxel_downsample,
)
from dlfo.registration.odometry import LidarOdometry, OdometryStep, body_twist
from dlfo.registration.params import CorrespondenceParams, RegistrationParams
from dlfo.registration.pointcloud2 import DecodedCloud, decode_pointcloud2

#: Names that load SciPy (k-d trees) are imported on first use, so that code needing only
#: the parameter models (the configuration tree) does not load it.
_LAZY = {
    **dict.fromkeys(("CorrespondenceQuality", "PointPairs", "fit_rigid_transform", "implied_transform",
                     "sample_correspondences"), "dlfo.registration.correspondences"),
    **dict.fromkeys(("PreparedScan", "prepare_scan"), "dlfo.registration.prepare"),
    **dict.fromkeys(("DEFAULT_METHOD", "REGISTRATION_METHODS", "get_method", "gicp_available", "method_available",
                     "register_method", "register_scans"), "dlfo.registration.methods"),
    **dict.fromkeys(("RegistrationQuality", "RegistrationResult"), "dlfo.registration.quality"),
    "Registrar": "dlfo.registration.registrar",
}

if TYPE_CHECKING:
    from dlfo.registration.correspondences import (
        CorrespondenceQuality,
        PointPairs,
        fit_rigid_transform,
        implied_transform,
        sample_correspondences,
    )
    from dlfo.registration.methods import (
        DEFAULT_METHOD,
        REGISTRATION_METHODS,
        get_method,
        gicp_available,
        method_available,
        register_method,
        register_scans,
    )
    from dlfo.registration.prepare import PreparedScan, prepare_scan
    from dlfo.registration.quality import RegistrationQuality, RegistrationResult
    from dlfo.registration.registrar import Registrar


__getattr__ = lazy_getattr(__name__, _LAZY)


__all__ = [
    "DEFAULT_METHOD",
    "REGISTRATION_METHODS",
    "CorrespondenceParams",
    "CorrespondenceQuality",
    "PointPairs",
    "DecodedCloud",
    "EmptyCloudError",
    "FilterParams",
    "InvalidCloudError",
    "InvalidTransformError",
    "LidarOdometry",
    "MissingDependencyError",
    "OdometryStep",
    "PointCloud2Error",
    "PreparedScan",
    "Registrar",
    "RegistrationError",
    "RegistrationParams",
    "RegistrationQuality",
    "RegistrationResult",
    "TooFewPointsError",
    "UnknownMethodError",
    "body_twist",
    "crop_box",
    "crop_range",
    "decode_pointcloud2",
    "drop_nonfinite",
    "fit_rigid_transform",
    "get_method",
    "gicp_available",
    "method_available",
    "implied_transform",
    "prepare_scan",
    "preprocess_scan",
    "register_method",
    "register_scans",
    "sample_correspondences",
    "transform_points",
    "voxel_downsample",
]
