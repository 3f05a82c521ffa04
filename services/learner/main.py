"""The online learner: trains the port-Hamiltonian model while the robot drives.

Run it::

    dlfo run learner
    dlfo run learner --set learner.online_iterations=100 --set learner.retrain_every_intervals=400

Builds trajectories from ``registration/pairs``, ``cmd/wheels`` and each trajectory's x0
(``collect/events``; without events, contiguous runs of pairs starting at rest), keeps a
sliding window of the last ``learner.max_trajectories``, and retrains (warm start) each
time ``learner.retrain_every_intervals`` new intervals with pairs have arrived. The last
complete trajectory is held out. A model is published on ``model/weights`` (safetensors
plus version, sha256, architecture fingerprint, metrics and the data window) only when
its weights are finite, its held-out error beats the last published model's, and it
passes the stability check (bounded M^-1 D, finite rollouts on probe states).

Every published model is also written to ``learner.checkpoint_dir`` (``latest.safetensors``
and ``latest.json``); after a restart the learner reloads it, publishes it again for late
joiners, and continues from it.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path

import numpy as np

from dlfo import messages as m
from dlfo import topics
from dlfo.bus import Bus
from dlfo.config import DlfoConfig
from dlfo.dataset import Recording, build_trajectories
from dlfo.runtime import run_service

log = logging.getLogger("dlfo.learner")


class OnlineDataset:
    """Thread-safe buffers of the messages the learner trains on."""

    def __init__(self, max_trajectories: int) -> None:
        self.rec = Recording()
        self.max_trajectories = max_trajectories
        self.new_intervals = 0
        self.last_pair_t = 0.0
        self.ends_at_last_round = 0
        self._event_ids: set[tuple[str, int, int]] = set()
        self.lock = threading.Lock()

    def add_pair(self, p: m.Correspondences) -> None:
        with self.lock:
            self.rec.pairs.append(p)
            last = self.rec.events[-1] if self.rec.events else None
            if last is None or last.event == "start" or p.scan_stamps_ns[0] <= last.stamp_ns:
                # inside a trajectory (or no trajectory marks at all, as on a real robot)
                self.new_intervals += 1
                self.last_pair_t = time.monotonic()

    def add_command(self, c: m.WheelCommand) -> None:
        with self.lock:
            self.rec.commands.append(c)

    def add_event(self, e: m.TrajectoryEvent) -> None:
        with self.lock:
            ident = (e.event, e.index, e.stamp_ns)
            if ident not in self._event_ids:  # recovered or replayed twice
                self._event_ids.add(ident)
                self.rec.events.append(e)

    def add_truth(self, s: m.RobotState) -> None:
        with self.lock:
            self.rec.truth.append(s)

    def snapshot(self) -> Recording:
        """Complete trajectories only (an end event, or every run but the newest)."""
        with self.lock:
            ends = {e.index for e in self.rec.events if e.event == "end"}
            starts = [e for e in self.rec.events if e.event == "start" and e.index in ends]
            starts = starts[-self.max_trajectories:]
            snap = Recording()
            snap.events = list(starts)
            first = starts[0] if starts else None
            t0 = first.initial_state.stamp_ns if first is not None and first.initial_state is not None else (
                first.stamp_ns if first is not None else 0)
            t_min = max(t0 - 10**9, 0)
            snap.pairs = [p for p in self.rec.pairs if p.stamp_ns >= t_min]
            snap.commands = [c for c in self.rec.commands if c.stamp_ns >= t_min]
            snap.truth = [s for s in self.rec.truth if s.stamp_ns >= t_min]
            self.new_intervals = 0
            self.ends_at_last_round = len(ends)
            self._trim(t_min)
        snap.sort()
        return snap

    def _trim(self, t_min: int) -> None:
        for name in ("pairs", "commands", "truth"):
            lst = getattr(self.rec, name)
            if len(lst) > 20000:
                setattr(self.rec, name, [x for x in lst if x.stamp_ns >= t_min])


class Learner:
    def __init__(self, bus: Bus, cfg: DlfoConfig) -> None:
        from dlfo.train import build_model

        self.bus, self.cfg, self.lc = bus, cfg, cfg.learner
        self.data = OnlineDataset(self.lc.max_trajectories)
        self.model = build_model(cfg)
        self.version = 0
        self.best_error = float("inf")
        self.rounds = 0
        self._round_trajectories = 0
        self._round_pairs = 0
        self._round_full = False
        self._full_round_done = False
        self._settled = False
        self.published = None  # the model last pushed (the bar a new one must beat)
        self.ckpt = Path(self.lc.checkpoint_dir)
        self.pub = bus.publisher(topics.MODEL_WEIGHTS)
        bus.subscribe(topics.REGISTRATION_PAIRS, self.data.add_pair)
        bus.subscribe(topics.CMD_WHEELS, self.data.add_command)
        bus.subscribe(topics.COLLECT_EVENTS, self.data.add_event)
        bus.subscribe(topics.STATE_TRUTH, self.data.add_truth)
        self._resume()

    # -- checkpoints -----------------------------------------------------------------
    def _resume(self) -> None:
        from dlfo.model import CheckpointError, load_weights

        blob_path, meta_path = self.ckpt / "latest.safetensors", self.ckpt / "latest.json"
        if not blob_path.exists() or not meta_path.exists():
            return
        try:
            meta = json.loads(meta_path.read_text())
            blob = blob_path.read_bytes()
            self.model = load_weights(blob, expected_sha256=meta["sha256"])
            self.version, self.best_error = int(meta["version"]), float(meta.get("heldout_error_m", "inf"))
            self.published = load_weights(blob)
            log.info("resumed from checkpoint v%d", self.version)
            self._publish(blob, meta.get("metrics", {}), tuple(meta.get("data_window_ns", (0, 0))))
        except (CheckpointError, OSError, ValueError, KeyError) as exc:
            self.bus.diagnostic("checkpoint_unreadable", f"{blob_path}: {exc}", level="error")

    def _save(self, blob: bytes, sha: str, metrics: dict, window: tuple[int, int], error: float) -> None:
        self.ckpt.mkdir(parents=True, exist_ok=True)
        tmp = self.ckpt / "latest.safetensors.tmp"
        tmp.write_bytes(blob)
        tmp.replace(self.ckpt / "latest.safetensors")
        (self.ckpt / "latest.json").write_text(json.dumps({
            "version": self.version, "sha256": sha, "metrics": metrics, "data_window_ns": list(window),
            "heldout_error_m": error,
        }))

    def _publish(self, blob: bytes, metrics: dict, window: tuple[int, int]) -> None:
        from dlfo.model import fingerprint, weights_sha256

        flat = {k: float(v) for k, v in metrics.items() if isinstance(v, (int, float)) and np.isfinite(v)}
        self.pub.put(m.ModelWeights(version=self.version, sha256=weights_sha256(blob),
                                    architecture=fingerprint(self.model), metrics=flat, data_window_ns=window,
                                    blob=np.frombuffer(blob, np.uint8)))
        self.bus.info.update(model_version=self.version, **{f"metric_{k}": v for k, v in flat.items()})
        log.info("published model v%d %s", self.version, flat)

    # -- training rounds ----------------------------------------------------------------
    def ready(self) -> bool:
        """Enough new data, or a trajectory completed and its pairs have all arrived."""
        d = self.data
        with d.lock:
            ends = sum(1 for e in d.rec.events if e.event == "end")
            if ends < 2 or d.last_pair_t == 0.0:
                return False
            if d.new_intervals >= self.lc.retrain_every_intervals:
                self._settled = False
                return True
            # Once data stops arriving: one full-budget round on everything there is.
            self._settled = time.monotonic() - d.last_pair_t > 1.0
            return self._settled and (d.new_intervals > 0 or not self._full_round_done)

    def round(self) -> bool:
        """One training round; returns True when a new model was published."""
        import copy

        from dlfo.model import check_stability, save_weights, weights_sha256
        from dlfo.train import build_model, fit, heldout_score

        self._full_round_done = self._settled  # also when this round finds nothing to train on
        rec = self.data.snapshot()
        try:
            ts = build_trajectories(rec, dt=self.cfg.collect.dt_s, m_corr=self.lc.correspondences)
        except ValueError as exc:
            self.bus.diagnostic("no_training_data", str(exc))
            return False
        if ts.u.shape[0] < 2:
            return False
        self._round_trajectories = int(ts.u.shape[0])
        self._round_pairs = int(ts.info["pairs_used"])
        candidate = copy.deepcopy(self.model)
        # A round on data that has stopped growing gets the full iteration budget.
        iterations = self.lc.iterations if self._settled else self.lc.online_iterations
        self._round_full = self._settled
        outcome = fit(self.cfg, ts, model=candidate, iterations=iterations, held_out=1)
        metrics = outcome.metrics
        err_info = metrics.get("heldout_pos_err_m")
        # The bar: the last published model (or the nominal one) on the same held-out data.
        held = ts.split(1)[1]
        test = (held.complete_truth() or held).to_training_data(self.lc.dtype)
        error = err_info["learned"] if err_info else heldout_score(candidate, test, self.cfg)
        nominal_score = err_info["nominal"] if err_info else heldout_score(build_model(self.cfg), test, self.cfg)
        self.best_error = nominal_score if self.published is None else heldout_score(self.published, test, self.cfg)
        if metrics["diverged"] or not np.isfinite(error):
            self.bus.diagnostic("training_diverged", f"round on {ts.info} diverged; model kept", level="warn")
            return False
        report = check_stability(candidate, ts.dt)
        if not report.ok:
            self.bus.diagnostic("model_unstable", "; ".join(report.reasons), level="warn")
            return False
        if error >= self.best_error:
            log.info("candidate held-out score %.4g does not beat v%d (%.4g)", error, self.version, self.best_error)
            self.model = candidate  # keep training from it, but do not publish
            return False
        self.model, self.best_error = candidate, error
        self.published = copy.deepcopy(candidate)
        self.version += 1
        blob = save_weights(candidate)
        window = (int(ts.stamps.min()), int(ts.stamps.max()))
        # heldout_score_nominal: the nominal model's score on the same held-out data, in the
        # same unit (metres with true states, else the observation loss).
        flat = {"heldout_score": error, "heldout_score_nominal": nominal_score, "final_loss": metrics["final_loss"],
                "train_wall_s": metrics["train_wall_s"], "trajectories": float(ts.u.shape[0])}
        if err_info:
            flat["heldout_error_nominal_m"] = err_info["nominal"]
        self._save(blob, weights_sha256(blob), flat, window, error)
        self._publish(blob, flat, window)
        try:
            from dlfo.train import plot_training

            plot_training(self.ckpt, outcome, test)
        except Exception:  # noqa: BLE001 - plots never stop the learner
            log.debug("plots failed", exc_info=True)
        return True

    def run(self, stop: threading.Event) -> None:
        while not stop.wait(0.2):
            if self.ready():
                t0 = time.monotonic()
                self._round_trajectories = self._round_pairs = 0
                self._round_full = False
                try:
                    self.round()
                except Exception as exc:  # noqa: BLE001 - the learner keeps serving its last model
                    log.exception("training round failed")
                    self.bus.diagnostic("training_error", repr(exc), level="error")
                self.rounds += 1
                # reported once the round (and any push from it) is complete
                self.bus.info.update(last_round_s=time.monotonic() - t0, rounds=self.rounds,
                                     last_round_trajectories=self._round_trajectories,
                                     last_round_pairs=self._round_pairs, last_round_full=self._round_full)


def main(cfg: DlfoConfig) -> int:
    return run_service("learner", cfg, lambda bus, c, stop: Learner(bus, c).run(stop))
