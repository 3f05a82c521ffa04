"""Registration accuracy on MuJoCo LiDAR scans with the simulator's true motion."""

from __future__ import annotations

import numpy as np
import pytest

from dlfo.geometry import invert_transform
from dlfo.registration import Registrar, RegistrationParams
from dlfo.registration.correspondences import implied_transform, sample_correspondences
from dlfo.registration.filtering import FilterParams, preprocess_scan
from dlfo.sim import SimParams, SimRobot

pytestmark = pytest.mark.timeout(180)


def _drive(steps: int, seed: int = 3):
    robot = SimRobot(SimParams(), world="room", seed=seed)
    robot.reset(-2.0, -1.0, 0.3)
    rng = np.random.default_rng(seed)
    scans, poses = [], []
    fp = FilterParams(min_range_m=0.3, max_range_m=30.0, body_box_min=(-0.3, -0.25, -0.2),
                      body_box_max=(0.3, 0.25, 0.5), voxel_size_m=0.1, min_points=200)
    c, d = 0.0, 0.0
    for _k in range(steps):
        c = 0.9 * c + 0.1 * rng.normal(4.0, 1.0)
        d = 0.9 * d + 0.1 * rng.normal(0.0, 1.5)
        st = robot.step(np.array([c - d, c + d]))
        scan = robot.scan()
        scans.append(preprocess_scan(scan.points, scan.T_body_sensor, fp))
        poses.append(st.T_world_body)
    robot.close()
    return scans, poses


def test_pairs_on_simulated_scans_are_accurate_and_unbiased():
    scans, poses = _drive(40)
    reg = Registrar("icp", RegistrationParams(sensor_origin_m=(0.0, 0.0, 0.30)))
    rng = np.random.default_rng(0)
    t_err, r_err, within, bias, moved = [], [], [], [], []
    prev_prepared = None
    for k, pts in enumerate(scans):
        prepared = reg.prepare(pts)
        res = reg.push(prepared)
        if res is not None and k >= 5:  # skip the start-up transient
            true = invert_transform(poses[k - 1]) @ poses[k]
            assert res.ok, res.detail
            t_err.append(np.linalg.norm(res.T_n_next[:3, 3] - true[:3, 3]))
            dR = res.T_n_next[:3, :3].T @ true[:3, :3]
            r_err.append(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))
            corr = sample_correspondences(prev_prepared, prepared, res, 40, rng)
            assert corr.count == 40
            # true match of each source point: where it is in body(n+1)
            true_dst = (corr.src - true[:3, 3]) @ true[:3, :3]
            within.append(np.mean(np.linalg.norm(corr.dst - true_dst, axis=1) < 0.05))
            T_imp = implied_transform(corr.src, corr.dst)
            if np.linalg.norm(true[:3, 3]) > 0.02:
                bias.append(np.linalg.norm(T_imp[:3, 3]) / np.linalg.norm(true[:3, 3]) - 1)
            moved.append(np.linalg.norm(true[:3, 3]))
        prev_prepared = prepared
    assert np.mean(moved) > 0.02  # the robot really drove (> 0.4 m/s on average)
    assert np.percentile(t_err, 95) < 0.01 and np.percentile(r_err, 95) < 0.3
    assert np.mean(within) >= 0.9
    assert abs(np.mean(bias)) < 0.02
