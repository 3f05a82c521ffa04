"""Training rounds of the online learner, run in a worker process.

The learner service keeps its subscriptions, status and liveliness in its own process and
hands each round to one long-lived worker process (``spawn``: the worker shares no Zenoh
threads or locks with the service). A round request and its result are plain Python data
(paths, bytes, numbers) passed over a local pipe between two processes of the same
service; nothing received from the network is unpickled, and weights travel as
safetensors bytes. The round's messages reach the worker as a file of their wire
encodings, which it decodes with the bus's own decoder: the service never holds the
decoded window, and memory a decode leaves behind stays in the worker.

A round:

0. decodes the snapshot and builds the data set (:func:`prepare`): the complete
   trajectories with enough intervals holding pairs, or nothing and a diagnostic;
1. trains a candidate (warm-started from the given weights, else the nominal model) on
   all but the last ``held_out`` trajectories;
2. scores the candidate, the nominal model and the published model on the same held-out
   trajectories: the mean open-loop position error over ``eval_horizon_s`` in metres when
   every held-out trajectory has complete true states and inputs (simulation), else the
   observation loss on their correspondences (no unit: never a distance);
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

from dlfo.runtime.procmem import reset_peak, status_mb
from dlfo.runtime.service import die_with_parent
from dlfo_services.learner.rounds import RoundPolicy, check_usable

log = logging.getLogger("dlfo.learner.worker")

#: Units of a held-out score.
UNIT_METRES = "m"
UNIT_OBS_LOSS = "observation_loss"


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
    service reports of it: ``diagnostics`` as (code, detail, level), ``info`` as status fields."""

    ts: Any  # TrajectorySet | None
    diagnostics: list[tuple[str, str, str]]
    info: dict[str, Any]


def prepare(cfg: Any, snapshot_path: Path, policy: RoundPolicy, dump_path: Path | None = None) -> Prepared:
    """Decode a round's snapshot (:class:`~dlfo_services.learner.window.EncodedSnapshot`)
    and build its data set: the complete trajectories with at least
    ``learner.min_pair_fraction`` of their intervals holding pairs, when the policy finds
    them enough (:func:`~dlfo_services.learner.rounds.check_usable`)."""
    from dlfo.learning.dataset import build_trajectories, recording_dt
    from dlfo_services.learner.window import EncodedSnapshot, usable_trajectories

    lc = cfg.learner
    diagnostics: list[tuple[str, str, str]] = []
    rec = EncodedSnapshot.read(snapshot_path).decode()
    dts = {round(e.dt_s, 9) for e in rec.events if e.event == "start"}
    if len(dts) > 1:
        diagnostics.append(("mixed_dt", f"trajectories driven at several intervals {sorted(dts)}; using the newest",
                            "warn"))
    dt = recording_dt(rec)  # the interval the trajectories were driven at, as their events carry it
    try:
        ts = build_trajectories(rec, dt=dt if dt is not None else cfg.collect.dt_s, m_corr=lc.correspondences)
    except ValueError as exc:
        return Prepared(None, [*diagnostics, ("no_training_data", str(exc), "warn")], {})
    del rec
    # what this round saw, before the minimum-data rule (drivers wait on it)
    info: dict[str, Any] = {"last_round_seen_trajectories": int(ts.u.shape[0]),
                            "last_round_seen_pairs": int(ts.info["pairs_used"])}
    if dump_path is not None:
        dump_path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(dump_path, **ts.arrays())
    keep = usable_trajectories(ts, lc.min_pair_fraction)
    info["last_round_left_out"] = int((~keep).sum())
    if check_usable(policy, int(keep.sum())) is not None:
        diagnostics.append(("not_enough_data", f"{int(keep.sum())} of {ts.u.shape[0]} complete trajectories have "
                            f"pairs on >= {lc.min_pair_fraction:.0%} of their intervals; {policy.min_trajectories} "
                            "needed",
                            "info"))
        return Prepared(None, diagnostics, info)
    ts = ts.select(keep) if not keep.all() else ts
    if lc.residual != "plane":  # only the point-to-plane residual reads the normals
        ts = dataclasses.replace(ts, normals=None)
    return Prepared(ts, diagnostics, info)


def round_memory() -> dict[str, float]:
    """This worker's memory once a round is over: ``rss_mb``, its resident size at rest
    (after :func:`release_memory`), and ``peak_mb``, the round's peak [MiB], with ``pid``.
    The peak is then reset, so each round reports its own. Values are NaN off Linux."""
    try:
        st = status_mb()
    except OSError:
        st = {}
    mem = {"pid": os.getpid(), "rss_mb": st.get("VmRSS", math.nan), "peak_mb": st.get("VmHWM", math.nan)}
    reset_peak()
    return mem


def train_round(req: dict[str, Any]) -> dict[str, Any]:
    """One training round (:func:`_train_round`), then :func:`release_memory`; the result
    carries the worker's memory at rest and the round's peak (:func:`round_memory`)."""
    try:
        res = _train_round(req)
    finally:
        release_memory()
    res["memory"] = round_memory()
    return res


def _train_round(req: dict[str, Any]) -> dict[str, Any]:
    """One training round (see module docstring). ``req`` keys: ``config`` (the config tree),
    ``snapshot`` (the path of the round's :class:`~dlfo_services.learner.window.EncodedSnapshot`),
    ``policy`` (:class:`~dlfo_services.learner.rounds.RoundPolicy`), ``dump`` (a path for the
    data set's arrays, or None), ``start_blob`` (weights to warm-start from, or None),
    ``published_blob`` (or None), ``iterations``, ``held_out``, ``plot_dir`` (or None).

    Returns ``trained`` (False: no data set, see ``diagnostics``), ``diagnostics``,
    ``info`` and, when trained, the data set's size (``trajectories``, ``pairs``), its time
    window (``window`` [ns]) and the candidate's verdict, weights and metrics."""
    import torch

    from dlfo.config import validate_tree
    from dlfo.config.factories import build_model
    from dlfo.learning.train import data_config, fit_from_config, heldout_score, plot_training
    from dlfo.model import check_stability, fingerprint, load_weights, save_weights, weights_sha256

    cfg = validate_tree(req["config"])
    lc = cfg.learner
    dump = Path(req["dump"]) if req.get("dump") else None
    prep = prepare(cfg, Path(req["snapshot"]), req["policy"], dump)
    out: dict[str, Any] = {"trained": False, "diagnostics": prep.diagnostics, "info": prep.info}
    if prep.ts is None:
        return out
    ts = prep.ts
    del prep
    release_memory()  # the decoded messages are gone: training's peak does not stack on what they held
    out.update(trajectories=int(ts.u.shape[0]), pairs=int(ts.info["pairs_used"]),
               window=(int(ts.stamps.min()), int(ts.stamps.max())) if ts.stamps is not None else (0, 0))
    cfg = data_config(cfg, ts)  # the model and the nominal built for the data's input mode
    H = int(req["held_out"])
    start = load_weights(req["start_blob"]) if req.get("start_blob") else build_model(cfg)
    t0 = time.perf_counter()
    outcome = fit_from_config(cfg, ts, model=start, iterations=int(req["iterations"]), held_out=H)
    candidate = outcome.model
    held = ts.split(H)[1]
    complete = held.complete_truth()
    if complete is not None and complete.u.shape[0] == H:
        unit, test = UNIT_METRES, complete
    else:  # some held-out truth or input is missing: the observation loss, on all of them
        unit, test = UNIT_OBS_LOSS, dataclasses.replace(held, states=None)

    def score(model: Any) -> float:
        return heldout_score(model, test, cfg) if unit == UNIT_OBS_LOSS or test.states is not None else float("nan")

    cand_score = score(candidate)
    nominal_score = score(build_model(cfg))
    published_score = score(load_weights(req["published_blob"])) if req.get("published_blob") else None
    finite = (not outcome.metrics["diverged"]) and bool(np.isfinite(cand_score)) and all(
        bool(torch.isfinite(p).all()) for p in candidate.parameters())
    report = check_stability(candidate, ts.dt) if finite else None
    verdict = gate(candidate=cand_score, nominal=nominal_score, published=published_score, held_out=H,
                   min_held_out=2, finite=finite, stable=bool(report and report.ok),
                   stability_reasons=list(report.reasons) if report else [], margin=lc.gate_margin)
    blob = save_weights(candidate) if finite else b""
    key = "heldout_pos_err" if unit == UNIT_METRES else "heldout_obs_loss"
    unit_suffix = "_m" if unit == UNIT_METRES else ""
    metrics: dict[str, float] = {
        key + unit_suffix: cand_score,
        key + "_nominal" + unit_suffix: nominal_score,
        "heldout_trajectories": float(H), "trajectories": float(ts.u.shape[0]),
        "train_trajectories": float(ts.u.shape[0] - H), "iterations": float(outcome.metrics["iterations"]),
        "final_loss": float(outcome.metrics["final_loss"]), "train_wall_s": float(outcome.metrics["train_wall_s"]),
        "intervals_with_pairs": float(ts.info.get("pairs_used", 0)),
        "intervals": float(ts.info.get("intervals", 0)),
    }
    if published_score is not None:
        metrics[key + "_published" + unit_suffix] = published_score
    if verdict.accept and req.get("plot_dir"):
        try:
            plot_training(Path(req["plot_dir"]), outcome, test)
        except Exception:  # noqa: BLE001 - plots never stop a round
            log.debug("plots failed", exc_info=True)
    return {
        **out, "trained": True,
        "accept": verdict.accept, "reasons": verdict.reasons, "unit": unit, "metrics": metrics,
        "blob": blob, "sha256": weights_sha256(blob) if blob else "",
        "architecture": fingerprint(candidate) if finite else "",
        "usable_for_warm_start": finite and bool(report and report.ok),
        "identifiable": outcome.metrics.get("identifiable", {}),
        "round_wall_s": time.perf_counter() - t0,
    }


def verify_checkpoint(blob: bytes, sha256: str) -> str:
    """Load checkpointed weights (raises on a bad file); returns the architecture fingerprint."""
    from dlfo.model import fingerprint, load_weights

    return fingerprint(load_weights(blob, expected_sha256=sha256))
