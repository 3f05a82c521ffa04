"""Training rounds of the online learner, run in a worker process.

The learner service keeps its subscriptions, status and liveliness in its own process and
hands each round to one long-lived worker process (``spawn``: the worker shares no Zenoh
threads or locks with the service). A round request and its result
(:class:`~dlfo.learning.rounds.RoundRequest`, :class:`~dlfo.learning.rounds.RoundResult`)
cross the local pipe as JSON text, validated on arrival: what either process unpickles is a
``str``, and weights travel as safetensors bytes inside it (base64). The round's messages
reach the worker as a file of their wire encodings, which it decodes with the bus's own
decoder: the service never holds the decoded window, and memory a decode leaves behind
stays in the worker.

A round:

0. decodes the snapshot and builds the data set (:func:`prepare`): the complete
   trajectories with enough intervals holding pairs, or nothing and a diagnostic;
1. trains a candidate (warm-started from the given weights, else the nominal model) on
   all but the last ``held_out`` trajectories;
2. scores the candidate, the nominal model and the published model on the same held-out
   trajectories, once (:func:`~dlfo.learning.train.score_heldout`): the mean open-loop
   position error over ``eval_horizon_s`` in metres when every held-out trajectory has
   complete true states and inputs (simulation), else the observation loss on their
   correspondences (no unit: never a distance);
3. applies the gate (:func:`gate`): finite, stable, at least two held-out trajectories,
   better than the nominal model and than the published model.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import signal
import time
from pathlib import Path
from typing import Any

import numpy as np

from dlfo.learning import metrics as names
from dlfo.learning.rounds import (
    Candidate,
    DataSeen,
    Diagnostic,
    RoundMetrics,
    RoundRequest,
    RoundResult,
    WorkerMemory,
)
from dlfo.runtime.procmem import reset_peak, status_mb
from dlfo.runtime.service import die_with_parent
from dlfo_services.learner.rounds import RoundPolicy, check_usable

log = logging.getLogger("dlfo.learner.worker")


def init_worker() -> None:
    """Worker initialiser: exit when the service process dies, ignore SIGINT (a Ctrl-C in
    the terminal reaches the whole process group; the service stops its worker itself)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    die_with_parent()


def warm_up() -> str:
    """Import torch and the model code (the first round then starts at once)."""
    import torch

    import dlfo.learning.train  # noqa: F401

    reset_peak()  # the first round's peak is the round's own, not the imports'
    # a plain str: torch.__version__ is a TorchVersion, and unpickling one in the service
    # would import torch there (about 200 MB resident that the service never uses)
    return str(torch.__version__)


@dataclasses.dataclass
class GateResult:
    accept: bool
    reasons: list[str]


def gate(*, candidate: float, nominal: float, published: float | None, held_out: int, min_held_out: int,
         finite: bool, stable: bool, stability_reasons: list[str] | None = None, margin: float = 0.0) -> GateResult:
    """Whether a candidate may be published. Scores are on the same held-out data, lower is
    better; ``margin`` is the relative improvement required over each bar."""
    reasons = []
    if not finite:
        reasons.append("training diverged or the held-out score is not finite")
    if not stable:
        reasons.append("fails the stability check: " + "; ".join(stability_reasons or []))
    if held_out < min_held_out:
        reasons.append(f"evaluated on {held_out} held-out trajectories, at least {min_held_out} needed")
    if finite and not candidate < (1.0 - margin) * nominal:
        reasons.append(f"held-out score {candidate:.4g} does not beat the nominal model's {nominal:.4g}")
    if finite and published is not None and not candidate < (1.0 - margin) * published:
        reasons.append(f"held-out score {candidate:.4g} does not beat the published model's {published:.4g}")
    return GateResult(accept=not reasons, reasons=reasons)


def release_memory() -> None:
    """Give the memory a finished round freed back to the system. A round's batches and
    autograd buffers grow with the data window; glibc keeps freed heap pages mapped, so
    without this the worker's resident size ratchets up to the largest round it has run."""
    import ctypes
    import gc

    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # not glibc
        pass


@dataclasses.dataclass
class Prepared:
    """A round's data set as the worker built it, or None with why not, and what the
    snapshot held (None when it gave no data set)."""

    ts: Any  # TrajectorySet | None
    diagnostics: list[Diagnostic]
    seen: DataSeen | None


def prepare(cfg: Any, snapshot_path: Path, policy: RoundPolicy, dump_path: Path | None = None) -> Prepared:
    """Decode a round's snapshot (:class:`~dlfo_services.learner.window.EncodedSnapshot`)
    and build its data set: the complete trajectories with at least
    ``learner.min_pair_fraction`` of their intervals holding pairs, when the policy finds
    them enough (:func:`~dlfo_services.learner.rounds.check_usable`)."""
    from dlfo.learning.dataset import build_trajectories, recording_dt
    from dlfo_services.learner.window import EncodedSnapshot, usable_trajectories

    lc = cfg.learner
    diagnostics: list[Diagnostic] = []
    rec = EncodedSnapshot.read(snapshot_path).decode()
    dts = {round(e.dt_s, 9) for e in rec.events if e.event == "start"}
    if len(dts) > 1:
        diagnostics.append(Diagnostic(
            code=names.DIAG_MIXED_DT, level="warn",
            detail=f"trajectories driven at several intervals {sorted(dts)}; using the newest"))
    dt = recording_dt(rec)  # the interval the trajectories were driven at, as their events carry it
    try:
        ts = build_trajectories(rec, dt=dt if dt is not None else cfg.collect.dt_s, m_corr=lc.correspondences)
    except ValueError as exc:
        return Prepared(None, [*diagnostics, Diagnostic(code=names.DIAG_NO_TRAINING_DATA, detail=str(exc),
                                                        level="warn")], None)
    del rec
    if dump_path is not None:
        dump_path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(dump_path, **ts.arrays())
    keep = usable_trajectories(ts, lc.min_pair_fraction)
    # what this round saw, before the minimum-data rule (drivers wait on it)
    seen = DataSeen(trajectories=int(ts.u.shape[0]), pairs=int(ts.info["pairs_used"]), left_out=int((~keep).sum()))
    if check_usable(policy, int(keep.sum())) is not None:
        diagnostics.append(Diagnostic(
            code=names.DIAG_NOT_ENOUGH_DATA, level="info",
            detail=f"{int(keep.sum())} of {ts.u.shape[0]} complete trajectories have pairs on >= "
                   f"{lc.min_pair_fraction:.0%} of their intervals; {policy.min_trajectories} needed"))
        return Prepared(None, diagnostics, seen)
    ts = ts.select(keep) if not keep.all() else ts
    if lc.residual != "plane":  # only the point-to-plane residual reads the normals
        ts = dataclasses.replace(ts, normals=None)
    return Prepared(ts, diagnostics, seen)


def round_memory() -> WorkerMemory:
    """This worker's memory once a round is over: ``rss_mb``, its resident size at rest
    (after :func:`release_memory`), and ``peak_mb``, the round's peak [MiB], with ``pid``.
    The peak is then reset, so each round reports its own. Sizes are None off Linux."""
    try:
        st = status_mb()
    except OSError:
        st = {}
    rss, peak = st.get("VmRSS", math.nan), st.get("VmHWM", math.nan)
    mem = WorkerMemory(pid=os.getpid(), rss_mb=rss if math.isfinite(rss) else None,
                       peak_mb=peak if math.isfinite(peak) else None)
    reset_peak()
    return mem


def train_round(request: str) -> str:
    """One training round (:func:`run_round`) from a :class:`~dlfo.learning.rounds.RoundRequest`'s
    wire text, then :func:`release_memory`; the result's wire text carries the worker's memory
    at rest and the round's peak (:func:`round_memory`)."""
    try:
        res = run_round(RoundRequest.from_wire(request))
    finally:
        release_memory()
    return res.model_copy(update={"memory": round_memory()}).to_wire()


def run_round(req: RoundRequest) -> RoundResult:
    """One training round (see module docstring): no candidate when the snapshot gives no
    data set (see the diagnostics), else the candidate, its verdict and its metrics."""
    import copy

    import torch

    from dlfo.config import validate_tree
    from dlfo.config.factories import build_model
    from dlfo.learning.train import data_config, fit_from_config, plot_training
    from dlfo.model import check_stability, fingerprint, load_weights, save_weights, weights_sha256

    cfg = validate_tree(req.config)
    lc = cfg.learner
    policy = dataclasses.replace(RoundPolicy.from_config(lc), min_trajectories=req.min_trajectories)
    prep = prepare(cfg, Path(req.snapshot), policy, Path(req.dump) if req.dump else None)
    out = RoundResult(diagnostics=prep.diagnostics, seen=prep.seen)
    if prep.ts is None:
        return out
    ts = prep.ts
    del prep
    release_memory()  # the decoded messages are gone: training's peak does not stack on what they held
    cfg = data_config(cfg, ts)  # once: the model and the nominal built for the data's input mode
    H = req.held_out
    nominal = build_model(cfg)  # once: the bar to beat, and the start without warm-start weights
    start = load_weights(req.start_blob) if req.start_blob else copy.deepcopy(nominal)
    published = load_weights(req.published_blob) if req.published_blob else None
    t0 = time.perf_counter()
    outcome = fit_from_config(cfg, ts, model=start, nominal=nominal, published=published,
                              iterations=req.iterations, held_out=H)
    candidate, scores = outcome.model, outcome.heldout
    assert scores is not None
    fm = outcome.metrics
    finite = (not fm[names.DIVERGED]) and math.isfinite(scores.candidate) and all(
        bool(torch.isfinite(p).all()) for p in candidate.parameters())
    report = check_stability(candidate, ts.dt) if finite else None
    verdict = gate(candidate=scores.candidate, nominal=scores.nominal, published=scores.published, held_out=H,
                   min_held_out=2, finite=finite, stable=bool(report and report.ok),
                   stability_reasons=list(report.reasons) if report else [], margin=lc.gate_margin)
    blob = save_weights(candidate) if finite else b""
    n = int(ts.u.shape[0])
    metrics = RoundMetrics(heldout=scores, trajectories=n, train_trajectories=n - H,
                           iterations=int(fm[names.ITERATIONS]), final_loss=float(fm[names.FINAL_LOSS]),
                           train_wall_s=float(fm[names.TRAIN_WALL_S]),
                           intervals_with_pairs=int(ts.info.get("pairs_used", 0)),
                           intervals=int(ts.info.get("intervals", 0)))
    if verdict.accept and req.plot_dir and outcome.test is not None:
        try:
            plot_training(Path(req.plot_dir), outcome, outcome.test)
        except Exception:  # noqa: BLE001 - plots never stop a round
            log.debug("plots failed", exc_info=True)
    window = (int(ts.stamps.min()), int(ts.stamps.max())) if ts.stamps is not None else (0, 0)
    return out.model_copy(update={"candidate": Candidate(
        accept=verdict.accept, reasons=verdict.reasons, usable_for_warm_start=finite and bool(report and report.ok),
        blob=blob, sha256=weights_sha256(blob) if blob else "", architecture=fingerprint(candidate) if finite else "",
        metrics=metrics, window=window, round_wall_s=time.perf_counter() - t0)})


def verify_checkpoint(blob: bytes, sha256: str) -> str:
    """Load checkpointed weights (raises on a bad file); returns the architecture fingerprint."""
    from dlfo.model import fingerprint, load_weights

    return fingerprint(load_weights(blob, expected_sha256=sha256))
