"""Rotations and rigid transforms in numpy (float64): the bottom layer of dlfo.

This package imports nothing else from dlfo. Its torch twin, batched and differentiable, is
:mod:`dlfo.geometry.tensor` (torch is imported only there, never by ``import dlfo.geometry``);
both halves share the thresholds below.

Conventions:

- ``R`` (3, 3) maps body coordinates to the parent (world) frame; the rows of R are r1, r2, r3
  (DLFO paper Sec. 2), so a row-major flatten gives the 9 rotation entries of the state q.
- ``hat(w) @ x == cross(w, x)``; ``vee`` reads the skew part of a matrix (inverse of hat).
- A rotation vector ``w`` (3,) is theta * axis [rad]; :func:`so3_log` returns theta in [0, pi].
- Quaternions are (w, x, y, z) and unit.
- A 4x4 homogeneous transform ``T_a_b = [[R, t], [0, 1]]`` maps coordinates in frame b into
  frame a: ``p_a = R p_b + t``.
- A twist xi (6,) = (rho [m], phi [rad]) (translation first), ``T = se3_exp(xi)``.
- Yaw is the rotation about the parent's z axis [rad]; ``rpy_to_matrix`` is
  Rz(yaw) Ry(pitch) Rx(roll).

No scipy ``logm`` / ``expm``: a control step calls these several times and the closed forms
cost microseconds, with no complex-branch failures near pi.
"""

from __future__ import annotations

import math

import numpy as np

#: Below this rotation angle [rad] the exp / log / Jacobian coefficients use their Taylor
#: series (relative error < 1e-16 there). Shared by the numpy and the torch half.
SMALL_ANGLE_RAD = 1e-4
#: Within this distance [rad] of pi, :func:`so3_log` reads the axis from the symmetric part
#: of R, because the skew part (2 sin(theta) axis) vanishes there.
NEAR_PI_RAD = 1e-3


# --------------------------------------------------------------------------- so(3) algebra


def hat(w: np.ndarray) -> np.ndarray:
    """(..., 3) vector -> (..., 3, 3) skew-symmetric matrix with ``hat(w) @ x == w x x``.

    Raises:
        ValueError: the last axis is not of length 3.
    """
    w = np.asarray(w, dtype=float)
    if w.shape[-1:] != (3,):
        raise ValueError(f"hat expects (..., 3), got shape {w.shape}")
    out = np.zeros(w.shape[:-1] + (3, 3))
    out[..., 0, 1] = -w[..., 2]
    out[..., 0, 2] = w[..., 1]
    out[..., 1, 0] = w[..., 2]
    out[..., 1, 2] = -w[..., 0]
    out[..., 2, 0] = -w[..., 1]
    out[..., 2, 1] = w[..., 0]
    return out


def vee(W: np.ndarray) -> np.ndarray:
    """(..., 3, 3) matrix -> (..., 3) vector of its skew part (exact inverse of :func:`hat`).

    Raises:
        ValueError: the last two axes are not (3, 3).
    """
    W = np.asarray(W, dtype=float)
    if W.shape[-2:] != (3, 3):
        raise ValueError(f"vee expects (..., 3, 3), got shape {W.shape}")
    return 0.5 * np.stack(
        [W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0], W[..., 1, 0] - W[..., 0, 1]],
        axis=-1,
    )


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of (..., 3) arrays (broadcast); same as np.cross, with less call overhead."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a1 * b2 - a2 * b1
    out[..., 1] = a2 * b0 - a0 * b2
    out[..., 2] = a0 * b1 - a1 * b0
    return out


# --------------------------------------------------------------------------- SO(3)


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) [rad] -> rotation matrix (3, 3) by Rodrigues' formula.

    ``R = I + (sin t / t) W + ((1 - cos t) / t^2) W^2`` with ``W = hat(w)``, t = |w|; Taylor
    coefficients below :data:`SMALL_ANGLE_RAD`.

    Raises:
        ValueError: ``w`` is not of shape (3,).
    """
    w = np.asarray(w, dtype=float)
    if w.shape != (3,):
        raise ValueError(f"so3_exp expects shape (3,), got {w.shape}")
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


def rotation_angle(R: np.ndarray) -> float:
    """Angle [rad] of a (3, 3) rotation, in [0, pi] (atan2 form, robust to rounding)."""
    c = (np.trace(R) - 1.0) / 2.0
    s = np.linalg.norm([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
    return float(np.arctan2(s, c))


def so3_log(R: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) -> rotation vector (3,) with angle in [0, pi].

    Three regimes: Taylor series for theta < :data:`SMALL_ANGLE_RAD`; within
    :data:`NEAR_PI_RAD` of pi the axis from the symmetric part
    (R + R^T)/2 = cos(t) I + (1 - cos t) a a^T; elsewhere theta / (2 sin theta) vee(R - R^T).
    At theta = pi the axis is only defined up to sign: the tie-break makes its component of
    largest magnitude positive (so log(Rz(pi)) = (0, 0, pi)); slightly below pi the sign is
    taken from the skew part of R, which is still reliable at 1e-12 rad from pi.

    Raises:
        ValueError: ``R`` is not of shape (3, 3).
    """
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3):
        raise ValueError(f"so3_log expects shape (3, 3), got {R.shape}")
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


def project_to_so3(A: np.ndarray) -> np.ndarray:
    """Nearest rotation (Frobenius norm) to (..., 3, 3) matrices, by SVD with det = +1."""
    U, _, Vt = np.linalg.svd(A)
    det = np.linalg.det(U @ Vt)
    U = U.copy()
    U[..., :, 2] *= det[..., None] if np.ndim(det) else det
    return U @ Vt


def rot_z(yaw: float) -> np.ndarray:
    """Rotation (3, 3) about the parent z axis by ``yaw`` [rad]."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def yaw_of_matrix(R: np.ndarray) -> float:
    """Heading [rad] of the body x axis projected on the parent xy plane, in (-pi, pi]."""
    return float(np.arctan2(R[1, 0], R[0, 0]))


def wrap_angle(a: float | np.ndarray) -> float | np.ndarray:
    """Wrap an angle [rad] (scalar or array) to [-pi, pi)."""
    if isinstance(a, np.ndarray):
        return (a + np.pi) % (2.0 * np.pi) - np.pi
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def rpy_to_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """(3, 3) rotation R = Rz(yaw) Ry(pitch) Rx(roll) from roll, pitch, yaw [rad] (fixed axes)."""
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


# --------------------------------------------------------------------------- quaternions


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(4,) quaternion (w, x, y, z), normalised here -> (3, 3) rotation matrix."""
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix -> (4,) unit quaternion (w, x, y, z) with w >= 0.

    Uses the numerically stable branch on the largest diagonal term (Shepperd's method).
    """
    R = np.asarray(R, dtype=float)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s])
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(max(1.0 + R[i, i] - R[j, j] - R[k, k], 1e-300))
        q = np.empty(4)
        q[0] = (R[k, j] - R[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (R[j, i] + R[i, j]) / s
        q[1 + k] = (R[k, i] + R[i, k]) / s
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def yaw_to_quat(yaw: float) -> np.ndarray:
    """(4,) quaternion (w, x, y, z) of a rotation by ``yaw`` [rad] about z."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


# --------------------------------------------------------------------------- SE(3)


def make_transform(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Assemble a (4, 4) transform from a (3, 3) rotation and a (3,) translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t).reshape(3)
    return T


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (4, 4) transform (exact, using R^T)."""
    R, t = T[:3, :3], T[:3, 3]
    return make_transform(R.T, -R.T @ t)


def transform_points(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply a (4, 4) transform to (N, 3) points -> (N, 3)."""
    return pts @ T[:3, :3].T + T[:3, 3]


def left_jacobian_inverse(w: np.ndarray) -> np.ndarray:
    """(3, 3) inverse left Jacobian V^-1 of SO(3) at the rotation vector ``w`` (3,) [rad].

    ``V^-1 = I - W / 2 + c W^2`` with ``c = (1 - (t/2) cot(t/2)) / t^2`` (series
    1/12 + t^2/720 below :data:`SMALL_ANGLE_RAD`); the translation part of se3_log is V^-1 t.
    """
    theta = float(np.linalg.norm(w))
    K = hat(w)
    if theta < SMALL_ANGLE_RAD:
        coef = 1.0 / 12.0 + theta * theta / 720.0
    else:
        half = theta / 2.0
        coef = (1.0 - half * np.cos(half) / np.sin(half)) / theta**2
    return np.eye(3) - K / 2.0 + coef * K @ K


def se3_log(T: np.ndarray) -> np.ndarray:
    """Twist (6,) = (rho [m], phi [rad]) with ``T = se3_exp([rho; phi])``, T (4, 4).

    Dividing by a time step gives the constant body twist (v, omega) that moves frame ``a``
    onto frame ``b`` of ``T_a_b`` in that time, expressed in frame ``a``.
    """
    phi = so3_log(T[:3, :3])
    rho = left_jacobian_inverse(phi) @ T[:3, 3]
    return np.concatenate([rho, phi])


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """(4, 4) transform of a twist (6,) = (rho [m], phi [rad]); inverse of :func:`se3_log`.

    Translation ``V rho`` with the left Jacobian
    ``V = I + ((1 - cos t) / t^2) W + ((t - sin t) / t^3) W^2`` (series below
    :data:`SMALL_ANGLE_RAD`).
    """
    rho, phi = np.asarray(xi[:3], dtype=np.float64), np.asarray(xi[3:], dtype=np.float64)
    theta = float(np.linalg.norm(phi))
    K = hat(phi)
    if theta < SMALL_ANGLE_RAD:
        t2 = theta * theta
        V = np.eye(3) + (0.5 - t2 / 24.0) * K + (1.0 / 6.0 - t2 / 120.0) * K @ K
    else:
        V = (
            np.eye(3)
            + (1.0 - np.cos(theta)) / theta**2 * K
            + (theta - np.sin(theta)) / theta**3 * K @ K
        )
    return make_transform(so3_exp(phi), V @ rho)


def kabsch(
    src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least-squares rigid fit ``dst ~ R src + t`` (Kabsch / Umeyama, no scale).

    Args:
        src, dst: (K, 3) corresponding points, K >= 3 and not collinear (not checked).
        weights: (K,) non-negative weights; ``None`` = uniform.

    Returns:
        R (3, 3) rotation with det = +1 and t (3,).
    """
    a, b = np.asarray(src, dtype=np.float64), np.asarray(dst, dtype=np.float64)
    w = np.ones(a.shape[0]) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / max(w.sum(), 1e-300)
    ca, cb = w @ a, w @ b  # (3,) weighted centroids
    H = (a - ca).T @ ((b - cb) * w[:, None])  # (3, 3) cross-covariance
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return R, cb - R @ ca
