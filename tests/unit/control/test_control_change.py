"""The dynamics-change detector on scripted error streams (2 Hz, as the guard's passes at
20 Hz every 10 ticks)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError

from dlfo.control.change import ChangeDetector, ChangeEvent, Ignored
from dlfo.control.params import ChangeParams

DT_S = 0.5


def feed(det: ChangeDetector, levels, t0: float = 0.0) -> list[ChangeEvent]:
    """Feed the errors ``levels`` [m] at 2 Hz from ``t0`` [s]; the events."""
    out = []
    for i, e in enumerate(levels):
        r = det.update(t0 + i * DT_S, e)
        if isinstance(r, ChangeEvent):
            out.append(r)
    return out


def noisy(level: float, n: int, rng: np.random.Generator, rel: float = 0.2) -> list[float]:
    return list(level * (1.0 + rel * rng.standard_normal(n)).clip(0.1))


def test_sustained_step_rise_is_detected_once_with_its_start():
    rng = np.random.default_rng(0)
    det = ChangeDetector()
    t_change = 20.0
    errors = noisy(0.01, int(t_change / DT_S), rng) + noisy(0.04, 60, rng)
    events = feed(det, errors)
    assert len(events) == 1 and det.changes == 1
    ev = events[0]
    assert abs(ev.since_s - t_change) <= det.params.window_s
    assert ev.t_s - t_change <= det.params.window_s + det.params.hold_s + DT_S  # reported within ~7 s
    assert ev.baseline_m == pytest.approx(0.01, rel=0.3) and ev.error_m == pytest.approx(0.04, rel=0.3)
    assert ev.source == "prediction" and "baseline" in ev.describe()
    assert det.phase == "watching" and det.baseline_m == pytest.approx(0.04, rel=0.3)  # the new level


def test_a_one_second_spike_of_ten_times_is_no_change():
    det = ChangeDetector()
    errors = [0.01] * 30 + [0.1] * 2 + [0.01] * 30
    assert feed(det, errors) == [] and det.phase == "watching"


def test_a_bump_held_in_the_guard_window_is_no_change():
    """One bump stays in the guard's 3 s window for about 3.5 s: still shorter than hold_s."""
    det = ChangeDetector()
    errors = [0.01] * 30 + [0.05] * 7 + [0.01] * 30
    assert feed(det, errors) == []


def test_noise_around_a_constant_level_is_no_change():
    rng = np.random.default_rng(1)
    det = ChangeDetector()
    assert feed(det, noisy(0.01, 2000, rng, rel=0.4)) == []


def test_tiny_errors_below_the_floor_are_no_change():
    det = ChangeDetector()
    assert feed(det, [1e-4] * 20 + [1e-3] * 40) == []  # 10x, but under min_error_m


def test_after_a_swap_the_new_lower_level_is_the_baseline_and_a_later_rise_is_found():
    det = ChangeDetector()
    assert len(feed(det, [0.01] * 40 + [0.04] * 40)) == 1  # a change: the learner fits ...
    det.rearm(40.5)                                         # ... and its model takes over
    assert isinstance(det.update(40.0, 0.005), Ignored)     # measured before it took over
    assert feed(det, [0.005] * 20, t0=41.0) == []
    assert det.baseline_m == pytest.approx(0.005)
    events = feed(det, [0.02] * 30, t0=51.0)
    assert len(events) == 1 and events[0].baseline_m == pytest.approx(0.005)
    assert abs(events[0].since_s - 51.0) <= det.params.window_s and det.changes == 2


def test_bad_samples_are_ignored_with_a_reason_and_never_raise():
    det = ChangeDetector()
    feed(det, [0.01] * 20)
    for t, e in ((11.0, math.nan), (11.5, math.inf), (12.0, -1.0), (math.nan, 0.01), (5.0, 0.01),
                 (9.5, 0.01), (12.5, None), (13.0, "x")):
        r = det.update(t, e)
        assert isinstance(r, Ignored) and r.reason, (t, e)
    assert set(det.ignored) == {"non-finite or negative error", "non-finite time",
                                "time not after the previous sample", "not a number"}
    assert sum(det.ignored.values()) == 8
    assert det.update(13.5, 0.01) is None  # and it goes on


def test_a_gap_restarts_a_rise_under_way():
    det = ChangeDetector()
    feed(det, [0.01] * 20)
    feed(det, [0.05] * 8, t0=10.0)     # 4 s of rise, then the robot stands for a minute
    assert det.phase == "rising"
    assert feed(det, [0.05] * 8, t0=74.0) == []  # 4 s more: the hold starts again
    assert len(feed(det, [0.05] * 6, t0=78.0)) == 1


def test_params_are_checked():
    with pytest.raises(ValidationError):
        ChangeParams(rise_factor=1.0)
    with pytest.raises(ValidationError):
        ChangeParams(hold=3.0)
    from dlfo.config import load_config
    cfg = load_config(None, ["controller.change.hold_s=6"])
    assert cfg.controller.change.hold_s == 6.0
