"""The learner's round decision: a pure function of its rules, its state and the data counts."""

from __future__ import annotations

import time
from types import SimpleNamespace

import pytest

from dlfo_services.learner.rounds import (
    DataCounts,
    Reason,
    RoundPolicy,
    RoundState,
    begin_round,
    check_usable,
    decide,
    end_round,
)

POLICY = RoundPolicy(min_trajectories=5, retrain_every_intervals=200, iterations=150, online_iterations=60)
NOW = 100.0
FRESH = RoundState()


def counts(trajectories=5, new=10, last_pair_t=NOW - 5.0):
    return DataCounts(complete_trajectories=trajectories, new_intervals=new, last_pair_t=last_pair_t)


def test_too_few_complete_trajectories_is_not_due():
    d = decide(POLICY, FRESH, counts(trajectories=4, new=500), NOW)
    assert not d.due and d.reason == Reason.NOT_ENOUGH_TRAJECTORIES and d.iterations == 0


def test_no_pair_yet_is_not_due():
    d = decide(POLICY, FRESH, counts(new=0, last_pair_t=0.0), NOW)
    assert not d.due and d.reason == Reason.NO_PAIRS


def test_a_round_in_progress_is_not_interrupted():
    d = decide(POLICY, RoundState(training=True), counts(new=500), NOW)
    assert not d.due and d.reason == Reason.ALREADY_TRAINING


def test_enough_new_intervals_start_an_online_round_with_the_online_budget():
    for last_pair_t in (NOW, NOW - 5.0):  # whether data is still arriving or not
        d = decide(POLICY, RoundState(full_round_done=True), counts(new=200, last_pair_t=last_pair_t), NOW)
        assert d.due and d.reason == Reason.NEW_DATA
        assert not d.full and d.iterations == POLICY.online_iterations


def test_while_data_arrives_fewer_new_intervals_wait():
    d = decide(POLICY, FRESH, counts(new=199, last_pair_t=NOW - POLICY.settle_s), NOW)
    assert not d.due and d.reason == Reason.WAITING


def test_settled_data_with_new_intervals_gets_the_full_budget():
    d = decide(POLICY, RoundState(full_round_done=True), counts(new=1, last_pair_t=NOW - 1.01), NOW)
    assert d.due and d.reason == Reason.SETTLED and d.full and d.iterations == POLICY.iterations


def test_the_first_full_round_is_owed_once_data_settles_then_up_to_date():
    state = FRESH
    d = decide(POLICY, state, counts(new=0), NOW)
    assert d.due and d.reason == Reason.FULL_ROUND_OWED and d.full and d.iterations == POLICY.iterations
    state = end_round(begin_round(state, d))
    assert state == RoundState(rounds=1, full_round_done=True, training=False)
    again = decide(POLICY, state, counts(new=0), NOW + 10.0)
    assert not again.due and again.reason == Reason.UP_TO_DATE


def test_an_online_round_makes_the_full_round_owed_again():
    state = RoundState(rounds=3, full_round_done=True)
    online = decide(POLICY, state, counts(new=250, last_pair_t=NOW), NOW)
    during = begin_round(state, online)
    assert during.training and not during.full_round_done
    assert decide(POLICY, during, counts(new=0), NOW).reason == Reason.ALREADY_TRAINING
    after = end_round(during)
    assert after == RoundState(rounds=4, full_round_done=False, training=False)
    assert decide(POLICY, after, counts(new=0), NOW).reason == Reason.FULL_ROUND_OWED


def test_decide_changes_nothing():
    state, c = RoundState(rounds=2), counts(new=0)
    first = decide(POLICY, state, c, NOW)
    assert decide(POLICY, state, c, NOW) == first and state == RoundState(rounds=2)
    with pytest.raises(AttributeError):
        state.rounds = 3  # frozen


def test_too_few_trajectories_with_enough_pairs_refuse_the_built_data_set():
    assert check_usable(POLICY, 4) == Reason.MIN_PAIR_FRACTION
    assert check_usable(POLICY, 5) is None and check_usable(POLICY, 9) is None


def test_the_policy_follows_the_learner_section():
    from dlfo.config.sections import LearnerSection

    lc = LearnerSection(min_train_trajectories=3, held_out=2, retrain_every_intervals=400, iterations=90,
                        online_iterations=30, min_pair_fraction=0.7)
    assert RoundPolicy.from_config(lc) == RoundPolicy(5, 400, 90, 30, 0.7)


def test_the_learners_query_reads_the_data_and_changes_no_state():
    from dlfo.wire import messages as m
    from dlfo_services.learner.main import Learner
    from dlfo_services.learner.window import OnlineDataset

    data = OnlineDataset(max_trajectories=8)
    learner = SimpleNamespace(policy=RoundPolicy(2, 3, 150, 60), round_state=RoundState(), data=data)
    learner.counts = lambda: Learner.counts(learner)
    assert Learner.due(learner).reason == Reason.NOT_ENOUGH_TRAJECTORIES
    for i in range(2):
        data.add_event(m.TrajectoryEvent(stamp_ns=(10 * i + 1) * 10**9, event="start", index=i, steps=10))
        data.add_event(m.TrajectoryEvent(stamp_ns=(10 * i + 5) * 10**9, event="end", index=i, steps=10))
    assert Learner.due(learner).reason == Reason.NO_PAIRS
    data.new_intervals, data.last_pair_t = 3, time.monotonic()
    d = Learner.due(learner)
    assert d.due and d.reason == Reason.NEW_DATA and d.iterations == 60
    assert Learner.due(learner) == d and learner.round_state == RoundState()
    assert data.new_intervals == 3
