"""Odometry composition, finite-difference twist, and drift over a 250-step drive."""

from __future__ import annotations

import numpy as np
import pytest

from dlfo.geometry import invert_transform, se3_exp, se3_log, so3_exp, so3_log
from dlfo.registration import DEFAULT_METHOD, Registrar
from dlfo.registration import synthetic as syn
from dlfo.registration.errors import InvalidTransformError, RegistrationError
from dlfo.registration.filtering import preprocess_scan
from dlfo.registration.odometry import LidarOdometry, body_twist

DT = 0.05
MAX_DRIFT_FRACTION = 0.02  # of distance travelled


def test_twist_of_an_arc_is_exact():
    v, w = 1.2, 0.7
    T = syn.unicycle_step(v, w, DT)
    np.testing.assert_allclose(body_twist(T, DT), [v, 0, 0, 0, 0, w], atol=1e-12)


def test_composition_and_twist_per_step():
    rng = np.random.default_rng(0)
    steps = [se3_exp(rng.normal(scale=0.05, size=6)) for _ in range(20)]
    T0 = syn.pose_xyz_yaw(1.0, 2.0, 0.0, 0.3)
    odo = LidarOdometry(T0)
    want = T0.copy()
    for S in steps:
        out = odo.update(S, DT)
        want = want @ S
        np.testing.assert_allclose(out.T_odom_body, want, atol=1e-12)
        np.testing.assert_allclose(se3_exp(out.twist * DT), S, atol=1e-12)
        assert out.measured
    assert odo.distance_m == pytest.approx(sum(np.linalg.norm(S[:3, 3]) for S in steps))
    odo.reset()
    np.testing.assert_array_equal(odo.pose, T0)


def test_unmeasured_step_extrapolates_previous_twist():
    odo = LidarOdometry()
    S = syn.unicycle_step(1.0, 0.5, DT)
    odo.update(S, DT)
    garbage = syn.pose_xyz_yaw(5.0, 5.0, 0.0, 2.0)
    out = odo.update(garbage, DT, measured=False)
    assert not out.measured
    np.testing.assert_allclose(out.T_odom_body, S @ S, atol=1e-12)


@pytest.mark.parametrize("dt", [0.0, -0.05, float("nan"), float("inf")])
def test_bad_dt_raises(dt):
    with pytest.raises(RegistrationError):
        body_twist(np.eye(4), dt)


def test_bad_transform_raises():
    with pytest.raises(InvalidTransformError):
        LidarOdometry().update(np.zeros((4, 4)), DT)


def test_se3_so3_roundtrips():
    rng = np.random.default_rng(1)
    for _ in range(50):
        xi = rng.normal(scale=0.8, size=6)
        np.testing.assert_allclose(se3_log(se3_exp(xi)), xi, atol=1e-9)
    near_pi = np.array([0.0, 0.0, np.pi - 1e-6])
    np.testing.assert_allclose(so3_exp(so3_log(so3_exp(near_pi))), so3_exp(near_pi), atol=1e-6)
    T = se3_exp(rng.normal(size=6))
    np.testing.assert_allclose(invert_transform(T) @ T, np.eye(4), atol=1e-12)


@pytest.mark.timeout(180)
def test_odometry_drift_over_250_steps_below_2pct(robot, filter_params, reg_params):
    rng = np.random.default_rng(11)
    poses = syn.circuit_poses(250, dt=DT, speed=1.0, radius=3.0)
    scene = syn.random_room(rng, clear_radius=4.8)
    reg, odo = Registrar(DEFAULT_METHOD, reg_params), LidarOdometry()
    flagged = 0
    for T in poses:
        body = preprocess_scan(
            syn.simulate_scan(scene, T, rng, robot=robot), robot.T_body_sensor, filter_params
        )
        r = reg.push(body)
        if r is not None:
            odo.update(r.T_n_next, DT, r.ok)
            flagged += not r.ok
    true = invert_transform(poses[0]) @ poses[-1]
    drift = np.linalg.norm(odo.pose[:3, 3] - true[:3, 3])
    assert flagged == 0
    assert odo.distance_m == pytest.approx(12.5, rel=0.02)
    assert drift < MAX_DRIFT_FRACTION * odo.distance_m
    # twist of the last step: ~1 m/s forward, yaw rate ~ v / R (+ wobble)
    assert odo.twist[0] == pytest.approx(1.0, abs=0.05)
