"""LiDAR: known-wall ranges, self-exclusion, sensor frame, noise, determinism, motion skew."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from dlfo.sim.lidar import LidarScan, beam_directions
from dlfo.sim.mjcf import ROBOT_GEOM_GROUP
from dlfo.sim.params import LidarParams, SimParams
from dlfo.sim.robot import SimRobot
from dlfo.sim.world import WALL_TEST_FACE_X_M, WORLD_GEOM_GROUP

from .conftest import make_robot, noiseless_lidar

#: Extrinsics to check the sensor frame with: (translation [m], rpy [rad]).
EXTRINSICS = [
    ((0.0, 0.0, 0.30), (0.0, 0.0, 0.0)),
    ((0.12, -0.05, 0.35), (0.0, 0.0, 0.8)),
    ((-0.08, 0.06, 0.28), (0.1, -0.07, -2.2)),
]


def wall_robot(lidar: LidarParams, *, seed: int = 0) -> SimRobot:
    return make_robot(SimParams(lidar=lidar), world="wall_test", seed=seed)


def to_world(scan: LidarScan, robot: SimRobot) -> np.ndarray:
    """(N, 3) points mapped sensor -> body -> world with the robot's pose and the extrinsic."""
    t = robot.state().T_world_body @ scan.T_body_sensor
    return scan.points.astype(np.float64) @ t[:3, :3].T + t[:3, 3]


def wall_mask(scan: LidarScan, robot: SimRobot) -> np.ndarray:
    return np.array(
        [
            robot.model.geom_bodyid[g] == 0
            and robot.model.geom_type[g] == mujoco.mjtGeom.mjGEOM_BOX
            for g in scan.geom_id
        ]
    )


def test_beam_pattern() -> None:
    p = LidarParams()
    dirs = beam_directions(p)
    assert dirs.shape == (16 * 1024, 3)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=1), 1.0)
    elev = np.rad2deg(np.arcsin(dirs[:, 2])).reshape(16, 1024)
    np.testing.assert_allclose(elev[:, 0], np.linspace(-15.0, 15.0, 16))


@pytest.mark.parametrize(("translation", "rpy"), EXTRINSICS)
def test_points_in_sensor_frame_hit_known_wall(translation: tuple, rpy: tuple) -> None:
    robot = wall_robot(noiseless_lidar(translation_m=translation, rpy_rad=rpy))
    robot.reset(0.5, -0.4, 0.3)
    scan = robot.scan()
    world_pts = to_world(scan, robot)
    on_wall = wall_mask(scan, robot)
    assert on_wall.sum() > 1000
    np.testing.assert_allclose(world_pts[on_wall, 0], WALL_TEST_FACE_X_M, atol=1e-4)
    np.testing.assert_allclose(world_pts[~on_wall, 2], 0.0, atol=1e-4)  # the rest is floor
    # Sensor-frame coordinates are not world or body coordinates unless the mount is trivial.
    np.testing.assert_allclose(
        scan.T_world_sensor, robot.state().T_world_body @ scan.T_body_sensor, atol=1e-9
    )


def test_wall_ranges_match_geometry_within_noise() -> None:
    sigma = 0.01
    robot = wall_robot(LidarParams(range_noise_std_m=sigma, dropout_prob=0.0, n_threads=1))
    scan = robot.scan()
    on_wall = wall_mask(scan, robot)
    t_ws = scan.T_world_sensor
    dirs_w = beam_directions(robot.params.lidar).reshape(16, 1024, 3) @ t_ws[:3, :3].T
    d = dirs_w[scan.ring[on_wall], scan.azimuth_index[on_wall]]  # (M, 3) world ray directions
    expected = (WALL_TEST_FACE_X_M - t_ws[0, 3]) / d[:, 0]
    measured = scan.ranges[scan.ring[on_wall], scan.azimuth_index[on_wall]]
    resid = measured - expected
    assert np.abs(resid).max() < 5.0 * sigma
    assert abs(resid.mean()) < 0.1 * sigma
    assert np.std(resid) == pytest.approx(sigma, rel=0.1)
    # The wall straight ahead at 5 m.
    ahead = (scan.ring == 7) & (scan.azimuth_index == 0)
    assert float(np.linalg.norm(scan.points[ahead][0])) == pytest.approx(
        WALL_TEST_FACE_X_M - t_ws[0, 3], abs=5 * sigma
    )


def test_no_point_hits_the_robot() -> None:
    robot = make_robot(SimParams(lidar=noiseless_lidar(min_range_m=0.0)), world="room")
    scan = robot.scan()
    assert np.all(robot.model.geom_group[scan.geom_id] == WORLD_GEOM_GROUP)
    assert np.all(robot.model.geom_bodyid[scan.geom_id] == 0)
    assert np.linalg.norm(scan.points, axis=1).min() > 0.3


def test_robot_group_would_be_hit_without_exclusion() -> None:
    """Negative control: excluding another group instead, the rays hit the robot's own housing."""
    robot = make_robot(SimParams(lidar=noiseless_lidar(min_range_m=0.0)), world="room")
    robot.lidar._geomgroup[:] = 1
    robot.lidar._geomgroup[5] = 0
    scan = robot.scan()
    assert np.mean(robot.model.geom_group[scan.geom_id] == ROBOT_GEOM_GROUP) > 0.9


def test_range_gate_drops_far_returns() -> None:
    robot = wall_robot(noiseless_lidar(max_range_m=3.0))
    scan = robot.scan()
    r = np.linalg.norm(scan.points, axis=1)
    assert r.max() <= 3.0 + 1e-5
    assert not wall_mask(scan, robot).any()  # the wall is 5 m away
    assert np.isnan(scan.ranges).sum() == scan.ranges.size - scan.points.shape[0]


def test_dropout_rate() -> None:
    base = wall_robot(noiseless_lidar()).scan().points.shape[0]
    dropped = wall_robot(LidarParams(range_noise_std_m=0.0, dropout_prob=0.2, n_threads=1)).scan()
    assert dropped.points.shape[0] / base == pytest.approx(0.8, abs=0.02)


def test_scan_dtypes_and_organised_ranges() -> None:
    scan = wall_robot(LidarParams(n_threads=1)).scan()
    assert scan.points.dtype == np.float32 and scan.points.ndim == 2 and scan.points.shape[1] == 3
    assert scan.ranges.shape == (16, 1024) and scan.ranges.dtype == np.float32
    np.testing.assert_allclose(
        np.linalg.norm(scan.points, axis=1), scan.ranges[scan.ring, scan.azimuth_index], rtol=1e-5
    )
    assert scan.T_body_sensor.shape == (4, 4)
    assert scan.time_offset_s.shape == (scan.points.shape[0],) and not scan.time_offset_s.any()


def test_scan_deterministic_per_seed_and_noise_varies() -> None:
    def run(seed: int) -> list[np.ndarray]:
        robot = make_robot(world="room", seed=seed)
        out = []
        for _ in range(3):
            robot.step(np.array([1.5, 2.0]))
            out.append(robot.scan().points)
        return out

    a, b, c = run(5), run(5), run(6)
    for pa, pb in zip(a, b, strict=True):
        np.testing.assert_array_equal(pa, pb)
    assert not np.array_equal(a[0], c[0])


def test_two_threads_give_identical_scans() -> None:
    scans = []
    for n_threads in (1, 2):
        robot = SimRobot(SimParams(lidar=LidarParams(n_threads=n_threads)), world="room", seed=2)
        robot.reset(1.0, 0.5, 0.6)
        scans.append(robot.scan())
        robot.close()
    np.testing.assert_array_equal(scans[0].points, scans[1].points)
    np.testing.assert_array_equal(scans[0].geom_id, scans[1].geom_id)


def test_scan_after_step_uses_current_pose(robot: SimRobot) -> None:
    robot.set_world("wall_test")
    for _ in range(20):
        robot.step(np.array([3.0, 3.0]))
    scan = robot.scan()
    np.testing.assert_allclose(
        scan.T_world_sensor[:3, 3], robot.state().p + robot.state().R @ [0, 0, 0.3], atol=1e-9
    )
    np.testing.assert_allclose(
        to_world(scan, robot)[wall_mask(scan, robot), 0],
        WALL_TEST_FACE_X_M,
        atol=5 * robot.params.lidar.range_noise_std_m,
    )


def skew_robot(**kwargs: object) -> SimRobot:
    return wall_robot(noiseless_lidar(motion_skew=True, **kwargs))


def test_sweep_at_rest_equals_instantaneous_scan() -> None:
    robot = skew_robot()
    robot.step(np.zeros(2))
    sweeps = robot.pop_sweeps()
    assert len(sweeps) == 1 and robot.pop_sweeps() == []
    scan = robot.scan()
    assert sweeps[0].stamp_s == pytest.approx(robot.time)
    np.testing.assert_allclose(sweeps[0].points, scan.points, atol=2e-4)  # settling creep only
    offs = sweeps[0].time_offset_s
    assert offs.min() >= -0.05 - 1e-6 and offs.max() <= 1e-6 and offs.min() < -0.04


def test_sweep_is_motion_skewed_while_turning() -> None:
    robot = skew_robot()
    for _ in range(30):
        robot.step(np.array([-0.5, 0.5]))
    robot.pop_sweeps()
    robot.step(np.array([-0.5, 0.5]))
    sweep = robot.pop_sweeps()[0]
    omega = robot.state().omega[2]
    assert omega > 0.8
    on_wall = wall_mask(sweep, robot)
    t = sweep.T_world_sensor
    pts = sweep.points[on_wall].astype(np.float64) @ t[:3, :3].T  # (M, 3), rotation at stamp
    naive_x = pts[:, 0] + t[0, 3]
    ang = omega * sweep.time_offset_s[on_wall].astype(np.float64)  # rotation back to firing time
    corrected_x = np.cos(ang) * pts[:, 0] - np.sin(ang) * pts[:, 1] + t[0, 3]
    assert np.abs(naive_x - WALL_TEST_FACE_X_M).max() > 0.1
    assert np.abs(corrected_x - WALL_TEST_FACE_X_M).max() < 0.03


def test_lidar_off_leaves_the_physics_unchanged_and_casts_nothing() -> None:
    on, off = skew_robot(), skew_robot()
    off.set_lidar(False)
    commands = [np.array([1.0, 1.4])] * 12 + [np.array([-0.6, 0.6])] * 8
    for u in commands:
        a, b = on.step(u), off.step(u)
        np.testing.assert_array_equal(a.p, b.p)
        np.testing.assert_array_equal(a.quat_wxyz, b.quat_wxyz)
        np.testing.assert_array_equal(a.v, b.v)
    assert len(on.pop_sweeps()) == len(commands)
    assert off.pop_sweeps() == [] and off.lidar_s == 0.0 and on.lidar_s > 0.0
    assert not off.lidar_enabled


def test_lidar_back_on_starts_a_whole_sweep_at_the_current_time() -> None:
    robot = skew_robot()
    robot.step(np.zeros(2))
    robot.set_lidar(False)
    for _ in range(5):
        robot.step(np.array([0.5, 0.5]))
    robot.set_lidar(True)
    assert robot.pop_sweeps() == []
    t_on = robot.time
    robot.step(np.array([0.5, 0.5]))
    sweeps = robot.pop_sweeps()
    assert len(sweeps) == 1
    first_fired = sweeps[0].stamp_s + float(sweeps[0].time_offset_s.min())
    assert first_fired >= t_on - 1e-9  # nothing of the time with the LiDAR off
    assert sweeps[0].stamp_s == pytest.approx(robot.time)
