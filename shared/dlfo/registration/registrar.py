"""Streaming scan-to-scan registration: the :class:`Registrar` and its state.

The state is the previous scan (prepared once, reused as the next target) and the motion
prior, the last usable ``T_n_next`` (4, 4; body(n+1) -> body(n), translation in metres), so
that ``T_world_body(n+1) = T_world_body(n) @ T_n_next``. Scans are (N, 3) filtered points in
their own body frame [m].
"""

from __future__ import annotations

import numpy as np

from dlfo.registration.methods import DEFAULT_METHOD, get_method, register_scans
from dlfo.registration.params import RegistrationParams
from dlfo.registration.prepare import PreparedScan, prepare_scan
from dlfo.registration.quality import RegistrationResult


class Registrar:
    """Streaming scan-to-scan registration with a constant-velocity initial guess.

    Each scan given to :meth:`push` is registered against the previous one; the previous
    scan's preparation (voxels, normals, features) is reused, so each pair costs one
    preparation plus one registration. The initial guess is the last usable ``T_n_next``
    (constant velocity), or identity after a flagged result.

    Set ``RegistrationParams.sensor_origin_m`` to the translation of ``T_body_sensor``: it
    enables the grazing-incidence test of :func:`~dlfo.registration.prepare.planar_mask`, without which far corners seen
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
