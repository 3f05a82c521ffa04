"""Correspondences: accuracy against the true match, motion bias, sampling contract."""

from __future__ import annotations

import numpy as np
import pytest

from dlfo.geometry import invert_transform, se3_exp
from dlfo.registration import DEFAULT_METHOD, RegistrationQuality, register_scans
from dlfo.registration.correspondences import (
    CorrespondenceParams,
    CorrespondenceQuality,
    fit_rigid_transform,
    implied_transform,
    sample_correspondences,
)
from dlfo.registration.errors import RegistrationError

M = 256
TRUE_MATCH_M = 0.05  # a pair is right if y_next is this close to the true match
MIN_RIGHT_FRACTION = 0.90
MAX_SPEED_BIAS_PCT = 2.0


def _true_next(c, T_true):
    T = invert_transform(T_true)
    return c.src.astype(np.float64) @ T[:3, :3].T + T[:3, 3]


def _speed_bias_pct(T_est, T_true):
    t = T_true[:3, 3]
    return (T_est[:3, 3] @ t / (t @ t) - 1.0) * 100.0


@pytest.fixture(scope="module")
def registered(pairs16, reg_params):
    return [
        (p, register_scans(p.scan_n, p.scan_next, DEFAULT_METHOD, None, reg_params))
        for p in pairs16
    ]


def test_pairs_match_truth_and_carry_no_speed_bias(registered):
    right, bias = [], []
    for k, (p, r) in enumerate(registered):
        c = sample_correspondences(p.scan_n, p.scan_next, r, M, np.random.default_rng(k))
        assert c.quality == CorrespondenceQuality.GOOD and c.count == M
        err = np.linalg.norm(c.dst - _true_next(c, p.T_true), axis=1)
        right.append(np.mean(err < TRUE_MATCH_M))
        bias.append(_speed_bias_pct(implied_transform(c.src, c.dst), p.T_true))
    assert min(right) >= MIN_RIGHT_FRACTION
    assert abs(np.mean(bias)) < MAX_SPEED_BIAS_PCT


def test_nearest_point_pairs_under_report_motion(registered):
    # The classic nearest-measured-point pairs snap onto the sensor's sampling pattern.
    prm = CorrespondenceParams(pairing="nearest_point")
    nn_bias, pp_bias = [], []
    for k, (p, r) in enumerate(registered[:10]):
        nn = sample_correspondences(p.scan_n, p.scan_next, r, M, np.random.default_rng(k), prm)
        pp = sample_correspondences(p.scan_n, p.scan_next, r, M, np.random.default_rng(k))
        nn_bias.append(_speed_bias_pct(implied_transform(nn.src, nn.dst), p.T_true))
        pp_bias.append(_speed_bias_pct(implied_transform(pp.src, pp.dst), p.T_true))
    assert np.mean(nn_bias) < -3.0
    assert abs(np.mean(pp_bias)) < abs(np.mean(nn_bias)) / 3.0


def test_normals_are_unit_and_pairs_lie_on_the_plane(registered):
    p, r = registered[0]
    c = sample_correspondences(p.scan_n, p.scan_next, r, M, np.random.default_rng(0))
    np.testing.assert_allclose(np.linalg.norm(c.dst_normals, axis=1), 1.0, atol=1e-5)
    # y_next differs from the mapped y_n only along the normal (point-to-plane projection).
    T = invert_transform(r.T_n_next)
    moved = c.src.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    d = c.dst - moved
    along = d - np.einsum("ij,ij->i", d, c.dst_normals)[:, None] * c.dst_normals
    assert np.abs(along).max() < 1e-4
    assert c.src.dtype == np.float32 and c.dst.shape == (M, 3)


def test_two_seeds_differ_same_seed_repeats(registered):
    p, r = registered[2]
    a = sample_correspondences(p.scan_n, p.scan_next, r, M, np.random.default_rng(1))
    b = sample_correspondences(p.scan_n, p.scan_next, r, M, np.random.default_rng(2))
    a2 = sample_correspondences(p.scan_n, p.scan_next, r, M, np.random.default_rng(1))
    assert not np.array_equal(a.src, b.src)
    np.testing.assert_array_equal(a.src, a2.src)
    np.testing.assert_array_equal(a.dst, a2.dst)
    # sampled without replacement
    assert len(np.unique(a.src, axis=0)) == M


def test_never_zero_filled_and_respects_m(registered):
    p, r = registered[3]
    for m in (1, 17, 500):
        c = sample_correspondences(p.scan_n, p.scan_next, r, m, np.random.default_rng(m))
        assert c.count == m and c.requested == m and c.complete
        assert np.isfinite(c.src).all() and np.isfinite(c.dst).all()
        assert not np.any(np.all(c.src == 0.0, axis=1))
        assert not np.any(np.all(c.dst == 0.0, axis=1))


def test_fewer_inliers_than_m_returns_fewer_with_flag(registered):
    p, r = registered[4]
    huge = p.scan_n.points.shape[0] + 10
    c = sample_correspondences(p.scan_n, p.scan_next, r, huge, np.random.default_rng(0))
    assert 0 < c.count < huge and not c.complete
    assert c.quality == CorrespondenceQuality.FEW_INLIERS
    assert c.inliers_available == c.count
    assert c.src.shape == c.dst.shape == c.dst_normals.shape == (c.count, 3)
    assert not np.any(np.all(c.src == 0.0, axis=1))


def test_flagged_registration_gives_poor_pairs(registered):
    p, r = registered[0]
    from dataclasses import replace

    bad = replace(r, quality=RegistrationQuality.LOW_FITNESS)
    c = sample_correspondences(p.scan_n, p.scan_next, bad, 32, np.random.default_rng(0))
    assert c.quality == CorrespondenceQuality.POOR


def test_wrong_transform_finds_fewer_inliers(registered):
    p, r = registered[0]
    off = r.T_n_next @ se3_exp(np.array([0.4, 0.3, 0.0, 0.0, 0.0, 0.3]))
    good = sample_correspondences(p.scan_n, p.scan_next, r, 10**6, np.random.default_rng(0))
    bad = sample_correspondences(p.scan_n, p.scan_next, off, 10**6, np.random.default_rng(0))
    assert bad.count < 0.6 * good.count


@pytest.mark.parametrize("m", [0, -3, 2.5, True])
def test_bad_m_raises(registered, m):
    p, r = registered[0]
    with pytest.raises(RegistrationError):
        sample_correspondences(p.scan_n, p.scan_next, r, m, np.random.default_rng(0))


def test_rng_must_be_a_generator(registered):
    p, r = registered[0]
    with pytest.raises(RegistrationError, match="Generator"):
        sample_correspondences(p.scan_n, p.scan_next, r, 8, 42)  # type: ignore[arg-type]


def test_kabsch_recovers_exact_transform_and_robust_fit_ignores_outliers():
    rng = np.random.default_rng(3)
    src = rng.uniform(-5, 5, size=(200, 3))
    T = se3_exp(np.array([0.05, -0.01, 0.002, 0.01, -0.02, 0.03]))
    dst = src @ T[:3, :3].T + T[:3, 3]
    np.testing.assert_allclose(fit_rigid_transform(src, dst), T, atol=1e-10)
    dst_out = dst.copy()
    dst_out[:20] += rng.normal(scale=1.0, size=(20, 3))  # 10 % gross outliers
    np.testing.assert_allclose(implied_transform(dst_out, src), T, atol=2e-3)
