"""lidar_ingest and registration as processes behind the lockstep simulator: scans and
pairs flow, pairs carry the active command, LiDAR odometry follows the true motion,
and bad clouds are reported without stopping anything."""

from __future__ import annotations

import subprocess

import numpy as np
import pytest

from dlfo.apps.collect import Collector, make_plans
from dlfo.geometry import invert_transform, make_transform, quat_to_matrix
from dlfo.runtime.bus import Bus
from dlfo.runtime.introspect import wait_ready
from dlfo.wire import messages as m
from dlfo.wire import topics
from tests.conftest import dlfo_argv, set_args, stop_process, wait_for

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]


def _start(name, sets):
    return subprocess.Popen(dlfo_argv("run", name, *set_args(sets)), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)


def _pose(s: m.RobotState) -> np.ndarray:
    return make_transform(quat_to_matrix(s.orientation), s.position)


def test_pairs_and_odometry_from_the_simulator(bus_cfg, bus_sets):
    from dlfo.config import load_config

    sets = bus_sets + ["sim.clock=lockstep", "collect.trajectories=1", "collect.steps=80",
                       "lidar_ingest.lossless=true", "registration.lossless=true"]
    procs = [_start(n, sets) for n in ("sim_robot", "lidar_ingest", "registration")]
    pairs, odom, truth, scans, diags = [], [], [], [], []
    try:
        cfg = load_config(None, sets)
        with Bus(cfg.bus, "experiment") as bus:
            bus.subscribe(topics.REGISTRATION_PAIRS, pairs.append)
            bus.subscribe(topics.STATE_LIDAR_ODOM, odom.append)
            bus.subscribe(topics.STATE_TRUTH, truth.append)
            bus.subscribe(topics.LIDAR_SCAN, scans.append, newest_only=False)
            bus.subscribe(topics.DIAGNOSTICS, diags.append)
            collector = Collector(bus, cfg)
            # The lockstep simulator publishes its first state once; a reset (inside drive)
            # publishes again, so only readiness is waited for here, not a first scan.
            wait_ready(bus, ["sim_robot", "lidar_ingest", "registration"], timeout_s=90.0)
            plan = make_plans(cfg)[0]
            collector.drive(0, plan)
            wait_for(lambda: len(pairs) >= 75, 90, what="pairs")  # about 10 s alone; a busy machine is slower
            # bad clouds: empty, all-NaN, garbage bytes; the services keep running
            pts = bus.publisher(topics.LIDAR_POINTS)
            pts.put(m.PointCloud(points=np.zeros((0, 3), "<f4")))
            pts.put(m.PointCloud(points=np.full((100, 3), np.nan, "<f4"), ))
            bus.session.put(pts.key, b"\x00" * 64)
            wait_for(lambda: any(d.code == "scan_skipped" for d in diags), 10, what="scan diagnostic")
            assert scans, "no lidar/scan sample reached the test"
            n_before = len(pairs)
            collector.drive(1, make_plans(cfg)[0])
            wait_for(lambda: len(pairs) > n_before + 40, 30, what="pairs after bad clouds")
    finally:
        for p in procs:
            stop_process(p)
    assert all(p.count == 40 and p.quality == "good" for p in pairs[:75])
    with_cmd = [p for p in pairs if p.command.size == 2]
    assert len(with_cmd) >= 0.9 * len(pairs)
    # odometry over the first trajectory vs truth (same stamps in lockstep)
    truth_by_stamp = {s.stamp_ns: s for s in truth}
    first = [o for o in odom if o.stamp_ns in truth_by_stamp][:75]
    T0_true = _pose(truth_by_stamp[pairs[0].scan_stamps_ns[0]])
    T0_odom_inv = invert_transform(_pose(first[0]))
    prev_true = _pose(truth_by_stamp[first[0].stamp_ns])
    dist, errs = 0.0, []
    for o in first[1:]:
        T_true = _pose(truth_by_stamp[o.stamp_ns])
        dist += np.linalg.norm(T_true[:3, 3] - prev_true[:3, 3])
        prev_true = T_true
        rel_true = invert_transform(_pose(truth_by_stamp[first[0].stamp_ns])) @ T_true
        rel_odom = T0_odom_inv @ _pose(o)
        errs.append(np.linalg.norm(rel_true[:2, 3] - rel_odom[:2, 3]))
    assert dist > 0.5
    print(f"odometry drift {errs[-1]:.4f} m over {dist:.2f} m")
    assert errs[-1] < 0.02 * dist, f"drift {errs[-1]:.3f} m over {dist:.2f} m"
    assert T0_true is not None
