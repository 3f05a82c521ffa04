"""Scan-to-scan registration of consecutive LiDAR sweeps (DLFO paper Sec. 3.2 and 5.1).

This module re-exports the public registration API (the documented entry point); the code
lives in one module per job, where internals such as the back-end registry's requirements or
the evaluation of a raw back-end output are found:

- :mod:`~dlfo.registration.prepare`: voxels, normals and local shape of one body-frame scan
  (:class:`PreparedScan`, :func:`prepare_scan`);
- :mod:`~dlfo.registration.methods`: the back-ends FGR, ICP and GICP, their registry and
  one-shot registration (:func:`register_scans`);
- :mod:`~dlfo.registration.quality`: evaluation of a result (:class:`RegistrationResult`,
  :class:`RegistrationQuality`);
- :mod:`~dlfo.registration.registrar`: streaming registration with a motion prior
  (:class:`Registrar`).

**Convention.** Registration of scan ``n+1`` against scan ``n`` returns ``T_n_next`` (4, 4):
it maps points expressed in the body frame of scan n+1 into the body frame of scan n,

    p_n = T_n_next[:3, :3] @ p_next + T_n_next[:3, 3],

so ``T_world_body(n+1) = T_world_body(n) @ T_n_next``. For a robot driving forward at speed
``v`` for ``dt`` seconds, ``T_n_next[0, 3] ~ +v dt`` [m].
"""

from dlfo.registration.methods import (
    DEFAULT_METHOD,
    REGISTRATION_METHODS,
    get_method,
    gicp_available,
    method_available,
    register_method,
    register_scans,
)
from dlfo.registration.params import RegistrationParams
from dlfo.registration.prepare import PreparedScan, prepare_scan
from dlfo.registration.quality import RegistrationQuality, RegistrationResult
from dlfo.registration.registrar import Registrar

__all__ = [
    "DEFAULT_METHOD",
    "REGISTRATION_METHODS",
    "PreparedScan",
    "Registrar",
    "RegistrationParams",
    "RegistrationQuality",
    "RegistrationResult",
    "get_method",
    "gicp_available",
    "method_available",
    "prepare_scan",
    "register_method",
    "register_scans",
]
