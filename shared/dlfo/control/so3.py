"""Closed-form SO(3) maps: hat, vee, exp (Rodrigues) and log, robust near 0 and pi.

Conventions: a rotation R (3, 3) maps body to world; ``hat(w) @ x == cross(w, x)``. The log
returns the rotation vector w = theta * axis with theta in [0, pi]. At theta = pi the axis
is only defined up to sign; the tie-break makes the axis component of largest magnitude
positive (so log(Rz(pi)) = (0, 0, pi)), and for theta slightly below pi the sign is taken
from the skew part of R, which is still reliable at 1e-12 rad from pi.

No scipy ``logm`` / ``expm``: a control step calls these several times and the closed forms
cost microseconds instead of milliseconds, with no complex-branch failures near pi.
"""

from __future__ import annotations

import math

import numpy as np

from dlfo.control.errors import ControlInputError

#: Below this angle [rad] exp / log use Taylor series (relative error < 1e-16 there).
SMALL_ANGLE_RAD = 1e-4
#: Within this distance [rad] of pi the log reads the axis from the symmetric part of R.
NEAR_PI_RAD = 1e-3


def hat(w: np.ndarray) -> np.ndarray:
    """(..., 3) vector -> (..., 3, 3) skew-symmetric matrix with hat(w) @ x = w x x."""
    w = np.asarray(w, dtype=float)
    if w.shape[-1] != 3:
        raise ControlInputError(f"hat expects (..., 3), got shape {w.shape}")
    out = np.zeros(w.shape[:-1] + (3, 3))
    out[..., 0, 1] = -w[..., 2]
    out[..., 0, 2] = w[..., 1]
    out[..., 1, 0] = w[..., 2]
    out[..., 1, 2] = -w[..., 0]
    out[..., 2, 0] = -w[..., 1]
    out[..., 2, 1] = w[..., 0]
    return out


def vee(W: np.ndarray) -> np.ndarray:
    """(..., 3, 3) matrix -> (..., 3) vector of its skew part (exact inverse of hat)."""
    W = np.asarray(W, dtype=float)
    if W.shape[-2:] != (3, 3):
        raise ControlInputError(f"vee expects (..., 3, 3), got shape {W.shape}")
    return 0.5 * np.stack(
        [W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0], W[..., 1, 0] - W[..., 0, 1]],
        axis=-1,
    )


def exp(w: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) [rad] -> rotation matrix (3, 3) by Rodrigues' formula."""
    w = np.asarray(w, dtype=float)
    if w.shape != (3,):
        raise ControlInputError(f"exp expects shape (3,), got {w.shape}")
    theta2 = float(w @ w)
    theta = math.sqrt(theta2)
    if theta < SMALL_ANGLE_RAD:
        a = 1.0 - theta2 / 6.0  # sin(t)/t
        b = 0.5 - theta2 / 24.0  # (1 - cos t)/t^2
    else:
        a = math.sin(theta) / theta
        b = (1.0 - math.cos(theta)) / theta2
    W = hat(w)
    return np.eye(3) + a * W + b * (W @ W)


def log(R: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) -> rotation vector (3,) with angle in [0, pi].

    Three regimes: Taylor series for theta < SMALL_ANGLE_RAD, the symmetric part
    (R + R^T)/2 = cos(t) I + (1 - cos t) a a^T within NEAR_PI_RAD of pi, and the standard
    theta / (2 sin theta) * vee(R - R^T) elsewhere.
    """
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3):
        raise ControlInputError(f"log expects shape (3, 3), got {R.shape}")
    skew2 = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])  # 2 sin(t) a
    s = 0.5 * math.sqrt(float(skew2 @ skew2))
    c = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    theta = math.atan2(s, c)
    if theta < SMALL_ANGLE_RAD:
        return 0.5 * (1.0 + theta * theta / 6.0) * skew2
    if math.pi - theta > NEAR_PI_RAD:
        return (theta / (2.0 * math.sin(theta))) * skew2
    # Near pi: a a^T = (B - cos(t) I) / (1 - cos t), B the symmetric part.
    B = 0.5 * (R + R.T)
    aat = (B - c * np.eye(3)) / (1.0 - c)
    k = int(np.argmax(np.diag(aat)))
    axis = aat[:, k] / math.sqrt(max(aat[k, k], 1e-300))
    axis /= np.linalg.norm(axis)
    ref = float(axis @ skew2)
    if abs(ref) > 1e-14:
        if ref < 0.0:
            axis = -axis
    elif axis[int(np.argmax(np.abs(axis)))] < 0.0:
        axis = -axis
    return theta * axis


def rot_z(yaw: float) -> np.ndarray:
    """Rotation (3, 3) about the world z axis by ``yaw`` [rad]."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_of(R: np.ndarray) -> float:
    """Heading [rad] of the body x axis projected on the world xy plane, in (-pi, pi]."""
    return math.atan2(R[1, 0], R[0, 0])


def wrap_angle(a: float | np.ndarray) -> float | np.ndarray:
    """Wrap an angle [rad] (scalar or array) to [-pi, pi)."""
    if isinstance(a, np.ndarray):
        return (a + np.pi) % (2.0 * np.pi) - np.pi
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def project_to_so3(A: np.ndarray) -> np.ndarray:
    """Nearest rotation (Frobenius norm) to (..., 3, 3) matrices, by SVD with det = +1."""
    U, _, Vt = np.linalg.svd(A)
    det = np.linalg.det(U @ Vt)
    U = U.copy()
    U[..., :, 2] *= det[..., None] if np.ndim(det) else det
    return U @ Vt


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of (..., 3) arrays; same as np.cross, with far less call overhead."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a1 * b2 - a2 * b1
    out[..., 1] = a2 * b0 - a0 * b2
    out[..., 2] = a0 * b1 - a1 * b0
    return out
