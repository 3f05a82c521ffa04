"""Adaptation in the learner: after a reported change of the robot's dynamics, rounds train
on the closed-loop driving since it, cut into trajectories, and on nothing older."""

from __future__ import annotations

import numpy as np

from dlfo.learning.dataset import build_trajectories
from dlfo.wire import messages as m
from dlfo_services.learner.rounds import DataCounts, Reason, RoundPolicy, RoundState, decide
from dlfo_services.learner.window import ADAPT_INDEX0, EncodedSnapshot, OnlineDataset

POLICY = RoundPolicy(min_trajectories=5, retrain_every_intervals=200, iterations=150, online_iterations=60,
                     adapt_min_trajectories=4, adapt_iterations=40)
DT, S = 0.05, 10**9
STEP_NS = int(DT * S)


def _counts(adapt, new, intervals=500):
    return DataCounts(complete_trajectories=10, new_intervals=intervals, last_pair_t=99.0, adapting=True,
                      adapt_trajectories=adapt, adapt_new=new)


def test_after_a_change_only_adaptation_rounds_run_once_enough_closed_loop_data_is_in():
    # plenty of new intervals, but too few closed-loop trajectories since the change: wait
    d = decide(POLICY, RoundState(), _counts(adapt=3, new=3), 100.0)
    assert not d.due and d.reason == Reason.ADAPT_WAITING
    d = decide(POLICY, RoundState(), _counts(adapt=4, new=1), 100.0)
    assert d.due and d.reason == Reason.ADAPTING and d.iterations == 40 and not d.full
    # nothing new since the last adaptation round: wait for the next trajectory
    assert decide(POLICY, RoundState(), _counts(adapt=6, new=0), 100.0).reason == Reason.ADAPT_WAITING
    assert decide(POLICY, RoundState(training=True), _counts(adapt=6, new=2), 100.0).reason == Reason.ALREADY_TRAINING


def _drive(data: OnlineDataset, t0_s: float, t1_s: float, speed=0.5) -> None:
    """Closed-loop driving at 20 Hz: a pair, an applied input and a true state per interval."""
    rng = np.random.default_rng(0)
    for k in range(int(round((t1_s - t0_s) / DT))):
        t = int(round(t0_s * S)) + k * STEP_NS
        state = m.RobotState(stamp_ns=t, position=np.array([speed * t / S, 0.0, 0.0]),
                             orientation=np.array([1.0, 0.0, 0.0, 0.0]), linear_velocity=np.array([speed, 0.0, 0.0]))
        data.add_truth(state)
        data.add_applied(m.AppliedInput(stamp_ns=t, left=0.1, right=0.1))
        pts = rng.random((8, 3)).astype(np.float32)
        data.add_pair(m.Correspondences(stamp_ns=t + STEP_NS, src=pts, dst=pts, requested=8,
                                        scan_stamps_ns=(t, t + STEP_NS)))


def test_closed_loop_driving_since_the_change_is_cut_into_trajectories():
    data = OnlineDataset(max_trajectories=16)
    _drive(data, 0.0, 20.0)
    assert data.adaptation_counts() == (0, 0)  # no change reported: no closed-loop trajectories
    data.begin_adaptation(int(5.0 * S), steps=60, dt_s=DT)
    starts = data.adaptation_starts()
    assert [t / S for t in starts] == [5.0, 8.0, 11.0, 14.0, 17.0]  # whole 3 s trajectories after 5 s
    assert data.adaptation_counts() == (5, 5)
    # a pause splits the driving: no trajectory spans it
    _drive(data, 21.0, 24.5)
    assert [t / S for t in data.adaptation_starts()][-1] == 21.0
    snap = EncodedSnapshot(data.adaptation_snapshot().payloads)
    assert data.adaptation_counts() == (6, 0)  # the round took them all
    rec = snap.decode()
    assert [e.index for e in rec.events] == [ADAPT_INDEX0 + i for i in range(6)]
    assert all(e.initial_state is not None and e.initial_state.stamp_ns == e.stamp_ns for e in rec.events)
    ts = build_trajectories(rec, m_corr=8, steps=60)
    assert ts.u.shape[:2] == (6, 60) and ts.u_mask.all() and ts.mask.all()
    np.testing.assert_allclose(ts.x0[:, 12], 0.5)  # each starts moving, from its true state
    # nothing from before the change reaches the round
    assert min(x.stamp_ns for x in rec.pairs) >= 4 * S


def test_a_later_change_starts_the_window_again():
    data = OnlineDataset(max_trajectories=16)
    _drive(data, 0.0, 20.0)
    data.begin_adaptation(int(2.0 * S), steps=60, dt_s=DT)
    assert len(data.adaptation_starts()) == 6
    data.begin_adaptation(int(12.5 * S), steps=60, dt_s=DT)
    assert [t / S for t in data.adaptation_starts()] == [12.5, 15.5]


def test_pruning_keeps_the_closed_loop_driving_since_the_change():
    data = OnlineDataset(max_trajectories=4)
    _drive(data, 0.0, 30.0)
    data.begin_adaptation(int(3.0 * S), steps=60, dt_s=DT, max_trajectories=4)
    data.prune(grace_ns=10 * S)
    # the window holds 4 trajectories of 3 s: the newest 12 s (and a second of margin)
    kept = data.streams["pairs"].stamps_array()
    assert kept.min() <= 18 * S and kept.min() >= 16 * S
    assert len(data.adaptation_starts()) >= 4


def test_pairs_over_several_intervals_still_make_trajectories():
    """A LiDAR slower than the control loop, and scans a busy registration skipped: pairs span
    1 to 4 intervals, one after the other; a restart of the chain (a pair whose scan n is not
    the previous scan n+1) and a long pause inside a pair both cut it."""
    data = OnlineDataset(max_trajectories=16)
    data.begin_adaptation(0, steps=60, dt_s=DT)
    rng = np.random.default_rng(3)
    t, pts = 0, np.zeros((4, 3), np.float32)
    while t < 20 * S:
        span = int(rng.integers(1, 5)) * STEP_NS
        data.add_pair(m.Correspondences(stamp_ns=t + span, src=pts, dst=pts, requested=4, scan_stamps_ns=(t, t + span)))
        t += span
    starts = data.adaptation_starts()
    assert len(starts) == 6 and starts[0] == 0  # 20 s of driving: six whole 3 s trajectories
    assert all(b - a >= 3 * S for a, b in zip(starts, starts[1:], strict=False))
    # the chain restarts at 25 s (after a gap), and a pair over a 2 s pause starts it again after it
    for a, b in [(25 * S + k * STEP_NS, 25 * S + (k + 1) * STEP_NS) for k in range(70)] + [(28.5 * S, 30.5 * S)]:
        data.add_pair(m.Correspondences(stamp_ns=int(b), src=pts, dst=pts, requested=4,
                                        scan_stamps_ns=(int(a), int(b))))
    later = [s for s in data.adaptation_starts() if s >= 25 * S]
    assert later == [25 * S]


def test_trajectories_of_pairs_over_several_intervals_are_usable_for_a_round():
    from dlfo_services.learner.window import usable_trajectories

    data = OnlineDataset(max_trajectories=16)
    data.begin_adaptation(0, steps=60, dt_s=DT)
    rng = np.random.default_rng(4)
    t = 0
    while t < 13 * S:
        span = int(rng.integers(1, 4)) * STEP_NS
        for k in range(span // STEP_NS):  # the robot's record of each interval
            data.add_applied(m.AppliedInput(stamp_ns=t + k * STEP_NS, left=0.1, right=0.1))
        pts = rng.random((8, 3)).astype(np.float32)
        data.add_pair(m.Correspondences(stamp_ns=t + span, src=pts, dst=pts, requested=8, scan_stamps_ns=(t, t + span)))
        t += span
    rec = EncodedSnapshot(data.adaptation_snapshot().payloads).decode()
    ts = build_trajectories(rec, m_corr=8, steps=60)
    assert ts.u.shape[:2] == (4, 60)
    assert usable_trajectories(ts, 0.8).all(), ts.covered().mean(axis=1)
