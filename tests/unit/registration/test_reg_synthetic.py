"""The synthetic LiDAR is exact: hits lie on the analytic surfaces at the right ranges."""

from __future__ import annotations

import numpy as np

from dlfo.registration import synthetic as syn
from dlfo.registration.filtering import transform_points


def _world(points_sensor, T_world_body, robot):
    return transform_points(transform_points(points_sensor, robot.T_body_sensor), T_world_body)


def test_empty_room_hits_lie_on_walls_floor_ceiling():
    robot = syn.RobotGeometry(body_box_min=(-0.01, -0.01, 0.0), body_box_max=(0.01, 0.01, 0.01))
    scene = syn.Scene((-5.0, -4.0, 0.0), (6.0, 3.0, 2.5))
    lidar = syn.LidarModel(range_noise_m=0.0)
    T = syn.pose_xyz_yaw(0.5, -0.5, 0.0, 0.4)
    pts = _world(syn.simulate_scan(scene, T, np.random.default_rng(0), lidar, robot), T, robot)
    assert np.isfinite(pts).all() and pts.shape == (16 * 1024, 3)
    lo, hi = np.array(scene.room_min), np.array(scene.room_max)
    on_surface = np.min(np.abs(np.c_[pts - lo, pts - hi]), axis=1)
    assert on_surface.max() < 1e-4


def test_box_and_cylinder_ranges_are_exact():
    robot = syn.RobotGeometry(
        body_box_min=(-0.01, -0.01, 0.0),
        body_box_max=(0.01, 0.01, 0.01),
        T_body_sensor=syn.pose_xyz_yaw(0.0, 0.0, 1.0, 0.0),
    )
    lidar = syn.LidarModel(
        rings=1, columns=4, elevation_min_deg=0.0, elevation_max_deg=0.0, range_noise_m=0.0
    )
    # beams at azimuth 0, 90, 180, 270 deg; a box ahead (+x), a cylinder to the left (+y)
    scene = syn.Scene(
        (-50, -50, 0),
        (50, 50, 5),
        boxes=(syn.Box((4.0, 0.0, 1.0), (0.5, 0.5, 1.0), 0.0),),
        cylinders=(syn.Cylinder((0.0, 3.0), 0.25, 0.0, 2.0),),
    )
    pts = syn.simulate_scan(scene, np.eye(4), np.random.default_rng(0), lidar, robot)
    r = np.linalg.norm(pts, axis=1)
    np.testing.assert_allclose(r, [3.5, 2.75, 50.0, 50.0], atol=1e-9)


def test_range_noise_and_misses():
    robot = syn.RobotGeometry()
    scene = syn.Scene((-5, -5, 0), (5, 5, 3))
    far = syn.LidarModel(max_range_m=2.0, range_noise_m=0.0)
    pts = syn.simulate_scan(scene, np.eye(4), np.random.default_rng(0), far, robot)
    r = np.linalg.norm(pts, axis=1)
    assert np.isnan(pts).any() and np.nanmax(r) <= 2.0
    noisy = syn.LidarModel(range_noise_m=0.01)
    exact = syn.LidarModel(range_noise_m=0.0)
    a = syn.simulate_scan(scene, np.eye(4), np.random.default_rng(1), noisy, robot)
    b = syn.simulate_scan(scene, np.eye(4), np.random.default_rng(1), exact, robot)
    d = np.linalg.norm(a, axis=1) - np.linalg.norm(b, axis=1)
    assert 0.008 < d.std() < 0.012 and abs(d.mean()) < 1e-3


def test_scan_pair_ground_truth_convention():
    rng = np.random.default_rng(3)
    scene = syn.random_room(rng)
    pair = syn.scan_pair(scene, rng, speed=1.0, dt=0.05)
    np.testing.assert_allclose(
        pair.T_world_body_n @ pair.T_n_next, pair.T_world_body_next, atol=1e-12
    )
    assert 0.049 < pair.T_n_next[0, 3] < 0.0501
