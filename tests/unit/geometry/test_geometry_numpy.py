"""numpy half of dlfo.geometry against scipy's Rotation and exact identities."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dlfo import geometry as g


def _rotvecs(rng: np.random.Generator) -> list[np.ndarray]:
    """Random axes at angles spanning 0, the small-angle switch, generic values and pi."""
    angles = [0.0, 1e-12, 1e-8, 0.5 * g.SMALL_ANGLE_RAD, 2.0 * g.SMALL_ANGLE_RAD, 1e-3, 0.3,
              1.0, 2.0, 3.0, math.pi - 2.0 * g.NEAR_PI_RAD, math.pi - 0.5 * g.NEAR_PI_RAD,
              math.pi - 1e-6, math.pi - 1e-9]
    out = []
    for a in angles:
        for _ in range(8):
            axis = rng.normal(size=3)
            out.append(a * axis / np.linalg.norm(axis))
    return out


def _same_rotvec(w: np.ndarray, ref: np.ndarray, atol: float) -> bool:
    """Equal rotation vectors; at theta ~ pi also accept -ref (same rotation)."""
    if np.allclose(w, ref, atol=atol):
        return True
    return np.linalg.norm(ref) > math.pi - 1e-6 and np.allclose(w, -ref, atol=atol)


def test_hat_vee_cross() -> None:
    rng = np.random.default_rng(0)
    w, x = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    W = g.hat(w)
    assert W.shape == (5, 3, 3)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", W, x), np.cross(w, x), atol=1e-15)
    np.testing.assert_array_equal(W, -np.swapaxes(W, -1, -2))
    np.testing.assert_array_equal(g.vee(W), w)
    np.testing.assert_allclose(g.cross(w, x), np.cross(w, x), atol=1e-15)
    with pytest.raises(ValueError):
        g.hat(np.zeros(4))
    with pytest.raises(ValueError):
        g.vee(np.zeros((2, 2)))


def test_exp_matches_scipy() -> None:
    rng = np.random.default_rng(1)
    for w in _rotvecs(rng):
        R = g.so3_exp(w)
        np.testing.assert_allclose(R, Rotation.from_rotvec(w).as_matrix(), atol=1e-14)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)
        assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-14)
    with pytest.raises(ValueError):
        g.so3_exp(np.zeros(4))


def test_log_matches_scipy_including_near_zero_and_pi() -> None:
    rng = np.random.default_rng(2)
    for w in _rotvecs(rng):
        R = Rotation.from_rotvec(w).as_matrix()
        ref = Rotation.from_matrix(R).as_rotvec()
        out = g.so3_log(R)
        assert _same_rotvec(out, ref, atol=1e-9), (w, out, ref)
        assert g.rotation_angle(R) == pytest.approx(np.linalg.norm(w), abs=1e-9)
        # exp(log(R)) is R again, whatever the axis sign at pi.
        np.testing.assert_allclose(g.so3_exp(out), R, atol=1e-12)
    with pytest.raises(ValueError):
        g.so3_log(np.eye(2))


def test_log_at_exactly_pi_tie_break() -> None:
    Rz_pi = np.diag([-1.0, -1.0, 1.0])
    np.testing.assert_allclose(g.so3_log(Rz_pi), [0.0, 0.0, math.pi], atol=1e-15)
    axis = np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5])
    w = g.so3_log(g.so3_exp(math.pi * axis))
    assert np.linalg.norm(w) == pytest.approx(math.pi, abs=1e-12)
    assert _same_rotvec(w, math.pi * axis, atol=1e-7)


def test_small_angle_series_is_continuous_across_threshold() -> None:
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    below, above = 0.999999 * g.SMALL_ANGLE_RAD, 1.000001 * g.SMALL_ANGLE_RAD
    for a in (below, above):
        R, ref = g.so3_exp(a * axis), Rotation.from_rotvec(a * axis).as_matrix()
        np.testing.assert_allclose(R, ref, rtol=0, atol=2.3e-16)  # 2 ulp of the unit diagonal
        np.testing.assert_allclose(g.vee(R), g.vee(ref), rtol=1e-12, atol=0)  # sin(t) axis
        np.testing.assert_allclose(g.so3_log(g.so3_exp(a * axis)), a * axis, rtol=1e-10, atol=0)


def test_quaternions_match_scipy() -> None:
    rng = np.random.default_rng(3)
    for w in _rotvecs(rng):
        rot = Rotation.from_rotvec(w)
        x, y, z, qw = rot.as_quat()  # scipy: scalar last
        q_ref = np.array([qw, x, y, z])
        q_ref = q_ref if q_ref[0] >= 0 else -q_ref
        q = g.matrix_to_quat(rot.as_matrix())
        assert q[0] >= 0.0
        # At w = 0 (theta = pi) q and -q are both valid.
        assert np.allclose(q, q_ref, atol=1e-12) or (abs(q[0]) < 1e-6 and np.allclose(q, -q_ref, atol=1e-12))
        np.testing.assert_allclose(g.quat_to_matrix(q_ref), rot.as_matrix(), atol=1e-14)
        np.testing.assert_allclose(g.quat_to_matrix(3.0 * q_ref), rot.as_matrix(), atol=1e-14)
    yaw = 0.7
    np.testing.assert_allclose(g.yaw_to_quat(yaw)[[1, 2, 3, 0]],
                               Rotation.from_euler("z", yaw).as_quat(), atol=1e-15)


def test_rpy_and_yaw_match_scipy() -> None:
    rng = np.random.default_rng(4)
    for roll, pitch, yaw in rng.uniform(-math.pi, math.pi, size=(50, 3)):
        ref = Rotation.from_euler("xyz", [roll, pitch, yaw]).as_matrix()  # extrinsic: Rz Ry Rx
        np.testing.assert_allclose(g.rpy_to_matrix(roll, pitch, yaw), ref, atol=1e-14)
        np.testing.assert_allclose(g.rot_z(yaw), Rotation.from_euler("z", yaw).as_matrix(),
                                   atol=1e-15)
        assert g.yaw_of_matrix(g.rot_z(yaw)) == pytest.approx(yaw, abs=1e-14)
    assert g.wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    np.testing.assert_allclose(g.wrap_angle(np.array([math.pi, -3 * math.pi / 2])),
                               [-math.pi, math.pi / 2])


def test_project_to_so3_constraints_and_reflection() -> None:
    rng = np.random.default_rng(5)
    R = Rotation.random(6, random_state=6).as_matrix()
    noisy = R + 1e-3 * rng.normal(size=R.shape)
    P = g.project_to_so3(noisy)
    np.testing.assert_allclose(np.swapaxes(P, -1, -2) @ P, np.broadcast_to(np.eye(3), P.shape),
                               atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(P), 1.0, atol=1e-14)
    np.testing.assert_allclose(P, R, atol=3e-3)
    np.testing.assert_allclose(g.project_to_so3(R), R, atol=1e-14)
    # A reflection is projected to a proper rotation (det +1), single and batched.
    assert np.linalg.det(g.project_to_so3(np.diag([1.0, 1.0, -1.0]))) == pytest.approx(1.0)
    # A single (3, 3) matrix gives the same as its slot in the batch.
    single = g.project_to_so3(noisy[0])
    np.testing.assert_allclose(single, P[0], atol=1e-15)


def test_se3_exp_log_round_trip_and_left_jacobian() -> None:
    rng = np.random.default_rng(7)
    for phi in _rotvecs(rng)[:-16]:  # away from pi, where the log axis sign is free
        rho = rng.normal(size=3)
        xi = np.concatenate([rho, phi])
        T = g.se3_exp(xi)
        np.testing.assert_allclose(T[:3, :3], Rotation.from_rotvec(phi).as_matrix(), atol=1e-14)
        np.testing.assert_allclose(g.se3_log(T), xi, atol=1e-9)
        np.testing.assert_allclose(g.invert_transform(T) @ T, np.eye(4), atol=1e-12)
        # V^-1 from se3_exp's translation: V rho = t, so V^-1 t = rho.
        np.testing.assert_allclose(g.left_jacobian_inverse(phi) @ T[:3, 3], rho, atol=1e-10)
    pts = rng.normal(size=(4, 3))
    T = g.make_transform(g.so3_exp(np.array([0.1, 0.2, 0.3])), np.array([1.0, 2.0, 3.0]))
    np.testing.assert_allclose(g.transform_points(T, pts), pts @ T[:3, :3].T + T[:3, 3])


def test_kabsch_recovers_exact_transform() -> None:
    rng = np.random.default_rng(8)
    R = Rotation.random(random_state=9).as_matrix()
    t = rng.normal(size=3)
    src = rng.normal(size=(30, 3))
    dst = src @ R.T + t
    R_fit, t_fit = g.kabsch(src, dst)
    np.testing.assert_allclose(R_fit, R, atol=1e-12)
    np.testing.assert_allclose(t_fit, t, atol=1e-12)
    assert np.linalg.det(R_fit) == pytest.approx(1.0)
    # A zero weight removes a gross outlier exactly.
    dst[0] += 10.0
    w = np.ones(30)
    w[0] = 0.0
    R_w, t_w = g.kabsch(src, dst, w)
    np.testing.assert_allclose(R_w, R, atol=1e-12)
    np.testing.assert_allclose(t_w, t, atol=1e-12)
    # A mirror-image point set still gives a proper rotation.
    R_m, _ = g.kabsch(src, src * np.array([1.0, 1.0, -1.0]))
    assert np.linalg.det(R_m) == pytest.approx(1.0)


def test_import_loads_no_torch() -> None:
    import subprocess
    import sys

    code = "import sys, dlfo.geometry; assert 'torch' not in sys.modules, 'torch loaded'"
    subprocess.run([sys.executable, "-c", code], check=True)
