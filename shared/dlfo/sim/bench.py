"""Benchmark of the simulated robot: physics rate, LiDAR scan time, full control tick.

``run_bench()`` returns one flat dict of numbers measured in this run:
physics_steps_per_s (bare ``mj_step`` in the room world), scan_{16,32}x1024_ms_{p50,p99}
(one scan, noise and range gating included), tick_ms_{p50,p99} (one 0.05 s control tick =
physics substeps + one 16x1024 scan) and lockstep_realtime_factor (simulated seconds per
wall second over those ticks), plus tick_skew_ms_p50 / tick_skew_ms_p99 (a tick with a
motion-skewed 16x1024 sweep cast column by column during the substeps instead).
"""

from __future__ import annotations

import time

import mujoco
import numpy as np

from dlfo.sim.params import LidarParams, SimParams
from dlfo.sim.robot import SimRobot

#: 32-beam pattern used for the 32x1024 figure (Ouster OS1-32-like elevations) [deg].
VFOV_32_DEG = (-30.67, 10.67)


def _percentiles_ms(samples_s: list[float]) -> tuple[float, float]:
    arr = np.asarray(samples_s) * 1e3
    return float(np.percentile(arr, 50)), float(np.percentile(arr, 99))


def _scan_times(robot: SimRobot, n: int) -> list[float]:
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        robot.scan()
        out.append(time.perf_counter() - t0)
    return out


def run_bench(
    *,
    world: str = "room",
    n_physics_steps: int = 20_000,
    n_scans: int = 100,
    n_ticks: int = 200,
    n_threads: int = 1,
    seed: int = 0,
) -> dict[str, float | int | str]:
    """Measure the simulator on this machine (about 5 s with the defaults).

    Args:
        world: world to measure in.
        n_physics_steps: bare physics steps timed for ``physics_steps_per_s``.
        n_scans: scans timed per beam pattern.
        n_ticks: control ticks timed (driving in a slow circle, one scan per tick).
        n_threads: LiDAR ray-casting threads (1 or 2).
        seed: noise seed.
    """
    lidar16 = LidarParams(n_threads=n_threads)
    robot = SimRobot(SimParams(lidar=lidar16), world=world, seed=seed)
    t0 = time.perf_counter()
    mujoco.mj_step(robot.model, robot.data, nstep=n_physics_steps)
    physics_rate = n_physics_steps / (time.perf_counter() - t0)
    robot.reset(*robot.world.default_start)
    s16 = _scan_times(robot, n_scans)
    ticks = []
    u = np.array([0.8, 1.0])
    wall0 = time.perf_counter()
    for _ in range(n_ticks):
        t0 = time.perf_counter()
        robot.step(u)
        robot.scan()
        ticks.append(time.perf_counter() - t0)
    wall = time.perf_counter() - wall0
    realtime = n_ticks * robot.params.physics.control_period_s / wall
    n_geoms = int(robot.model.ngeom)
    robot.close()
    lidar32 = LidarParams(n_beams=32, vfov_deg=VFOV_32_DEG, n_threads=n_threads)
    robot32 = SimRobot(SimParams(lidar=lidar32), world=world, seed=seed)
    s32 = _scan_times(robot32, n_scans)
    robot32.close()
    skew = SimRobot(
        SimParams(lidar=LidarParams(n_threads=1, motion_skew=True)), world=world, seed=seed
    )
    skew_ticks = []
    for _ in range(n_ticks):
        t0 = time.perf_counter()
        skew.step(u)
        skew.pop_sweeps()
        skew_ticks.append(time.perf_counter() - t0)
    skew.close()
    p16, p32, pt = _percentiles_ms(s16), _percentiles_ms(s32), _percentiles_ms(ticks)
    pskew = _percentiles_ms(skew_ticks)
    return {
        "world": world,
        "n_geoms": n_geoms,
        "lidar_threads": n_threads,
        "physics_steps_per_s": float(physics_rate),
        "scan_16x1024_ms_p50": p16[0],
        "scan_16x1024_ms_p99": p16[1],
        "scan_32x1024_ms_p50": p32[0],
        "scan_32x1024_ms_p99": p32[1],
        "tick_ms_p50": pt[0],
        "tick_ms_p99": pt[1],
        "lockstep_realtime_factor": float(realtime),
        "tick_skew_ms_p50": pskew[0],
        "tick_skew_ms_p99": pskew[1],
    }


if __name__ == "__main__":
    import json

    print(json.dumps(run_bench()))
