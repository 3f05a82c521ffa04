"""When the online learner trains: the round decision as a pure function of explicit state.

:func:`decide` answers "is a round due, why, and with which iteration budget?" from three
things, none of which it changes: the rules (:class:`RoundPolicy`, from the ``learner``
section), the learner's own state (:class:`RoundState`) and what the data set holds
(:class:`DataCounts`). The state moves only through :func:`begin_round` and
:func:`end_round`. :func:`check_usable` is the second half of the minimum-data rule, applied
once a round has built its data set.

Units: times are monotonic seconds (``time.monotonic()``); counts are numbers of
trajectories or of intervals (one interval = one registered pair of consecutive scans).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from dlfo.config.sections import LearnerSection

#: Seconds without a new pair after which data counts as having stopped arriving.
SETTLE_S = 1.0


class Reason(enum.StrEnum):
    """Why a round is or is not due (the first three and the last two: not due)."""

    ALREADY_TRAINING = "already_training"  # a round is in progress
    NOT_ENOUGH_TRAJECTORIES = "not_enough_trajectories"  # fewer complete than train + held out
    NO_PAIRS = "no_pairs"  # no pair inside a trajectory has arrived yet
    NEW_DATA = "new_data"  # due: retrain_every_intervals new intervals, online budget
    WAITING = "waiting"  # data still arriving, fewer new intervals than retrain_every
    SETTLED = "settled"  # due: data stopped after new intervals arrived, full budget
    FULL_ROUND_OWED = "full_round_owed"  # due: data stopped, no full round since, full budget
    UP_TO_DATE = "up_to_date"  # data stopped and the full round on it has run
    ADAPTING = "adapting"  # due: a new closed-loop trajectory since a change, adaptation budget
    ADAPT_WAITING = "adapt_waiting"  # a change: too few closed-loop trajectories since it yet
    MIN_PAIR_FRACTION = "min_pair_fraction"  # too few trajectories with enough pairs (built set)


@dataclass(frozen=True)
class RoundPolicy:
    """The rules of the round decision.

    Attributes:
        min_trajectories: complete trajectories a round needs (train + held out).
        retrain_every_intervals: new intervals with pairs that trigger an online round.
        iterations: iteration budget of the full round once data has stopped arriving.
        online_iterations: iteration budget of an online round.
        min_pair_fraction: fraction of a trajectory's intervals that must hold pairs, in [0, 1].
        settle_s: seconds without a new pair after which data has stopped arriving [s].
    """

    min_trajectories: int
    retrain_every_intervals: int
    iterations: int
    online_iterations: int
    min_pair_fraction: float = 0.8
    settle_s: float = SETTLE_S
    adapt_min_trajectories: int = 4
    adapt_iterations: int = 60

    @classmethod
    def from_config(cls, lc: LearnerSection) -> RoundPolicy:
        return cls(min_trajectories=lc.min_train_trajectories + lc.held_out,
                   retrain_every_intervals=lc.retrain_every_intervals, iterations=lc.iterations,
                   online_iterations=lc.online_iterations, min_pair_fraction=lc.min_pair_fraction,
                   adapt_min_trajectories=lc.adapt.min_train_trajectories + lc.held_out,
                   adapt_iterations=lc.adapt.iterations)


@dataclass(frozen=True)
class RoundState:
    """The learner's own state between rounds.

    Attributes:
        rounds: rounds run so far (failed ones included).
        full_round_done: the last round was a full-budget one on settled data (also when it
            found nothing to train on); cleared by an online round.
        training: a round is in progress.
    """

    rounds: int = 0
    full_round_done: bool = False
    training: bool = False


@dataclass(frozen=True)
class DataCounts:
    """What the learner's data set holds, read in one go.

    Attributes:
        complete_trajectories: trajectories with an end event.
        new_intervals: intervals with pairs inside a trajectory since the last round's snapshot.
        last_pair_t: monotonic time of the last such pair [s]; 0.0 = none yet.
        adapting: a change of the robot's dynamics was reported: only closed-loop
            trajectories since it are trained on.
        adapt_trajectories: complete closed-loop trajectories since the change.
        adapt_new: how many of them the last adaptation round did not have.
    """

    complete_trajectories: int
    new_intervals: int
    last_pair_t: float
    adapting: bool = False
    adapt_trajectories: int = 0
    adapt_new: int = 0


@dataclass(frozen=True)
class Decision:
    """Whether a round is due, why, and its budget.

    Attributes:
        due: a round should run now.
        reason: why (see :class:`Reason`).
        full: the round is the full-budget one on settled data.
        iterations: the round's iteration budget (0 when not due).
    """

    due: bool
    reason: Reason
    full: bool = False
    iterations: int = 0


def decide(policy: RoundPolicy, state: RoundState, counts: DataCounts, now: float) -> Decision:
    """The round decision; pure (changes neither ``state`` nor anything else).

    After a reported change of the robot's dynamics (``counts.adapting``) a round is due
    with each new closed-loop trajectory once ``adapt_min_trajectories`` are complete
    (adaptation budget), and no other round runs. Otherwise a round is due when
    ``retrain_every_intervals`` new intervals have arrived (online budget),
    or once no pair has arrived for ``settle_s`` seconds and there are new intervals or the
    full round on this data has not run yet (full budget). Neither happens during a round,
    before ``min_trajectories`` trajectories are complete, or before the first pair.

    Args:
        now: the current monotonic time [s], the clock of ``counts.last_pair_t``.
    """
    if state.training:
        return Decision(False, Reason.ALREADY_TRAINING)
    if counts.adapting:  # after a change: rounds on the closed-loop driving since it, only
        if counts.adapt_trajectories < policy.adapt_min_trajectories or counts.adapt_new < 1:
            return Decision(False, Reason.ADAPT_WAITING)
        return Decision(True, Reason.ADAPTING, full=False, iterations=policy.adapt_iterations)
    if counts.complete_trajectories < policy.min_trajectories:
        return Decision(False, Reason.NOT_ENOUGH_TRAJECTORIES)
    if counts.last_pair_t == 0.0:
        return Decision(False, Reason.NO_PAIRS)
    if counts.new_intervals >= policy.retrain_every_intervals:
        return Decision(True, Reason.NEW_DATA, full=False, iterations=policy.online_iterations)
    if now - counts.last_pair_t <= policy.settle_s:
        return Decision(False, Reason.WAITING)
    if counts.new_intervals > 0:
        return Decision(True, Reason.SETTLED, full=True, iterations=policy.iterations)
    if not state.full_round_done:
        return Decision(True, Reason.FULL_ROUND_OWED, full=True, iterations=policy.iterations)
    return Decision(False, Reason.UP_TO_DATE)


def check_usable(policy: RoundPolicy, usable: int) -> Reason | None:
    """The minimum-data rule on a built data set: ``None`` when ``usable`` trajectories (those
    with pairs on at least ``min_pair_fraction`` of their intervals) are enough, else why not."""
    return None if usable >= policy.min_trajectories else Reason.MIN_PAIR_FRACTION


def begin_round(state: RoundState, decision: Decision) -> RoundState:
    """The state while the round ``decision`` runs."""
    return replace(state, full_round_done=decision.full, training=True)


def end_round(state: RoundState) -> RoundState:
    """The state once a round has ended (whatever its outcome)."""
    return replace(state, rounds=state.rounds + 1, training=False)
