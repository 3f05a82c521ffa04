"""The online learner: trains the port-Hamiltonian model while the robot drives.

Run it::

    dlfo run learner
    dlfo run learner --set learner.online_iterations=100 --set learner.retrain_every_intervals=400

Data. The learner's data set is built by the same function, from the same messages, as
``build_trajectories`` of a recording (:mod:`dlfo.learning.dataset`): trajectory boundaries and x0
(``collect/events``), correspondences (``registration/pairs``) and the inputs the robot
applied (``robot/applied``, with the true state after each interval in simulation) all
travel on the recoverable journal class, so a sample lost on the way is fetched again;
``cmd/wheels`` and ``state/truth`` are used only for robots that publish no applied
inputs. An interval whose input never arrived is masked, never zero-filled. The data
window is held as the messages' wire encoding (about a third of their decoded size,
:mod:`.window`); each round's part of it goes to the training worker as a file of
encodings, and the worker decodes it and builds the data set, so the service never holds
decoded data. Training's memory is bounded by ``learner.memory_budget_mb`` (a round
whose estimated pass exceeds it accumulates the gradient over chunks). The service
announces readiness only once all of these subscriptions are declared, and drivers wait
for it. After each round its status reports the worker's memory: ``worker_rss_mb`` at rest
(once the round has released what it allocated) and ``worker_round_peak_mb``, the round's
peak; both grow with the data window (about 1 MiB per 100-interval trajectory at the peak)
up to ``learner.max_trajectories``.

Rounds. Each time ``learner.retrain_every_intervals`` new intervals with pairs have
arrived, or once data has stopped arriving (one round with the full iteration budget), a
round trains a candidate (warm start) in a worker process (:mod:`.worker`), so that
subscriptions, status and liveliness never starve while torch trains. A round needs
``min_train_trajectories`` + ``held_out`` complete trajectories with at least
``min_pair_fraction`` of their intervals holding pairs (a trajectory whose registration
still lags waits for a later round).

Gate. A candidate is published on ``model/weights`` (safetensors plus version, sha256,
architecture fingerprint, metrics and the data window) only when it is finite and stable
(bounded M^-1 D, finite rollouts on probe states), was evaluated on at least two held-out
trajectories, and beats both the nominal model and the published model on those same
trajectories. Held-out figures name their unit: ``heldout_pos_err_m`` (metres, open-loop
position error, only from complete true states) or ``heldout_obs_loss`` (the observation
loss, no unit); every metric and status field is named in :mod:`dlfo.learning.metrics`.

Every published model is also written to ``learner.checkpoint_dir`` (``latest.safetensors``
and ``latest.json``); after a restart the learner verifies and reloads it, publishes it
again for late joiners, and continues from it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import multiprocessing
import os
import tempfile
import threading
import time
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

import numpy as np

from dlfo.config import DlfoConfig
from dlfo.learning import metrics as names
from dlfo.learning.rounds import RoundRequest, RoundResult
from dlfo.runtime.bus import Bus
from dlfo.runtime.service import run_service
from dlfo.wire import messages as m
from dlfo.wire import topics
from dlfo_services.learner import worker
from dlfo_services.learner.rounds import (
    DataCounts,
    Decision,
    Reason,
    RoundPolicy,
    RoundState,
    begin_round,
    decide,
    end_round,
)
from dlfo_services.learner.window import OnlineDataset

log = logging.getLogger("dlfo.learner")

class Learner:
    def __init__(self, bus: Bus, cfg: DlfoConfig) -> None:
        self.bus, self.cfg, self.lc = bus, cfg, cfg.learner
        self.data = OnlineDataset(self.lc.max_trajectories)
        self.version = 0
        self.policy = RoundPolicy.from_config(self.lc)
        self.round_state = RoundState()  # changed only by run(), through begin_round / end_round
        self.start_blob: bytes | None = None  # weights the next round warm-starts from
        self.published_blob: bytes | None = None  # the model last pushed (a bar to beat)
        self.architecture = ""
        self.ckpt = Path(self.lc.checkpoint_dir)
        self._pool: ProcessPoolExecutor | None = None
        self.pub = bus.publisher(topics.MODEL_WEIGHTS)
        # the window keeps each message's bus bytes (decoded here to be checked, not re-encoded)
        bus.subscribe(topics.REGISTRATION_PAIRS, self.data.add_pair, with_bytes=True)
        bus.subscribe(topics.ROBOT_APPLIED, self.data.add_applied, with_bytes=True)
        bus.subscribe(topics.COLLECT_EVENTS, self.data.add_event)
        bus.subscribe(topics.CMD_WHEELS, self.data.add_command, with_bytes=True)
        bus.subscribe(topics.STATE_TRUTH, self.data.add_truth, with_bytes=True)
        bus.subscribe(topics.MODEL_CHANGE, self.on_change)
        self.rounds_trained = 0  # rounds that trained a candidate (a round can find too little data)
        self.bus.info.update({names.ROUNDS: 0, names.ROUNDS_TRAINED: 0, names.TRAINING: False,
                              names.MODEL_VERSION: 0})
        self._resume()

    # -- the worker process ------------------------------------------------------------
    def _worker(self) -> ProcessPoolExecutor:
        if self._pool is None:
            self._pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"),
                                             initializer=worker.init_worker)
        return self._pool

    def start_worker(self, stop: threading.Event) -> None:
        """Start the worker and wait until it has imported torch and the model code."""
        version = self._call(stop, worker.warm_up)
        log.info("training worker up (torch %s)", version)

    def _call(self, stop: threading.Event, fn: Any, *args: Any) -> Any:
        """Run ``fn(*args)`` in the worker; None when told to stop. A crashed worker is
        replaced for the next call."""
        fut: Future = self._worker().submit(fn, *args)
        while not fut.done():
            if stop.wait(0.1):
                fut.cancel()
                return None
        try:
            return fut.result()
        except BrokenProcessPool:
            self._pool = None
            raise

    def close(self) -> None:
        if self._pool is not None:
            procs = list((getattr(self._pool, "_processes", None) or {}).values())
            self._pool.shutdown(wait=False, cancel_futures=True)
            for proc in procs:  # a round in progress is abandoned
                proc.terminate()

    # -- checkpoints -----------------------------------------------------------------
    def _resume(self) -> None:
        blob_path, meta_path = self.ckpt / "latest.safetensors", self.ckpt / "latest.json"
        if not blob_path.exists() or not meta_path.exists():
            return
        try:
            meta = json.loads(meta_path.read_text())
            blob = blob_path.read_bytes()
            sha = hashlib.sha256(blob).hexdigest()
            if sha != meta["sha256"]:
                raise ValueError(f"sha256 {sha[:12]} differs from the recorded {str(meta['sha256'])[:12]}")
            metrics = names.check_published(meta.get("metrics", {}))
            architecture = self._call(threading.Event(), worker.verify_checkpoint, blob, sha)
            self.version, self.architecture = int(meta["version"]), architecture
            self.start_blob = self.published_blob = blob
            log.info("resumed from checkpoint v%d", self.version)
            self._publish(blob, sha, metrics, tuple(meta.get("data_window_ns", (0, 0))))
        except Exception as exc:  # noqa: BLE001 - a bad checkpoint is reported, the learner starts fresh
            self.bus.diagnostic(names.DIAG_CHECKPOINT_UNREADABLE, f"{blob_path}: {exc}", level="error")

    def _save(self, blob: bytes, sha: str, metrics: dict[str, float], window: tuple[int, int]) -> None:
        self.ckpt.mkdir(parents=True, exist_ok=True)
        tmp = self.ckpt / "latest.safetensors.tmp"
        tmp.write_bytes(blob)
        tmp.replace(self.ckpt / "latest.safetensors")
        meta_tmp = self.ckpt / "latest.json.tmp"
        meta_tmp.write_text(json.dumps({"version": self.version, "sha256": sha, "architecture": self.architecture,
                                        "metrics": metrics, "data_window_ns": list(window)}))
        meta_tmp.replace(self.ckpt / "latest.json")

    def _publish(self, blob: bytes, sha: str, metrics: dict[str, float], window: tuple[int, int]) -> None:
        """Push a model; ``metrics`` by their names (:func:`~dlfo.learning.metrics.check_published`),
        the finite ones published."""
        flat = {k: float(v) for k, v in metrics.items() if math.isfinite(v)}
        self.pub.put(m.ModelWeights(version=self.version, sha256=sha, architecture=self.architecture, metrics=flat,
                                    data_window_ns=window, blob=np.frombuffer(blob, np.uint8)))
        self.bus.info.update({names.MODEL_VERSION: self.version,
                              **{names.status_field(k): v for k, v in flat.items()}})
        log.info("published model v%d %s", self.version, flat)

    # -- training rounds ----------------------------------------------------------------
    @property
    def rounds(self) -> int:
        """Rounds run so far (failed ones included)."""
        return self.round_state.rounds

    def counts(self) -> DataCounts:
        """What the data set holds now (see :class:`~dlfo_services.learner.rounds.DataCounts`)."""
        ends = self.data.ends()
        adapt, adapt_new = self.data.adaptation_counts()
        with self.data.lock:
            return DataCounts(ends, self.data.new_intervals, self.data.last_pair_t,
                              adapting=self.data.adapt_since_ns is not None, adapt_trajectories=adapt,
                              adapt_new=adapt_new)

    def on_change(self, change: m.DynamicsChange) -> None:
        """A change of the robot's dynamics reported by the controller: adapt on the
        closed-loop driving since its start (``learner.adapt``)."""
        if not self.lc.adapt.enabled:
            return
        version = change.model_version
        if not (version.startswith("v") and version[1:].isdigit() and 0 < int(version[1:]) <= self.version):
            # a model this learner did not push (the nominal, the oracle, a file): nothing of
            # its own to adapt; it starts adapting only once one of its models drives
            log.info("dynamics change reported for model %r, not one of this learner's: not adapting", version)
            return
        with self.data.lock:
            starts = [e for e in self.data.events if e.event == "start"]
        dt = starts[-1].dt_s if starts else self.cfg.sim.physics.control_period_s
        self.data.begin_adaptation(change.since_ns, self.lc.adapt.segment_steps, dt, self.lc.adapt.max_trajectories)
        self.bus.info.update({names.ADAPTING_SINCE_NS: int(change.since_ns)})
        log.info("dynamics changed since %d ns (%s): adapting on closed-loop driving", change.since_ns,
                 change.source)

    def due(self) -> Decision:
        """Whether a round is due, why, and its budget; a query, it changes nothing
        (see :func:`~dlfo_services.learner.rounds.decide`)."""
        return decide(self.policy, self.round_state, self.counts(), time.monotonic())

    def round(self, stop: threading.Event, decision: Decision) -> bool:
        """One training round with ``decision``'s budget; returns True when a new model was
        published. The worker decodes the snapshot and builds the data set
        (:func:`~dlfo_services.learner.worker.prepare`)."""
        full = decision.full
        adapting = decision.reason == Reason.ADAPTING
        self.bus.info.update({names.LAST_ROUND_FULL: False, names.LAST_ROUND_TRAJECTORIES: 0,
                              names.LAST_ROUND_PAIRS: 0, names.LAST_ROUND_ADAPT: adapting})
        self.bus.count("messages_pruned", self.data.prune())  # nothing to decode that no trajectory uses
        self.ckpt.mkdir(parents=True, exist_ok=True)
        fd, name = tempfile.mkstemp(prefix=".round-", suffix=".bin", dir=self.ckpt)
        os.close(fd)
        path = Path(name)
        try:
            snap = self.data.adaptation_snapshot() if adapting else self.data.snapshot()
            if adapting:
                with self.data.lock:
                    spans = {k: (st.stamps[0], st.stamps[-1], len(st)) if len(st) else None
                             for k, st in self.data.streams.items()}
                log.info("adaptation round: %d trajectories since %d ns; window %s; snapshot %s",
                         len(snap.payloads["events"]), self.data.adapt_since_ns, spans,
                         {k: len(v) for k, v in snap.payloads.items()})
            snap.write(path)
            del snap
            dump = self.ckpt / "datasets" / f"round_{self.rounds + 1:03d}.npz" if self.lc.dump_datasets else None
            req = RoundRequest(config=self.cfg.model_dump(mode="json"), snapshot=str(path),
                               min_trajectories=self.policy.adapt_min_trajectories if adapting
                               else self.policy.min_trajectories, dump=str(dump) if dump else None,
                               start_blob=self.start_blob, published_blob=self.published_blob,
                               iterations=decision.iterations, held_out=self.lc.held_out,
                               plot_dir=str(self.ckpt)).to_wire()
            self.bus.info.update({names.TRAINING: True})
            text = self._call(stop, worker.train_round, req)
            del req
        finally:
            path.unlink(missing_ok=True)
        if text is None:
            return False
        # The pool's queue feeder thread keeps the last object it pickled until it sends
        # the next: a small call lets go of this round's request now.
        self._call(stop, worker.release_memory)
        return self._take(RoundResult.from_wire(text), full)

    def _take(self, res: RoundResult, full: bool) -> bool:
        """Report a round's result and publish its candidate if the gate accepted it;
        returns True when a new model was published."""
        for d in res.diagnostics:
            self.bus.diagnostic(d.code, d.detail, level=d.level)
        if res.seen is not None:
            self.bus.info.update(res.seen.status())
        mem = res.memory
        if mem is not None and mem.rss_mb is not None and mem.peak_mb is not None:
            # the worker at rest (between rounds) and at this round's peak [MiB]
            self.bus.info.update({names.WORKER_PID: mem.pid, names.WORKER_RSS_MB: round(mem.rss_mb, 1),
                                  names.WORKER_ROUND_PEAK_MB: round(mem.peak_mb, 1)})
        cand = res.candidate
        if cand is None:
            return False
        self.rounds_trained += 1
        self.bus.info.update({names.ROUNDS_TRAINED: self.rounds_trained})
        if res.seen is not None and res.seen.left_out:
            log.info("round leaves out %d trajectories whose pairs have not all arrived", res.seen.left_out)
        trajectories = cand.metrics.trajectories
        self.bus.info.update({names.LAST_ROUND_TRAJECTORIES: trajectories,
                              names.LAST_ROUND_PAIRS: cand.metrics.intervals_with_pairs,
                              names.LAST_ROUND_FULL: full, names.LAST_ROUND_UNIT: cand.metrics.heldout.unit})
        if cand.usable_for_warm_start and cand.accept:
            self.start_blob = cand.blob
        if not cand.accept:
            msg = f"candidate on {trajectories} trajectories not published: " + "; ".join(cand.reasons)
            self.bus.diagnostic(names.DIAG_MODEL_NOT_PUBLISHED, msg, level="info")
            return False
        metrics = cand.metrics.published()
        self.version += 1
        self.architecture = cand.architecture
        self.published_blob = cand.blob
        self._save(cand.blob, cand.sha256, metrics, cand.window)
        self._publish(cand.blob, cand.sha256, metrics, cand.window)
        return True

    def _prune_loop(self, stop: threading.Event, period_s: float = 5.0) -> None:
        while not stop.wait(period_s):
            self.bus.count("messages_pruned", self.data.prune())

    def run(self, stop: threading.Event) -> None:
        try:
            self.start_worker(stop)
            self.bus.set_ready()
            # pruned on its own thread: a round can take minutes, and what the robot sends
            # meanwhile (tracking, teleop) must not pile up until it ends
            threading.Thread(target=self._prune_loop, args=(stop,), name="learner-prune", daemon=True).start()
            while not stop.wait(0.2):
                decision = self.due()
                if not decision.due:
                    continue
                log.debug("round due: %s", decision.reason)
                t0 = time.monotonic()
                # a round on settled data counts as the full round even when it finds nothing to train on
                self.round_state = begin_round(self.round_state, decision)
                try:
                    self.round(stop, decision)
                except Exception as exc:  # noqa: BLE001 - the learner keeps serving its last model
                    # A stop signal sent to the process group reaches the worker too, maybe
                    # before this process has handled it: the round is abandoned, not failed.
                    if stop.is_set() or (isinstance(exc, BrokenProcessPool) and stop.wait(1.0)):
                        log.info("training round abandoned: stopping (%s)", type(exc).__name__)
                        break
                    log.exception("training round failed")
                    self.bus.diagnostic(names.DIAG_TRAINING_ERROR, repr(exc), level="error")
                worker.release_memory()  # the round's data set copy and request, here too
                self.round_state = end_round(self.round_state)
                # reported once the round (and any push from it) is complete
                self.bus.info.update({names.LAST_ROUND_S: time.monotonic() - t0, names.ROUNDS: self.rounds,
                                      names.TRAINING: False})
        finally:
            self.close()


def main(cfg: DlfoConfig) -> int:
    return run_service("learner", cfg, lambda bus, c, stop: Learner(bus, c).run(stop))
