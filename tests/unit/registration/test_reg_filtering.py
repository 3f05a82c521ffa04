"""Filtering: NaN removal, crops, voxel grid, sensor -> body, typed errors."""

from __future__ import annotations

import numpy as np
import pydantic
import pytest

from dlfo.registration import prepare_scan
from dlfo.registration import synthetic as syn
from dlfo.registration.errors import (
    EmptyCloudError,
    InvalidCloudError,
    InvalidTransformError,
    RegistrationError,
    TooFewPointsError,
)
from dlfo.registration.filtering import (
    FilterParams,
    crop_box,
    crop_range,
    drop_nonfinite,
    preprocess_scan,
    transform_points,
    voxel_downsample,
)


def test_drop_nonfinite_keeps_order_and_float32():
    pts = np.array([[1, 2, 3], [np.nan, 0, 0], [4, 5, 6], [0, np.inf, 0], [7, 8, -np.inf]], float)
    out = drop_nonfinite(pts)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, [[1, 2, 3], [4, 5, 6]])
    assert np.isnan(pts[1, 0])  # input untouched


def test_crop_range_inclusive_bounds():
    pts = np.array([[0.2, 0, 0], [0.5, 0, 0], [0, 3, 4], [10, 0, 0], [0, 0, 10.001]], np.float32)
    out = crop_range(pts, 0.5, 10.0)
    np.testing.assert_allclose(out, [[0.5, 0, 0], [0, 3, 4], [10, 0, 0]])
    with pytest.raises(InvalidCloudError):
        crop_range(pts, 2.0, 1.0)


def test_crop_box_removes_or_keeps_inside():
    pts = np.array([[0, 0, 0], [1, 1, 1], [0.5, -0.5, 0.2], [2, 0, 0]], float)
    lo, hi = np.array([-1, -1, -1]), np.array([1, 1, 1])
    np.testing.assert_array_equal(crop_box(pts, lo, hi), [[2, 0, 0]])
    assert len(crop_box(pts, lo, hi, keep_inside=True)) == 3
    with pytest.raises(InvalidCloudError):
        crop_box(pts, hi, lo)


def test_transform_points_matches_matrix_product():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(50, 3))
    T = syn.pose_xyz_yaw(0.3, -0.2, 0.5, 0.7)
    want = (T @ np.c_[pts, np.ones(50)].T).T[:, :3]
    np.testing.assert_allclose(transform_points(pts, T), want, atol=1e-6)
    bad = T.copy()
    bad[:3, :3] *= 1.1
    with pytest.raises(InvalidTransformError):
        transform_points(pts, bad)
    with pytest.raises(InvalidTransformError):
        transform_points(pts, np.eye(3))
    nan_T = T.copy()
    nan_T[0, 3] = np.nan
    with pytest.raises(InvalidTransformError):
        transform_points(pts, nan_T)


def test_voxel_downsample_one_point_per_voxel():
    rng = np.random.default_rng(1)
    # 3 clusters well inside 3 distinct 1 m voxels
    centres = np.array([[0.5, 0.5, 0.5], [3.5, 0.5, 0.5], [0.5, 5.5, 0.5]])
    pts = np.concatenate([c + rng.uniform(-0.1, 0.1, size=(40, 3)) for c in centres])
    out = voxel_downsample(pts, 1.0)
    assert out.dtype == np.float32 and out.shape == (3, 3)
    np.testing.assert_allclose(np.sort(out, axis=0), np.sort(centres, axis=0), atol=0.05)
    assert voxel_downsample(np.zeros((0, 3)), 0.2).shape == (0, 3)
    with pytest.raises(InvalidCloudError):
        voxel_downsample(pts, 0.0)


def test_preprocess_scan_removes_self_hits_and_maps_to_body(robot, filter_params):
    rng = np.random.default_rng(2)
    scene = syn.random_room(rng)
    T = syn.random_free_pose(scene, rng)
    raw = syn.simulate_scan(scene, T, rng, robot=robot)
    assert raw.shape == (16 * 1024, 3)  # organised: one row per beam
    body_unfiltered = transform_points(drop_nonfinite(raw), robot.T_body_sensor)
    lo, hi = np.array(robot.body_box_min), np.array(robot.body_box_max)
    self_hits = np.all((body_unfiltered >= lo - 1e-3) & (body_unfiltered <= hi + 1e-3), axis=1)
    assert self_hits.sum() > 50  # the chassis is seen by the low beams
    out = preprocess_scan(raw, robot.T_body_sensor, filter_params)
    assert out.dtype == np.float32
    inside = np.all((out >= lo) & (out <= hi), axis=1)
    assert not inside.any()
    # body-frame floor points are at z ~ 0 (the body origin is on the ground)
    assert abs(np.median(out[out[:, 2] < 0.05, 2])) < 0.01


def test_preprocess_scan_typed_errors():
    with pytest.raises(EmptyCloudError) as e:
        preprocess_scan(np.zeros((0, 3)))
    assert e.value.stage == "finite" and e.value.count == 0
    with pytest.raises(EmptyCloudError):
        preprocess_scan(np.full((1000, 3), np.nan))
    with pytest.raises(TooFewPointsError) as e2:
        preprocess_scan(np.random.default_rng(0).uniform(1, 5, size=(20, 3)))
    assert e2.value.count == 20 and e2.value.required == FilterParams().min_points
    # all points beyond max range
    with pytest.raises(EmptyCloudError) as e3:
        preprocess_scan(np.full((500, 3), 100.0), params=FilterParams(max_range_m=50.0))
    assert e3.value.stage == "range_crop"
    with pytest.raises(InvalidCloudError):
        preprocess_scan(np.zeros((10, 2)))
    with pytest.raises(InvalidCloudError):
        preprocess_scan(np.array([["a", "b", "c"]]))
    assert issubclass(TooFewPointsError, EmptyCloudError)
    assert issubclass(EmptyCloudError, RegistrationError)


def test_prepare_scan_typed_errors():
    with pytest.raises(EmptyCloudError):
        prepare_scan(np.zeros((0, 3)))
    with pytest.raises(EmptyCloudError):
        prepare_scan(np.full((300, 3), np.nan))
    # 500 points in one voxel: too few after downsampling
    with pytest.raises(TooFewPointsError) as e:
        prepare_scan(np.random.default_rng(0).uniform(0, 0.01, size=(500, 3)))
    assert e.value.stage == "prepare_downsample"


def test_filter_params_validation():
    with pytest.raises(pydantic.ValidationError):
        FilterParams(min_range_m=5.0, max_range_m=1.0)
    with pytest.raises(pydantic.ValidationError):
        FilterParams(body_box_min=(0, 0, 0))
    with pytest.raises(pydantic.ValidationError):
        FilterParams(body_box_min=(1, 0, 0), body_box_max=(0, 1, 1))
