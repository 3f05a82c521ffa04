"""The simulator benchmark returns real measured numbers under the documented keys."""

from __future__ import annotations

import math

from dlfo.sim.bench import run_bench

KEYS = [
    "physics_steps_per_s",
    "scan_16x1024_ms_p50",
    "scan_16x1024_ms_p99",
    "scan_32x1024_ms_p50",
    "scan_32x1024_ms_p99",
    "tick_ms_p50",
    "tick_ms_p99",
    "lockstep_realtime_factor",
]


def test_run_bench_small() -> None:
    out = run_bench(n_physics_steps=500, n_scans=5, n_ticks=5, n_threads=1)
    for key in KEYS:
        value = out[key]
        assert isinstance(value, float) and math.isfinite(value) and value > 0.0, key
    assert out["scan_16x1024_ms_p50"] <= out["scan_16x1024_ms_p99"]
    assert out["tick_ms_p50"] <= out["tick_ms_p99"]
