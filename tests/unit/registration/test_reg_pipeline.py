"""The one scan pipeline: sweeps -> filtered scans -> registered pairs, and its stamp rule."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from dlfo.registration import synthetic as syn
from dlfo.registration.pipeline import (
    ScanFilter,
    ScanPipeline,
    ScanRegistration,
    cloud_stamp_ns,
)
from dlfo.registration.transforms import transform_error

STEP_NS = 50_000_000


def _header(sec: int, nanosec: int) -> SimpleNamespace:
    return SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=sec, nanosec=nanosec)))


def test_cloud_stamp_rule_header_first_else_log_time():
    assert cloud_stamp_ns(_header(3, 5), 99) == 3_000_000_005
    assert cloud_stamp_ns(_header(0, 0), 99) == 99  # an unset header stamp
    assert cloud_stamp_ns(SimpleNamespace(), 99) == 99  # no header at all
    assert cloud_stamp_ns(SimpleNamespace(header=SimpleNamespace()), 99) == 99


def test_filter_uses_default_extrinsic_for_clouds_without_one(robot, filter_params):
    f = ScanFilter(filter_params, robot.T_body_sensor)
    np.testing.assert_array_equal(f.extrinsic_for(None), robot.T_body_sensor)
    np.testing.assert_array_equal(f.extrinsic_for(np.eye(4)), robot.T_body_sensor)
    own = robot.T_body_sensor.copy()
    own[0, 3] += 0.1
    np.testing.assert_array_equal(f.extrinsic_for(own), own)


def test_pipeline_pairs_match_the_true_motion_and_skip_unusable_sweeps(robot, filter_params, reg_params):
    rng = np.random.default_rng(8)
    scene = syn.random_room(rng)
    poses = syn.random_drive(scene, rng, 5)
    sweeps = [(k * STEP_NS, syn.simulate_scan(scene, T, rng, robot=robot), None) for k, T in enumerate(poses)]
    sweeps.insert(2, (int(1.5 * STEP_NS), np.zeros((3, 3)), None))  # too few points: skipped
    params = reg_params.model_copy(update={"sensor_origin_m": None})
    pipe = ScanPipeline(ScanFilter(filter_params, robot.T_body_sensor),
                        ScanRegistration("icp", params, 20, np.random.default_rng(0)))
    pairs = list(pipe.pairs(sweeps))
    # the sensor origin was taken from the extrinsic the sweeps were filtered with
    assert pipe.registration.registrar.params.sensor_origin_m == tuple(robot.T_body_sensor[:3, 3])
    assert [p.stamps_ns for p in pairs] == [(k * STEP_NS, (k + 1) * STEP_NS) for k in range(len(poses) - 1)]
    for k, p in enumerate(pairs):
        e_t, e_r = transform_error(p.result.T_n_next, np.linalg.inv(poses[k]) @ poses[k + 1])
        assert p.result.ok and e_t < 0.02 and e_r < 0.5
        assert p.correspondences is not None and p.correspondences.src.shape == (20, 3)
        assert abs(p.dt_s - 0.05) < 1e-12


def test_out_of_order_scan_gives_a_pair_without_correspondences(robot, filter_params, reg_params):
    rng = np.random.default_rng(3)
    scene = syn.random_room(rng)
    poses = syn.random_drive(scene, rng, 2)
    f = ScanFilter(filter_params, robot.T_body_sensor)
    reg = ScanRegistration("icp", reg_params, 10, np.random.default_rng(0))
    assert reg.push(f(syn.simulate_scan(scene, poses[0], rng, robot=robot)), 2 * STEP_NS) is None
    pair = reg.push(f(syn.simulate_scan(scene, poses[1], rng, robot=robot)), STEP_NS)
    assert pair is not None and pair.dt_s < 0 and pair.correspondences is None
    reg.reset()
    assert reg.registrar.previous is None and reg.previous_stamp_ns is None
