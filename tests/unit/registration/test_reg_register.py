"""Registration accuracy against exact synthetic ground truth, registry and quality flags."""

from __future__ import annotations

import numpy as np
import pytest

from dlfo.registration import (
    DEFAULT_METHOD,
    REGISTRATION_METHODS,
    Registrar,
    RegistrationQuality,
    get_method,
    method_available,
    prepare_scan,
    register_scans,
)
from dlfo.registration import synthetic as syn
from dlfo.registration.errors import (
    InvalidTransformError,
    MissingDependencyError,
    UnknownMethodError,
)
from dlfo.registration.filtering import preprocess_scan
from dlfo.registration.methods import METHOD_REQUIREMENTS
from dlfo.registration.transforms import transform_error

# Accuracy targets at 0.05 s of motion (~1 m/s), 1 cm range noise, on 95 % of pairs.
TRANS_TOL_M, ROT_TOL_DEG = 0.01, 0.3
# FPFH + FGR alone is a global, coarse method (~1.5-4 cm).
FGR_TRANS_TOL_M, FGR_ROT_TOL_DEG = 0.08, 1.0


def _errors(pairs, method, params, init_identity=True):
    errs, results = [], []
    for p in pairs:
        r = register_scans(
            p.scan_n, p.scan_next, method, None if init_identity else p.T_true, params
        )
        errs.append(transform_error(r.T_n_next, p.T_true))
        results.append(r)
    return np.array(errs), results


def test_default_method_accuracy_95pct(pairs16, reg_params):
    errs, results = _errors(pairs16, DEFAULT_METHOD, reg_params)
    assert np.percentile(errs[:, 0], 95) < TRANS_TOL_M
    assert np.percentile(errs[:, 1], 95) < ROT_TOL_DEG
    assert all(r.ok for r in results)
    assert min(r.fitness for r in results) > 0.8


def test_default_method_accuracy_at_2m_per_s(robot, filter_params, reg_params):
    from conftest import make_pairs

    pairs = make_pairs(77, robot, filter_params, reg_params, n_rooms=2, per_room=3, speed=2.0)
    errs, results = _errors(pairs, DEFAULT_METHOD, reg_params)
    assert errs[:, 0].max() < TRANS_TOL_M and errs[:, 1].max() < ROT_TOL_DEG
    assert all(r.ok for r in results)


@pytest.mark.parametrize("method", sorted(REGISTRATION_METHODS))
def test_every_registered_method_registers_a_pair(pairs16, reg_params, method):
    if not method_available(method):
        # the optional back-end fails with a typed error naming the package
        with pytest.raises(MissingDependencyError, match=METHOD_REQUIREMENTS[method]):
            _errors(pairs16[:1], method, reg_params)
        return
    fgr_only = method == "fgr"
    errs, results = _errors(pairs16[:3], method, reg_params)
    tol_t, tol_r = (FGR_TRANS_TOL_M, FGR_ROT_TOL_DEG) if fgr_only else (TRANS_TOL_M, ROT_TOL_DEG)
    assert errs[:, 0].max() < tol_t and errs[:, 1].max() < tol_r
    assert all(r.method == method for r in results)
    assert all(r.T_n_next.shape == (4, 4) for r in results)


def test_convention_forward_motion_is_positive_x(pairs16, reg_params):
    # T_n_next maps body(n+1) into body(n): driving forward, the new origin is ahead (+x).
    p = pairs16[0]
    r = register_scans(p.scan_n, p.scan_next, DEFAULT_METHOD, None, reg_params)
    assert p.T_true[0, 3] > 0.04
    assert r.T_n_next[0, 3] == pytest.approx(p.T_true[0, 3], abs=TRANS_TOL_M)
    # and the reverse registration gives the inverse
    back = register_scans(p.scan_next, p.scan_n, DEFAULT_METHOD, None, reg_params)
    e_t, e_r = transform_error(back.T_n_next @ r.T_n_next, np.eye(4))
    assert e_t < 2 * TRANS_TOL_M and e_r < 2 * ROT_TOL_DEG


def test_unknown_method_lists_valid_names():
    with pytest.raises(UnknownMethodError, match="icp"):
        get_method("ndt")
    with pytest.raises(UnknownMethodError):
        Registrar("ndt")


def test_bad_initial_guess_raises(pairs16, reg_params):
    p = pairs16[0]
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(InvalidTransformError):
        register_scans(p.scan_n, p.scan_next, "icp", bad, reg_params)


def test_icp_recovers_from_wrong_prior_via_fgr(pairs16, reg_params):
    # A prior 1.5 m / 40 deg off: ICP converges to a poor fit, FGR re-initialises it.
    p = pairs16[1]
    wrong = syn.pose_xyz_yaw(1.5, -1.0, 0.0, np.deg2rad(40.0))
    r = register_scans(p.scan_n, p.scan_next, "icp", wrong, reg_params)
    e_t, e_r = transform_error(r.T_n_next, p.T_true)
    assert r.quality == RegistrationQuality.REINITIALISED and r.ok
    assert e_t < TRANS_TOL_M and e_r < ROT_TOL_DEG


def test_non_overlapping_scans_are_flagged(robot, filter_params, reg_params):
    rng = np.random.default_rng(5)
    room_a = syn.random_room(rng)
    room_b = syn.corridor()
    a = syn.simulate_scan(room_a, syn.random_free_pose(room_a, rng), rng, robot=robot)
    b = syn.simulate_scan(room_b, np.eye(4), rng, robot=robot)
    sa = prepare_scan(preprocess_scan(a, robot.T_body_sensor, filter_params), reg_params)
    sb = prepare_scan(preprocess_scan(b, robot.T_body_sensor, filter_params), reg_params)
    for method in ("icp", "fgr"):
        r = register_scans(sa, sb, method, None, reg_params)
        assert not r.ok, (method, r)
        assert r.detail


def test_featureless_corridor_is_flagged_degenerate(robot, filter_params, reg_params):
    # Translation along a long, featureless corridor is unobservable.
    rng = np.random.default_rng(6)
    scene = syn.corridor()
    T0 = syn.pose_xyz_yaw(0.0, 0.0, 0.0, 0.0)
    T1 = T0 @ syn.unicycle_step(1.0, 0.0, 0.05)
    scans = [
        prepare_scan(
            preprocess_scan(
                syn.simulate_scan(scene, T, rng, robot=robot), robot.T_body_sensor, filter_params
            ),
            reg_params,
        )
        for T in (T0, T1)
    ]
    r = register_scans(scans[0], scans[1], "icp", None, reg_params)
    assert r.quality == RegistrationQuality.DEGENERATE and not r.ok
    assert r.conditioning < reg_params.min_conditioning


def test_registrar_streams_with_motion_prior(robot, filter_params, reg_params):
    rng = np.random.default_rng(8)
    scene = syn.random_room(rng)
    poses = syn.random_drive(scene, rng, 4)
    reg = Registrar(DEFAULT_METHOD, reg_params)
    results = [
        reg.push(
            preprocess_scan(
                syn.simulate_scan(scene, T, rng, robot=robot), robot.T_body_sensor, filter_params
            )
        )
        for T in poses
    ]
    assert results[0] is None
    for k, r in enumerate(results[1:], start=1):
        T_true = np.linalg.inv(poses[k - 1]) @ poses[k]
        e_t, e_r = transform_error(r.T_n_next, T_true)
        assert r.ok and e_t < TRANS_TOL_M and e_r < ROT_TOL_DEG
    np.testing.assert_allclose(reg.motion_prior, results[-1].T_n_next)
    reg.reset()
    assert reg.previous is None and np.array_equal(reg.motion_prior, np.eye(4))


def test_method_with_missing_package_fails_at_lookup(monkeypatch):
    from dlfo.registration import methods as reg_mod

    monkeypatch.setitem(reg_mod.REGISTRATION_METHODS, "fake", reg_mod.REGISTRATION_METHODS["icp"])
    monkeypatch.setitem(reg_mod.METHOD_REQUIREMENTS, "fake", "no_such_module_for_dlfo")
    assert not method_available("fake")
    with pytest.raises(MissingDependencyError, match="no_such_module_for_dlfo"):
        Registrar("fake")


def test_evaluate_flags_implausible_and_non_finite(pairs16, reg_params):
    from dlfo.registration.quality import MethodOutput, evaluate

    p = pairs16[0]
    jump = syn.pose_xyz_yaw(3.0, 0.0, 0.0, 0.0) @ p.T_true
    r = evaluate(p.scan_n, p.scan_next, MethodOutput(jump), "icp", reg_params, 0.0)
    assert r.quality == RegistrationQuality.IMPLAUSIBLE and not r.ok
    nan_T = np.full((4, 4), np.nan)
    r2 = evaluate(p.scan_n, p.scan_next, MethodOutput(nan_T), "icp", reg_params, 0.0)
    assert r2.quality == RegistrationQuality.FAILED and np.array_equal(r2.T_n_next, np.eye(4))
    good = evaluate(p.scan_n, p.scan_next, MethodOutput(p.T_true), "icp", reg_params, 0.0)
    assert good.quality == RegistrationQuality.GOOD
    assert good.inlier_rmse_m < 0.02  # ~ range noise when aligned
