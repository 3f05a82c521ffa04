"""SE(3) functions for 4x4 homogeneous transforms (numpy, float64).

A transform ``T_a_b`` maps coordinates in frame ``b`` into frame ``a``: ``p_a = R p_b + t``.
"""

from __future__ import annotations

import numpy as np

#: Below this rotation angle [rad] the series expansions of the SO(3)/SE(3) maps are used.
SMALL_ANGLE_RAD = 1e-6


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Assemble a (4, 4) transform from a (3, 3) rotation and a (3,) translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t).reshape(3)
    return T


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (4, 4) transform (exact, using R^T)."""
    R, t = T[:3, :3], T[:3, 3]
    return make_transform(R.T, -R.T @ t)


def hat(w: np.ndarray) -> np.ndarray:
    """(3,) -> (3, 3) skew-symmetric matrix with ``hat(w) @ v == cross(w, v)``."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def rotation_angle(R: np.ndarray) -> float:
    """Angle [rad] of a (3, 3) rotation, in [0, pi] (robust to rounding)."""
    c = (np.trace(R) - 1.0) / 2.0
    s = np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
    return float(np.arctan2(s, c))


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) [rad] of a (3, 3) rotation (axis * angle)."""
    theta = rotation_angle(R)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if theta < SMALL_ANGLE_RAD:
        return v / 2.0
    if np.pi - theta < 1e-4:
        # Near pi the antisymmetric part vanishes: take the axis from R + I.
        M = (R + np.eye(3)) / 2.0
        axis = M[:, int(np.argmax(np.diag(M)))]
        axis = axis / np.linalg.norm(axis)
        return axis * theta
    return v * theta / (2.0 * np.sin(theta))


def so3_exp(w: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of a rotation vector ``w`` (3,) [rad] (Rodrigues)."""
    theta = float(np.linalg.norm(w))
    K = hat(w)
    if theta < SMALL_ANGLE_RAD:
        return np.eye(3) + K + K @ K / 2.0
    return np.eye(3) + np.sin(theta) / theta * K + (1.0 - np.cos(theta)) / theta**2 * K @ K


def _left_jacobian_inv(w: np.ndarray) -> np.ndarray:
    """Inverse left Jacobian of SO(3) at ``w`` (3,)."""
    theta = float(np.linalg.norm(w))
    K = hat(w)
    if theta < SMALL_ANGLE_RAD:
        return np.eye(3) - K / 2.0 + K @ K / 12.0
    half = theta / 2.0
    coef = (1.0 - half * np.cos(half) / np.sin(half)) / theta**2
    return np.eye(3) - K / 2.0 + coef * K @ K


def se3_log(T: np.ndarray) -> np.ndarray:
    """Twist (6,) = (rho [m], phi [rad]) with ``T = exp([rho; phi])``.

    Dividing by a time step gives the constant body twist (v, omega) that moves frame ``a``
    onto frame ``b`` of ``T_a_b`` in that time, expressed in frame ``a``.
    """
    phi = so3_log(T[:3, :3])
    rho = _left_jacobian_inv(phi) @ T[:3, 3]
    return np.concatenate([rho, phi])


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """(4, 4) transform of a twist (6,) = (rho [m], phi [rad]); inverse of :func:`se3_log`."""
    rho, phi = np.asarray(xi[:3], dtype=np.float64), np.asarray(xi[3:], dtype=np.float64)
    theta = float(np.linalg.norm(phi))
    K = hat(phi)
    if theta < SMALL_ANGLE_RAD:
        V = np.eye(3) + K / 2.0 + K @ K / 6.0
    else:
        V = (
            np.eye(3)
            + (1.0 - np.cos(theta)) / theta**2 * K
            + (theta - np.sin(theta)) / theta**3 * K @ K
        )
    return make_transform(so3_exp(phi), V @ rho)


def transform_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    """Translation error [m] and rotation error [deg] of ``T_est`` against ``T_true``.

    Computed from ``E = inv(T_true) @ T_est``: ``|t_E|`` and the angle of ``R_E``.
    """
    E = invert(T_true) @ T_est
    return float(np.linalg.norm(E[:3, 3])), float(np.rad2deg(rotation_angle(E[:3, :3])))
