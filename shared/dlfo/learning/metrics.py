"""The names of a training round's metrics, status fields and diagnostics, each defined once.

A trained model carries its metrics (``ModelWeights.metrics``, name -> float); the learner
shows them in its status as ``metric_<name>`` (:func:`status_field`), writes them to its
checkpoint's ``latest.json``, and ``dlfo train`` writes them to ``metrics.json``. The
demo and the benches read them back by these names; nothing falls back to other names.

Held-out scores name their unit. The open-loop position error, only from complete true
states (simulation), is in metres and its names end in ``_m``:

- ``heldout_pos_err_m``: the candidate's (learned model's) mean held-out open-loop
  position error over ``learner.eval_horizon_s`` [m], a float;
- ``heldout_pos_err_nominal_m``, ``heldout_pos_err_published_m``: the nominal model's and
  the published model's on the same trajectories [m].

Without complete true states the score is the observation loss on the held-out
correspondences (no unit: never a distance): ``heldout_obs_loss``,
``heldout_obs_loss_nominal``, ``heldout_obs_loss_published``.

This module imports nothing: the service process, the worker, the offline trainer and the
demo all read it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Final, Literal

# -- units of a held-out score --------------------------------------------------------
#: Metres: open-loop position error from complete true states.
UNIT_METRES: Final = "m"
#: The observation loss on held-out correspondences (no unit).
UNIT_OBS_LOSS: Final = "observation_loss"
Unit = Literal["m", "observation_loss"]
UNITS: Final = (UNIT_METRES, UNIT_OBS_LOSS)

# -- held-out scores ------------------------------------------------------------------
HELDOUT_POS_ERR_M: Final = "heldout_pos_err_m"
HELDOUT_POS_ERR_NOMINAL_M: Final = "heldout_pos_err_nominal_m"
HELDOUT_POS_ERR_PUBLISHED_M: Final = "heldout_pos_err_published_m"
HELDOUT_OBS_LOSS: Final = "heldout_obs_loss"
HELDOUT_OBS_LOSS_NOMINAL: Final = "heldout_obs_loss_nominal"
HELDOUT_OBS_LOSS_PUBLISHED: Final = "heldout_obs_loss_published"


@dataclass(frozen=True)
class HeldoutNames:
    """The metric names of one unit's held-out scores."""

    candidate: str
    nominal: str
    published: str


#: The held-out score names by unit.
HELDOUT: Final[Mapping[str, HeldoutNames]] = {
    UNIT_METRES: HeldoutNames(HELDOUT_POS_ERR_M, HELDOUT_POS_ERR_NOMINAL_M, HELDOUT_POS_ERR_PUBLISHED_M),
    UNIT_OBS_LOSS: HeldoutNames(HELDOUT_OBS_LOSS, HELDOUT_OBS_LOSS_NOMINAL, HELDOUT_OBS_LOSS_PUBLISHED),
}

# -- the round's data and training ----------------------------------------------------
#: Held-out trajectories the scores were computed on.
HELDOUT_TRAJECTORIES: Final = "heldout_trajectories"
#: Trajectories in the round's data set (training + held out).
TRAJECTORIES: Final = "trajectories"
TRAIN_TRAJECTORIES: Final = "train_trajectories"
#: Optimiser iterations run.
ITERATIONS: Final = "iterations"
FINAL_LOSS: Final = "final_loss"
#: Wall time of the fit alone [s].
TRAIN_WALL_S: Final = "train_wall_s"
#: Intervals holding registration pairs and a known input, and all intervals.
INTERVALS_WITH_PAIRS: Final = "intervals_with_pairs"
INTERVALS: Final = "intervals"

#: Every metric a round publishes, besides the held-out scores.
ROUND_COUNTS: Final = (HELDOUT_TRAJECTORIES, TRAJECTORIES, TRAIN_TRAJECTORIES, ITERATIONS, FINAL_LOSS,
                       TRAIN_WALL_S, INTERVALS_WITH_PAIRS, INTERVALS)
#: Every name a published model's metrics may hold.
PUBLISHED: Final = frozenset(ROUND_COUNTS) | {n for h in HELDOUT.values()
                                              for n in (h.candidate, h.nominal, h.published)}

# -- dlfo train's metrics.json only -----------------------------------------------------
#: Nominal over learned held-out position error (metres only).
HELDOUT_IMPROVEMENT: Final = "heldout_improvement"
DIVERGED: Final = "diverged"
#: The data set's counts (``TrajectorySet.info``).
DATA: Final = "data"
#: The identifiable quantities M^-1 g and M^-1 D.
IDENTIFIABLE: Final = "identifiable"

# -- the learner's status fields (``ServiceStatus.info``) -------------------------------
#: Prefix of a published metric in the learner's status.
STATUS_METRIC_PREFIX: Final = "metric_"
MODEL_VERSION: Final = "model_version"
ROUNDS: Final = "rounds"
ROUNDS_TRAINED: Final = "rounds_trained"
TRAINING: Final = "training"
LAST_ROUND_S: Final = "last_round_s"
LAST_ROUND_FULL: Final = "last_round_full"
LAST_ROUND_TRAJECTORIES: Final = "last_round_trajectories"
LAST_ROUND_PAIRS: Final = "last_round_pairs"
LAST_ROUND_UNIT: Final = "last_round_unit"
#: What a round saw before the minimum-data rule (drivers wait on these).
LAST_ROUND_SEEN_TRAJECTORIES: Final = "last_round_seen_trajectories"
LAST_ROUND_SEEN_PAIRS: Final = "last_round_seen_pairs"
#: Complete trajectories left out for having too few pairs yet.
LAST_ROUND_LEFT_OUT: Final = "last_round_left_out"
#: The start [ns] of the last reported change of the robot's dynamics (adaptation on).
ADAPTING_SINCE_NS: Final = "adapting_since_ns"
#: Whether the last round was an adaptation round (closed-loop driving since the change).
LAST_ROUND_ADAPT: Final = "last_round_adapt"
WORKER_PID: Final = "worker_pid"
#: The worker's resident size at rest and its round's peak [MiB].
WORKER_RSS_MB: Final = "worker_rss_mb"
WORKER_ROUND_PEAK_MB: Final = "worker_round_peak_mb"

# -- diagnostic codes of a round ------------------------------------------------------
DIAG_MIXED_DT: Final = "mixed_dt"
DIAG_NO_TRAINING_DATA: Final = "no_training_data"
DIAG_NOT_ENOUGH_DATA: Final = "not_enough_data"
DIAG_MODEL_NOT_PUBLISHED: Final = "model_not_published"
DIAG_TRAINING_ERROR: Final = "training_error"
DIAG_CHECKPOINT_UNREADABLE: Final = "checkpoint_unreadable"


def status_field(name: str) -> str:
    """The learner's status field of the published metric ``name``."""
    return STATUS_METRIC_PREFIX + name


def check_published(metrics: Mapping[str, float]) -> dict[str, float]:
    """``metrics`` as a published model's metrics, or ValueError naming what is wrong: a
    name that is not a metric (:data:`PUBLISHED`), a missing count, or held-out scores that
    are not exactly one unit's candidate and nominal (and maybe published) scores."""
    unknown = sorted(set(metrics) - PUBLISHED)
    if unknown:
        raise ValueError(f"unknown metric(s) {', '.join(unknown)}; known: {', '.join(sorted(PUBLISHED))}")
    missing = [n for n in ROUND_COUNTS if n not in metrics]
    if missing:
        raise ValueError(f"missing metric(s) {', '.join(missing)}")
    units = [u for u, h in HELDOUT.items() if {h.candidate, h.nominal, h.published} & set(metrics)]
    if len(units) != 1:
        raise ValueError(f"held-out scores in {len(units)} units ({', '.join(units) or 'none'}); one needed")
    h = HELDOUT[units[0]]
    missing = [n for n in (h.candidate, h.nominal) if n not in metrics]
    if missing:
        raise ValueError(f"missing metric(s) {', '.join(missing)}")
    return {k: float(v) for k, v in metrics.items()}
