"""Runs of scans in a recording without trajectory marks: one gap rule (more than
RUN_GAP_PERIODS = 2.5 periods splits a run) for the period estimate, the cutting into
trajectories and the trajectory segments."""

from __future__ import annotations

import numpy as np
import pytest

from dlfo.learning.dataset import (
    RUN_GAP_PERIODS,
    Recording,
    _segments,
    bag_dt,
    split_continuous,
    splits_run,
)
from dlfo.wire import messages as m

DT = 0.05
PERIOD_NS = 50_000_000


def _rec(stamps_ns) -> Recording:
    r = Recording()
    r.clouds = [m.PointCloud(stamp_ns=int(t), points=np.zeros((1, 3), np.float32)) for t in stamps_ns]
    return r


def test_the_rule_splits_above_two_and_a_half_periods_only():
    assert RUN_GAP_PERIODS == 2.5
    assert not splits_run(2.5 * DT, DT) and splits_run(2.5 * DT * (1 + 1e-9), DT)
    np.testing.assert_array_equal(splits_run(np.array([0.05, 0.1, 0.125, 0.13]), DT),
                                  [False, False, False, True])


@pytest.mark.parametrize("gap_periods, n_runs", [(2.4, 1), (2.6, 2)])
def test_segments_and_cutting_split_at_the_same_pause(gap_periods, n_runs):
    """Two runs of 11 scans 50 ms apart with one pause between them."""
    first = np.arange(11) * PERIOD_NS
    second = first[-1] + int(gap_periods * PERIOD_NS) + np.arange(11) * PERIOD_NS
    rec = _rec(np.concatenate((first, second)))
    segs = _segments(rec, DT)
    assert [(s, n) for s, n, _x0 in segs] == ([(0, 21)] if n_runs == 1 else [(0, 10), (int(second[0]), 10)])
    # 5-interval trajectories: 4 from one run of 21 intervals, 2 + 2 from two runs of 10
    assert split_continuous(rec, dt=DT, steps=5, min_trajectories=3) == 4
    starts = [e.stamp_ns for e in rec.events]
    assert (int(second[0]) in starts) == (n_runs == 2)


def test_the_period_estimate_leaves_out_pauses():
    """Gaps [ms] 50 x 3, 60 x 2, 1000 x 2: the first estimate (median) is 60 ms; the two
    pauses split runs at that period, and the median of the rest is 50 ms."""
    gaps_ms = [50, 50, 50, 60, 60, 1000, 1000]
    stamps = np.cumsum([0] + gaps_ms) * 1_000_000
    assert bag_dt(_rec(stamps)) == pytest.approx(0.05)
