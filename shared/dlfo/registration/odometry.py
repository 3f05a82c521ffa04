"""LiDAR odometry: compose scan-to-scan transforms into a pose, and a body twist per step.

Frames: ``odom`` is fixed (by default the body frame of the first scan); the pose
``T_odom_body`` maps body coordinates into odom. With ``T_n_next`` from
:mod:`dlfo.registration` (body(n+1) -> body(n)),

    T_odom_body(n+1) = T_odom_body(n) @ T_n_next.

The twist of a step is the constant body twist that carries body(n) onto body(n+1) in
``dt``: ``zeta = log(T_n_next) / dt`` (SE(3) logarithm), ordered ``(v [m/s], omega [rad/s])``
and expressed in the body frame, the state convention of the DLFO model (paper Sec. 3). Under
constant body twist the body frame's own velocity is that same twist throughout the step, so
it is exact for arcs; otherwise it is the step's average, best attributed to the midpoint
``(t_n + t_{n+1}) / 2``. It is causal (the next scan is not there yet); training, which
has the whole trajectory, takes the central difference at the samples instead
(:mod:`dlfo.model.odometry`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dlfo.geometry import se3_exp, se3_log
from dlfo.registration.errors import RegistrationError
from dlfo.registration.filtering import check_transform


@dataclass(frozen=True)
class OdometryStep:
    """One odometry update.

    Attributes:
        T_odom_body: (4, 4) pose of body(n+1) in the odom frame.
        twist: (6,) body twist ``(v_x, v_y, v_z [m/s], omega_x, omega_y, omega_z [rad/s])``
            over the step, in the body frame.
        dt: step duration [s].
        measured: ``False`` when the step's registration was unusable and the previous twist
            was extrapolated instead (constant velocity).
    """

    T_odom_body: np.ndarray
    twist: np.ndarray
    dt: float
    measured: bool


def body_twist(T_n_next: np.ndarray, dt: float) -> np.ndarray:
    """Finite-difference body twist (6,) = ``se3_log(T_n_next) / dt`` ((v [m/s], omega [rad/s])).

    Raises:
        RegistrationError: ``dt`` is not a positive finite number.
        InvalidTransformError: ``T_n_next`` is not rigid.
    """
    return se3_log(check_transform(T_n_next, "T_n_next")) / _check_dt(dt)


def _check_dt(dt: float) -> float:
    """Validate a time step [s]."""
    if not (np.isfinite(dt) and dt > 0.0):
        raise RegistrationError(f"dt must be a positive finite time step [s], got {dt}")
    return float(dt)


class LidarOdometry:
    """Accumulates relative transforms into a pose and reports a twist per step.

    Args:
        T_odom_body0: (4, 4) initial pose; ``None`` = identity (odom = first body frame).
    """

    def __init__(self, T_odom_body0: np.ndarray | None = None) -> None:
        self._T0 = (
            np.eye(4) if T_odom_body0 is None else check_transform(T_odom_body0, "T_odom_body0")
        )
        self.reset()

    def reset(self) -> None:
        """Return to the initial pose with zero twist."""
        self.pose = self._T0.copy()  # (4, 4) T_odom_body
        self.twist = np.zeros(6)  # (6,) last twist (v, omega)
        self.distance_m = 0.0  # path length travelled [m]

    def update(self, T_n_next: np.ndarray, dt: float, measured: bool = True) -> OdometryStep:
        """Advance by one registered step.

        Args:
            T_n_next: (4, 4) body(n+1) -> body(n) from registration.
            dt: time between the two scans [s].
            measured: pass ``RegistrationResult.ok``; when ``False`` the transform is ignored
                and the previous twist is extrapolated over ``dt``.
        """
        if measured:
            twist = body_twist(T_n_next, dt)
            step = check_transform(T_n_next, "T_n_next")
        else:
            twist = self.twist.copy()
            step = se3_exp(twist * _check_dt(dt))
        self.pose = self.pose @ step
        self.twist = twist
        self.distance_m += float(np.linalg.norm(step[:3, 3]))
        return OdometryStep(self.pose.copy(), twist, float(dt), bool(measured))
