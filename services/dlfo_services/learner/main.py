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
window is held as the messages' wire encoding (about a third of their decoded size) and
decoded into each round's snapshot; training's autograd memory is bounded by
``learner.chunk_windows`` (the gradient is accumulated over chunks). The service
announces readiness only once all of these subscriptions are declared, and drivers wait
for it.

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
loss, no unit).

Every published model is also written to ``learner.checkpoint_dir`` (``latest.safetensors``
and ``latest.json``); after a restart the learner verifies and reloads it, publishes it
again for late joiners, and continues from it.
"""

from __future__ import annotations

import hashlib
import json
import logging
import multiprocessing
import threading
import time
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

import numpy as np

from dlfo.config import DlfoConfig
from dlfo.learning.dataset import Recording, TrajectorySet, build_trajectories, recording_dt
from dlfo.runtime.bus import Bus
from dlfo.runtime.service import run_service
from dlfo.wire import codec, topics
from dlfo.wire import messages as m
from dlfo_services.learner import worker
from dlfo_services.learner.rounds import (
    DataCounts,
    Decision,
    RoundPolicy,
    RoundState,
    begin_round,
    check_usable,
    decide,
    end_round,
)

log = logging.getLogger("dlfo.learner")

#: Messages of each kind kept before old ones (outside the data window) are trimmed.
TRIM_AT = 20000
#: The streams of messages the learner keeps, by their :class:`Recording` field.
STREAMS = ("pairs", "commands", "truth", "applied")


class EncodedStream:
    """Messages of one kind, kept as their wire encoding (:func:`dlfo.wire.codec.encode`)
    with their stamps, in arrival order.

    A decoded message costs about three times its encoding (the pydantic object, its
    arrays' headers, and the payload they view): the data window is held encoded and
    decoded only into a round's snapshot.
    """

    __slots__ = ("payloads", "stamps")

    def __init__(self) -> None:
        self.stamps: list[int] = []  # [ns]
        self.payloads: list[bytes] = []

    def __len__(self) -> int:
        return len(self.stamps)

    def append(self, msg: m.Message) -> None:
        self.stamps.append(msg.stamp_ns)
        self.payloads.append(codec.encode(msg))

    def newest(self) -> int | None:
        """The stamp of the message that arrived last [ns]."""
        return self.stamps[-1] if self.stamps else None

    def keep(self, mask: np.ndarray) -> int:
        """Keep the messages where ``mask`` (len(self),) is True; returns how many went."""
        self.stamps = [t for t, k in zip(self.stamps, mask, strict=True) if k]
        self.payloads = [b for b, k in zip(self.payloads, mask, strict=True) if k]
        return int((~mask).sum())

    def stamps_array(self) -> np.ndarray:
        return np.fromiter(self.stamps, np.int64, len(self.stamps))


class OnlineDataset:
    """Thread-safe buffers of the messages the learner trains on: trajectory events as
    messages, everything else encoded (:class:`EncodedStream`)."""

    def __init__(self, max_trajectories: int) -> None:
        self.events: list[m.TrajectoryEvent] = []
        self.streams = {name: EncodedStream() for name in STREAMS}
        self.max_trajectories = max_trajectories
        self.new_intervals = 0
        self.last_pair_t = 0.0
        self._event_ids: set[tuple[str, int, int]] = set()
        self.lock = threading.Lock()

    def add_pair(self, p: m.Correspondences) -> None:
        with self.lock:
            self.streams["pairs"].append(p)
            last = self.events[-1] if self.events else None
            if last is None or last.event == "start" or p.scan_stamps_ns[0] <= last.stamp_ns:
                # inside a trajectory (or no trajectory marks at all, as on a real robot)
                self.new_intervals += 1
                self.last_pair_t = time.monotonic()

    def add_command(self, c: m.WheelCommand) -> None:
        with self.lock:
            self.streams["commands"].append(c)

    def add_applied(self, a: m.AppliedInput) -> None:
        with self.lock:
            self.streams["applied"].append(a)

    def add_event(self, e: m.TrajectoryEvent) -> None:
        with self.lock:
            ident = (e.event, e.index, e.stamp_ns)
            if ident not in self._event_ids:  # recovered or replayed twice
                self._event_ids.add(ident)
                self.events.append(e)

    def add_truth(self, s: m.RobotState) -> None:
        with self.lock:
            self.streams["truth"].append(s)

    def ends(self) -> int:
        with self.lock:
            return sum(1 for e in self.events if e.event == "end")

    def snapshot(self) -> Recording:
        """Complete trajectories only (those with an end event), the newest
        ``max_trajectories``, with every message from 1 s before the first of them."""
        with self.lock:
            ends = {e.index for e in self.events if e.event == "end"}
            starts = [e for e in self.events if e.event == "start" and e.index in ends]
            starts = starts[-self.max_trajectories:]
            snap = Recording()
            snap.events = list(starts)
            first = starts[0] if starts else None
            t0 = first.initial_state.stamp_ns if first is not None and first.initial_state is not None else (
                first.stamp_ns if first is not None else 0)
            t_min = max(t0 - 10**9, 0)
            payloads = {name: [(t, b) for t, b in zip(st.stamps, st.payloads, strict=True) if t >= t_min]
                        for name, st in self.streams.items()}
            self.new_intervals = 0
            self._trim(t_min)
        for name, items in payloads.items():  # decoded outside the lock: subscribers go on
            setattr(snap, name, [codec.decode(b) for _, b in items])
        snap.sort()
        return snap

    def prune(self, grace_ns: int = 10 * 10**9) -> int:
        """Drop messages that no trajectory the learner keeps can use: outside every
        window [start - 1 s, end + 1 s] of the newest ``max_trajectories`` trajectories and
        older than ``grace_ns`` before the newest message (a late start event can still
        claim what came after it). Returns how many were dropped. Keeps memory bounded
        while the robot drives without collecting (tracking, teleop)."""
        margin = 10**9
        with self.lock:
            newest = max((t for st in self.streams.values() if (t := st.newest()) is not None), default=0)
            horizon = newest - grace_ns
            starts = [e for e in self.events if e.event == "start"][-self.max_trajectories:]
            ends = {e.index: e.stamp_ns for e in self.events if e.event == "end"}
            lo = np.array([(e.initial_state.stamp_ns if e.initial_state is not None else e.stamp_ns) - margin
                           for e in starts], np.int64)
            hi = np.array([ends.get(e.index, 2**62) + margin for e in starts], np.int64)
            order = np.argsort(lo)
            lo, hi = lo[order], np.maximum.accumulate(hi[order]) if hi.size else hi
            dropped = 0
            for st in self.streams.values():
                if not len(st):
                    continue
                t = st.stamps_array()
                i = np.searchsorted(lo, t, side="right") - 1  # the last window starting before t
                inside = (i >= 0) & (t <= hi[np.maximum(i, 0)]) if lo.size else np.zeros(t.size, bool)
                keep = inside | (t >= horizon)
                if not keep.all():
                    dropped += st.keep(keep)
            return dropped

    def _trim(self, t_min: int) -> None:
        for st in self.streams.values():
            if len(st) > TRIM_AT:
                st.keep(st.stamps_array() >= t_min)


def usable_trajectories(ts: TrajectorySet, min_pair_fraction: float) -> np.ndarray:
    """(D,) bool: trajectories with enough intervals holding correspondences."""
    return ts.mask.any(-1).mean(axis=1) >= min_pair_fraction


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
        bus.subscribe(topics.REGISTRATION_PAIRS, self.data.add_pair)
        bus.subscribe(topics.ROBOT_APPLIED, self.data.add_applied)
        bus.subscribe(topics.COLLECT_EVENTS, self.data.add_event)
        bus.subscribe(topics.CMD_WHEELS, self.data.add_command)
        bus.subscribe(topics.STATE_TRUTH, self.data.add_truth)
        self.bus.info.update(rounds=0, training=False, model_version=0)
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
            architecture = self._call(threading.Event(), worker.verify_checkpoint, blob, sha)
            self.version, self.architecture = int(meta["version"]), architecture
            self.start_blob = self.published_blob = blob
            log.info("resumed from checkpoint v%d", self.version)
            self._publish(blob, sha, meta.get("metrics", {}), tuple(meta.get("data_window_ns", (0, 0))))
        except Exception as exc:  # noqa: BLE001 - a bad checkpoint is reported, the learner starts fresh
            self.bus.diagnostic("checkpoint_unreadable", f"{blob_path}: {exc}", level="error")

    def _save(self, blob: bytes, sha: str, metrics: dict, window: tuple[int, int]) -> None:
        self.ckpt.mkdir(parents=True, exist_ok=True)
        tmp = self.ckpt / "latest.safetensors.tmp"
        tmp.write_bytes(blob)
        tmp.replace(self.ckpt / "latest.safetensors")
        meta_tmp = self.ckpt / "latest.json.tmp"
        meta_tmp.write_text(json.dumps({"version": self.version, "sha256": sha, "architecture": self.architecture,
                                        "metrics": metrics, "data_window_ns": list(window)}))
        meta_tmp.replace(self.ckpt / "latest.json")

    def _publish(self, blob: bytes, sha: str, metrics: dict, window: tuple[int, int]) -> None:
        flat = {k: float(v) for k, v in metrics.items() if isinstance(v, (int, float)) and np.isfinite(v)}
        self.pub.put(m.ModelWeights(version=self.version, sha256=sha, architecture=self.architecture, metrics=flat,
                                    data_window_ns=window, blob=np.frombuffer(blob, np.uint8)))
        self.bus.info.update(model_version=self.version, **{f"metric_{k}": v for k, v in flat.items()})
        log.info("published model v%d %s", self.version, flat)

    # -- training rounds ----------------------------------------------------------------
    @property
    def rounds(self) -> int:
        """Rounds run so far (failed ones included)."""
        return self.round_state.rounds

    def counts(self) -> DataCounts:
        """What the data set holds now (see :class:`~dlfo_services.learner.rounds.DataCounts`)."""
        ends = self.data.ends()
        with self.data.lock:
            return DataCounts(ends, self.data.new_intervals, self.data.last_pair_t)

    def due(self) -> Decision:
        """Whether a round is due, why, and its budget; a query, it changes nothing
        (see :func:`~dlfo_services.learner.rounds.decide`)."""
        return decide(self.policy, self.round_state, self.counts(), time.monotonic())

    def dataset(self) -> TrajectorySet | None:
        """This round's data set: the snapshot's trajectories with enough pairs."""
        self.bus.count("messages_pruned", self.data.prune())  # nothing to decode that no trajectory uses
        rec = self.data.snapshot()
        try:
            ts = build_trajectories(rec, dt=self._dt(rec), m_corr=self.lc.correspondences)
        except ValueError as exc:
            self.bus.diagnostic("no_training_data", str(exc))
            return None
        # what this round saw, before the minimum-data rule (drivers wait on it)
        self.bus.info.update(last_round_seen_trajectories=int(ts.u.shape[0]),
                             last_round_seen_pairs=int(ts.info["pairs_used"]))
        if self.lc.dump_datasets:
            out = self.ckpt / "datasets"
            out.mkdir(parents=True, exist_ok=True)
            np.savez(out / f"round_{self.rounds + 1:03d}.npz", **ts.arrays())
        keep = usable_trajectories(ts, self.lc.min_pair_fraction)
        self.bus.info.update(last_round_left_out=int((~keep).sum()))
        need = self.policy.min_trajectories
        if check_usable(self.policy, int(keep.sum())) is not None:
            self.bus.diagnostic("not_enough_data", f"{int(keep.sum())} of {ts.u.shape[0]} complete trajectories have "
                                f"pairs on >= {self.lc.min_pair_fraction:.0%} of their intervals; {need} needed",
                                level="info")
            return None
        if not keep.all():
            log.info("round leaves out %d trajectories whose pairs have not all arrived", int((~keep).sum()))
        return ts.select(keep)

    def _dt(self, rec: Recording) -> float:
        """The interval the trajectories were driven at (carried by their events)."""
        dts = {round(e.dt_s, 9) for e in rec.events if e.event == "start"}
        if len(dts) > 1:
            self.bus.diagnostic("mixed_dt", f"trajectories driven at several intervals {sorted(dts)}; using the newest")
        dt = recording_dt(rec)
        return dt if dt is not None else self.cfg.collect.dt_s

    def round(self, stop: threading.Event, decision: Decision) -> bool:
        """One training round with ``decision``'s budget; returns True when a new model was
        published."""
        full = decision.full
        self.bus.info.update(last_round_full=False, last_round_trajectories=0, last_round_pairs=0)
        ts = self.dataset()
        if ts is None:
            return False
        self.bus.info.update(training=True)
        arrays = ts.arrays()
        if self.lc.residual != "plane":  # only the point-to-plane residual reads the normals
            arrays.pop("normals", None)
        req = {"config": self.cfg.model_dump(mode="json"), "arrays": arrays, "dt": ts.dt, "info": ts.info,
               "input_mode": ts.input_mode,
               "start_blob": self.start_blob, "published_blob": self.published_blob,
               "iterations": decision.iterations,
               "held_out": self.lc.held_out, "plot_dir": str(self.ckpt)}
        del arrays
        res = self._call(stop, worker.train_round, req)
        del req
        if res is None:
            return False
        # The pool's queue feeder thread keeps the last object it pickled until it sends
        # the next: a small call lets go of this round's data set copy now.
        self._call(stop, worker.release_memory)
        self.bus.info.update(last_round_trajectories=int(ts.u.shape[0]), last_round_pairs=int(ts.info["pairs_used"]),
                             last_round_full=full, last_round_unit=res["unit"])
        if res["usable_for_warm_start"] and res["accept"]:
            self.start_blob = res["blob"]
        if not res["accept"]:
            msg = f"candidate on {ts.u.shape[0]} trajectories not published: " + "; ".join(res["reasons"])
            self.bus.diagnostic("model_not_published", msg, level="info")
            return False
        self.version += 1
        self.architecture = res["architecture"]
        self.published_blob = res["blob"]
        window = (int(ts.stamps.min()), int(ts.stamps.max()))
        self._save(res["blob"], res["sha256"], res["metrics"], window)
        self._publish(res["blob"], res["sha256"], res["metrics"], window)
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
                    log.exception("training round failed")
                    self.bus.diagnostic("training_error", repr(exc), level="error")
                worker.release_memory()  # the round's data set copy and request, here too
                self.round_state = end_round(self.round_state)
                # reported once the round (and any push from it) is complete
                self.bus.info.update(last_round_s=time.monotonic() - t0, rounds=self.rounds, training=False)
        finally:
            self.close()


def main(cfg: DlfoConfig) -> int:
    return run_service("learner", cfg, lambda bus, c, stop: Learner(bus, c).run(stop))
