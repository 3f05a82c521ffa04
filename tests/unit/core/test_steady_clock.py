"""Real-time stamps survive a stepped wall clock: no reordering, no jump."""

from __future__ import annotations

import time

from dlfo.runtime.service import SteadyWallClock


def test_stamps_keep_their_order_and_spacing_when_the_wall_clock_steps(monkeypatch):
    clock = SteadyWallClock()
    first = clock.now_ns()
    assert abs(first - time.time_ns()) < 50_000_000  # it is wall time to begin with
    real = time.time_ns
    for step_s in (-3600.0, +7200.0):  # stepped back an hour, then forward two
        monkeypatch.setattr(time, "time_ns", lambda s=step_s: real() + int(s * 1e9))
        before = clock.now_ns()
        time.sleep(0.02)
        after = clock.now_ns()
        assert 15_000_000 <= after - before <= 500_000_000  # the elapsed time, not the step
    assert after > first
