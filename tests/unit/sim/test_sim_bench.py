"""The simulator benchmark returns real measured numbers under the documented keys, and
each figure is computed from the samples of what it names (checked on a fake clock)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from dlfo.sim import bench
from dlfo.sim.bench import run_bench
from dlfo.sim.params import PhysicsParams
from dlfo.sim.robot import SimRobot

KEYS = [
    "physics_steps_per_s",
    "scan_16x1024_ms_p50",
    "scan_16x1024_ms_p99",
    "scan_32x1024_ms_p50",
    "scan_32x1024_ms_p99",
    "tick_ms_p50",
    "tick_ms_p99",
    "lockstep_realtime_factor",
    "tick_skew_ms_p50",
    "tick_skew_ms_p99",
]


def test_run_bench_small() -> None:
    out = run_bench(n_physics_steps=500, n_scans=5, n_ticks=5, n_threads=1)
    for key in KEYS:
        value = out[key]
        assert isinstance(value, float) and math.isfinite(value) and value > 0.0, key
    assert out["world"] == "room" and out["lidar_threads"] == 1 and out["n_geoms"] > 0


class _Clock:
    """A perf_counter that only moves when the test says so [s]."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_figures_are_the_samples_of_what_they_name(monkeypatch) -> None:
    """Each timed call advances a fake clock by a known amount: a 16-beam scan k [ms] = k + 1
    (counted per robot, the ticks' scans included), a 32-beam scan 2 (k + 1), a ``step``
    30, ``pop_sweeps`` 3, ``mj_step`` 10 us per physics step. The figures must be exactly
    the percentiles of those samples (so the sample counts are the ones asked for too)."""
    clock = _Clock()
    monkeypatch.setattr(bench, "time", SimpleNamespace(perf_counter=clock))
    real_mj_step = bench.mujoco.mj_step

    def mj_step(model, data, nstep=1):
        real_mj_step(model, data, nstep=nstep)
        clock.now += 1e-5 * nstep

    monkeypatch.setattr(bench, "mujoco", SimpleNamespace(mj_step=mj_step))
    real_scan, real_step, real_pop = SimRobot.scan, SimRobot.step, SimRobot.pop_sweeps

    def scan(self):
        k = getattr(self, "_bench_scans", 0)
        self._bench_scans = k + 1
        clock.now += (k + 1) * 1e-3 * (2 if self.params.lidar.n_beams == 32 else 1)
        return real_scan(self)

    def step(self, u):
        clock.now += 30e-3
        return real_step(self, u)

    def pop_sweeps(self):
        clock.now += 3e-3
        return real_pop(self)

    monkeypatch.setattr(SimRobot, "scan", scan)
    monkeypatch.setattr(SimRobot, "step", step)
    monkeypatch.setattr(SimRobot, "pop_sweeps", pop_sweeps)

    n_scans, n_ticks = 5, 7
    out = run_bench(n_physics_steps=200, n_scans=n_scans, n_ticks=n_ticks, n_threads=1)

    def pct(samples_ms, q):
        return float(np.percentile(samples_ms, q))

    s16 = np.arange(1, n_scans + 1, dtype=float)                            # [ms]
    s32 = 2.0 * s16
    ticks = 30.0 + np.arange(n_scans + 1, n_scans + n_ticks + 1, dtype=float)
    skew = np.full(n_ticks, 33.0)
    assert out["physics_steps_per_s"] == pytest.approx(1e5, rel=1e-9)
    for name, samples in (("scan_16x1024", s16), ("scan_32x1024", s32), ("tick", ticks),
                          ("tick_skew", skew)):
        assert out[f"{name}_ms_p50"] == pytest.approx(pct(samples, 50), rel=1e-9), name
        assert out[f"{name}_ms_p99"] == pytest.approx(pct(samples, 99), rel=1e-9), name
    period = PhysicsParams().control_period_s
    assert out["lockstep_realtime_factor"] == pytest.approx(
        n_ticks * period / (ticks.sum() * 1e-3), rel=1e-9)
