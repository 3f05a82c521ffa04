"""The IDA-PBC tracking controller on the current Hamiltonian model, with guarded hot-swap.

Run it::

    dlfo run controller                                   # nominal, then pushed models
    dlfo run controller --set controller.model=nominal    # pin the nominal model
    dlfo run controller --set controller.model=out/train/model.safetensors
    dlfo run controller --set controller.reference.kind=circle
    dlfo run controller --set controller.guard.enabled=false   # take every verified push

Reads the robot state (``state/truth``, ``state/lidar_odom`` or an estimator topic),
follows the reference (configured, or the latest ``reference/trajectory``), publishes
``cmd/wheels`` stamped with the model version used and ``controller/status``.

Model hot-swap: a ``model/weights`` push is checked (sha256, architecture fingerprint,
finite weights, stability on probe states, finite terms at the current state) in the
subscriber thread. An older or invalid model is refused with a diagnostic and the current
one kept. A restarted controller receives the newest weights from the learner's cache
(late joiner). A model that is taken replaces the old one between two ticks by a single
reference swap: no tick waits for it.

Guard (``controller.guard``, :mod:`dlfo.control.guard`). The controller keeps the last
``window_s`` (3 s) of its own driving as (state, command sent) pairs, from its state
subscription and its own commands (stops are not kept, so the window still holds the
motion before a long stop). A model is scored on it by short open-loop rollouts
(``horizon_s`` 0.5 s, one from every ``stride``-th sample) of the no-slip planar dynamics
its terms M, D, g, dV define (``dynamics=full``: its own 6-DOF equations), from recorded
states under recorded commands: the RMS of |xy error| + ``yaw_weight_m`` |yaw error| [m]
against the recorded states. The same predictor serves the nominal, the oracle and
learned models.

- Takeover: while the controller drives, a verified push (the candidate) takes over only
  if its error <= (1 + ``tolerance``) x the error of the model in use + ``floor_m``
  (0.2, 1 cm), on the same rollouts; otherwise it is refused (diagnostic
  ``model_refused`` with both errors, status ``model_refused``). With fewer than
  ``min_rollouts`` rollouts or ``min_moving_samples`` samples in motion the candidate
  waits (status ``model_candidate``) and is judged again every ``check_every_ticks``
  ticks as data arrives; a newer push replaces it. While the controller is inactive
  nothing is driven by the model and there may be no data of this controller's own to
  judge it on, so a verified push is taken at once (``accept_when_inactive``); it is
  judged on the window as soon as the controller is activated, before its first command,
  and, if the window is still too short then, on one-interval predictions at every tick
  from the second interval on (bounds scaled by (1 / H)^2) until it is judged on a full
  window.
- Revert: a pushed model that drives is checked every ``check_every_ticks`` ticks (10,
  about 1 ms each, after the command is sent: the command path does not wait for it). It
  is reverted when its error exceeds ``max_prediction_error_m`` (5 cm) while the model it
  falls back to predicts the same window better (by the takeover rule), or at once when
  the position error has grown more than ``max_tracking_error_m`` (0.2 m) above its
  smallest value since the model took over (or since the last activation, reference
  change or jump of the robot's pose). The fallback is the model that drove before it
  (the nominal one if none is left); the diagnostic ``model_reverted`` names both versions
  and the reason; status ``reverted_from``; the ControllerStatus ``model_version`` shows
  the fallback from the next tick on.
- A refused or reverted version is never taken again (also not by ``select_model
  latest``); versions only grow, so a re-push of it is refused as not newer.

Model selection (``select_model`` on ``controller/command``): ``nominal``, ``latest``,
``oracle`` (simulation only: ``controller.allow_oracle``) or a ``.safetensors`` file that
resolves inside ``controller.model_dir`` (links followed: no way out of the folder).
Anything else is refused with the diagnostic ``model_refused`` and the model in use is
kept; status ``model_refused`` names the refused selection. The router lets only the
operator identity publish ``controller/command`` (``dlfo acl``).

The pinned models (``nominal``, ``oracle``, a file) are not reverted: they are what the
guard falls back to. Status ``info`` keys: ``model_version``, ``model_candidate`` (a push
waiting for data), ``model_accepted``, ``model_refused``, ``reverted_from`` and
``guard_error_m`` (the driving model's last live prediction error).

Safety: a state older than ``controller.max_state_age_s`` gives a zero command; a
non-finite command is never sent (zero instead, plus a diagnostic).

Command path (``trigger=state``): between a state and its command the controller only
converts the state (one rotation matrix, shared by the law and the guard window), runs
the law (:meth:`dlfo.control.ida_pbc.IdaPbcController.compute`, tens of microseconds) and
sends; the guard window takes the state, then the command, and the status and the guard
follow.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dlfo.config import ConfigError, DlfoConfig
from dlfo.config.factories import reference_from_config, sim_params
from dlfo.control.guard import ModelGuard, TrackingMonitor, Verdict
from dlfo.control.ida_pbc import IdaPbcController
from dlfo.control.models import nominal_jackal_model
from dlfo.control.references import CircleReference, LemniscateReference, PoseGoal, Reference, WaypointTrajectory
from dlfo.control.scalar import quat_to_rotation
from dlfo.physics.terms import HamiltonianModelLike
from dlfo.runtime.bus import Bus
from dlfo.runtime.service import run_periodic, run_service
from dlfo.wire import messages as m
from dlfo.wire import topics
from dlfo.wire.topics import Topic

log = logging.getLogger("dlfo.controller")

#: Models that drove before the current one, kept as fallbacks.
FALLBACK_DEPTH = 8


class ModelRejected(ValueError):
    """A pushed model that failed verification; the text says why."""


@dataclass
class LoadedModel:
    model: HamiltonianModelLike
    version: int  # -1 for models not pushed by the learner


def reference_from_message(msg: m.ReferenceTrajectory) -> Reference:
    p = msg.params
    if msg.kind == "circle":
        return CircleReference(radius_m=p.get("radius_m", 2.0), period_s=p.get("period_s", 20.0),
                               center=(p.get("cx", 0.0), p.get("cy", 0.0)))
    if msg.kind == "lemniscate":
        return LemniscateReference(a_m=p.get("a_m", 2.0), period_s=p.get("period_s", 30.0),
                                   center=(p.get("cx", 0.0), p.get("cy", 0.0)))
    s = np.asarray(msg.samples)
    if msg.kind == "pose":
        if len(s) != 1:
            raise ValueError("a pose reference holds exactly one sample")
        return PoseGoal(x=float(s[0, 1]), y=float(s[0, 2]), yaw=float(s[0, 3]))
    if len(s) < 2 or np.any(np.diff(s[:, 0]) <= 0):
        raise ValueError("waypoints need at least two samples with increasing times")
    return WaypointTrajectory(t=s[:, 0], x=s[:, 1], y=s[:, 2], yaw=np.unwrap(s[:, 3]))


def model_from_weights(msg: m.ModelWeights, expected_architecture: str, dt: float) -> HamiltonianModelLike:
    """Verify a pushed model and wrap it for the control law; raises :class:`ModelRejected`."""
    from dlfo.model.adapter import HamiltonianAdapter
    from dlfo.model.checkpoint import CheckpointError, check_stability, fingerprint, load_weights

    if expected_architecture and msg.architecture != expected_architecture:
        raise ModelRejected(f"architecture {msg.architecture!r} is not the expected {expected_architecture!r}")
    try:
        model = load_weights(msg.blob.tobytes(), expected_sha256=msg.sha256)
    except (CheckpointError, ValueError, KeyError, RuntimeError) as exc:
        raise ModelRejected(f"weights v{msg.version} do not load: {exc}") from None
    if fingerprint(model) != msg.architecture:
        raise ModelRejected("the architecture named in the message differs from the weights' own")
    report = check_stability(model, dt)
    if not report.ok:
        raise ModelRejected(f"weights v{msg.version} fail the stability check: {'; '.join(report.reasons)}")
    return HamiltonianAdapter(model, version=f"v{msg.version}")


#: Models ``select_model`` takes by name; anything else must be a file under ``model_dir``.
NAMED_MODELS = ("nominal", "latest", "oracle")
MODEL_SUFFIX = ".safetensors"


def selectable_model(choice: str, model_dir: str | Path, *, allow_oracle: bool) -> str:
    """What a ``select_model`` command may load: ``nominal``, ``latest``, ``oracle`` (when
    allowed) or a ``.safetensors`` file that resolves (links followed) inside ``model_dir``.

    Returns the name, or the resolved file path; raises :class:`ModelRejected` saying why.
    """
    if choice in NAMED_MODELS:
        if choice == "oracle" and not allow_oracle:
            raise ModelRejected("the oracle model exists only in simulation (controller.allow_oracle=false)")
        return choice
    allowed = f"choose {', '.join(NAMED_MODELS[:-1])}{', oracle' if allow_oracle else ''} or a " \
              f"{MODEL_SUFFIX} file under {model_dir}"
    if not choice or any(ord(c) < 32 for c in choice):
        raise ModelRejected(f"not a model name or file; {allowed}")
    root = Path(model_dir).resolve()
    try:
        path = Path(choice).resolve(strict=True)
    except (OSError, RuntimeError):
        raise ModelRejected(f"no such file; {allowed}") from None
    if not path.is_relative_to(root):
        raise ModelRejected(f"outside the model directory {root}; {allowed}")
    if not path.is_file() or path.suffix != MODEL_SUFFIX:
        raise ModelRejected(f"not a {MODEL_SUFFIX} file; {allowed}")
    return str(path)


def _model_from_file(path: str, dt: float) -> HamiltonianModelLike:
    from dlfo.model.adapter import HamiltonianAdapter
    from dlfo.model.checkpoint import check_stability, load_weights

    model = load_weights(Path(path).read_bytes())
    report = check_stability(model, dt)
    if not report.ok:
        raise ModelRejected(f"{path} fails the stability check: {'; '.join(report.reasons)}")
    return HamiltonianAdapter(model, version=Path(path).stem)


def _probe(model: HamiltonianModelLike) -> None:
    """Finite, well-shaped terms at rest and in motion, or :class:`ModelRejected`."""
    for zeta in (np.zeros(6), np.array([1.0, 0, 0, 0, 0, 0.8])):
        t = model.terms(np.zeros(3), np.eye(3), zeta)
        for name in ("M", "D", "g", "dV_dp", "dV_dR"):
            arr = getattr(t, name)
            if not np.all(np.isfinite(arr)):
                raise ModelRejected(f"model term {name} is not finite on a probe state")
        if np.linalg.eigvalsh(0.5 * (t.M + t.M.T)).min() <= 0:
            raise ModelRejected("model mass matrix is not positive definite on a probe state")


class ControllerService:
    def __init__(self, bus: Bus, cfg: DlfoConfig) -> None:
        self.bus, self.cfg, self.cc = bus, cfg, cfg.controller
        self.dt = 1.0 / self.cc.rate_hz
        self.active = self.cc.autostart
        self.latest: LoadedModel | None = None  # newest verified push not refused, kept while pinned
        self.follow_pushes = self.cc.model == "latest"
        self.current = LoadedModel(self._initial_model(self.cc.model), -1)
        self.law = IdaPbcController(self.current.model, self.cc.law)
        self.reference: Reference = reference_from_config(self.cc.reference)
        self.reference_kind = self.cc.reference.kind
        self.ref_t0_ns: int | None = None
        self._pending: LoadedModel | None = None
        self._lock = threading.Lock()
        # the newest state, when it arrived (monotonic [s]), its R (3, 3) and zeta (6,)
        self._state: tuple[m.RobotState, float, np.ndarray, np.ndarray] | None = None
        self.mode = cfg.sim.input.mode
        # -- the guard (see the module docstring)
        self.gp = self.cc.guard
        self.guard = ModelGuard(self.gp, self.dt)
        self.tracking = TrackingMonitor(self.gp.max_tracking_error_m)
        self.candidate: LoadedModel | None = None  # a verified push waiting for the guard
        self._candidate_seen = -1  # window intervals when the candidate was last judged
        self.fallbacks: list[LoadedModel] = []  # models that drove before the current one
        self.refused: set[int] = set()  # versions refused or reverted by the guard: never again
        self.proven: set[int] = set()  # versions the guard has judged on a full window
        self._nominal = LoadedModel(nominal_jackal_model(), -1)  # the last fallback
        self._check_now = False
        self._guard_ticks = 0
        self._jumps_seen = 0
        self._checked_at = -1  # window intervals at the last check
        self.pub_cmd = bus.publisher(topics.CMD_WHEELS)
        self.pub_status = bus.publisher(topics.CONTROLLER_STATUS)
        self.ticks = 0
        src = {"truth": topics.STATE_TRUTH, "lidar_odom": topics.STATE_LIDAR_ODOM}.get(self.cc.state_source)
        self.state_topic = src or Topic(self.cc.estimator_topic, m.RobotState, "state")
        bus.subscribe(self.state_topic, self._on_state)
        bus.subscribe(topics.REFERENCE, self._on_reference)
        if self.follow_pushes:
            import dlfo.model.checkpoint  # noqa: F401 - import torch now, not on the first push
        bus.subscribe(topics.MODEL_WEIGHTS, self._on_weights)
        bus.subscribe(topics.CONTROLLER_COMMAND, self._on_command)
        bus.info.update(model_version=self.version, model_candidate="", model_accepted="", model_refused="",
                        reverted_from="")

    @property
    def version(self) -> str:
        return self.current.model.version

    def _initial_model(self, choice: str) -> HamiltonianModelLike:
        if choice in ("nominal", "latest"):
            return nominal_jackal_model()
        if choice == "oracle":
            from dlfo.sim.truth import TrueDiffDriveModel

            model = TrueDiffDriveModel(sim_params(self.cfg))
            model.version = "oracle"
            return model
        from dlfo.model.checkpoint import CheckpointError

        try:
            return _model_from_file(choice, self.dt)
        except OSError as exc:  # the configured file is missing or unreadable: stop, naming the key
            raise ConfigError(f"controller.model={choice}: {exc.strerror or exc}") from None
        except (CheckpointError, ModelRejected) as exc:
            raise ConfigError(f"controller.model={choice}: {exc}") from None

    # -- inputs (subscriber threads) ------------------------------------------------------
    def _on_command(self, cmd: m.ControllerCommand) -> None:
        if cmd.action in ("activate", "deactivate"):
            if cmd.action == "activate" and not self.active:
                # judge what is about to drive on the driving so far, before it commands
                self._guard_pass(force=True)
            self.active = cmd.action == "activate"
            with self._lock:
                self.law.reset()
                self.ref_t0_ns = None
                self.tracking.reset()
            if not self.active:
                self.guard.window.note_silence()
                self._judge_candidate()  # inactive: a waiting candidate is taken now
            if self.active and self.cc.trigger == "state":
                # A lockstep simulator waits for a command before its next state: answer
                # at once (a stale state gives a zero command, which starts the loop).
                self.tick()
            return
        try:
            choice = selectable_model(cmd.model, self.cc.model_dir, allow_oracle=self.cc.allow_oracle)
            if choice == "latest":
                chosen = self.latest or LoadedModel(nominal_jackal_model(), -1)
            else:
                chosen = LoadedModel(self._initial_model(choice), -1)
        except (ModelRejected, OSError, ValueError, KeyError, RuntimeError) as exc:
            self.bus.diagnostic("model_refused", f"select {cmd.model!r:.200}: {exc}",
                                key=topics.CONTROLLER_COMMAND.name, level="error")
            self.bus.info.update(model_refused=f"select {cmd.model!r:.200}")
            return
        self.follow_pushes = choice == "latest"
        with self._lock:
            self._pending = chosen

    def _on_weights(self, msg: m.ModelWeights) -> None:
        with self._lock:
            newest = max([-1, *self.refused] + [x.version for x in (self.latest, self._pending, self.candidate)
                                                if x is not None])
        if msg.version <= newest:
            self.bus.diagnostic("model_not_newer", f"weights v{msg.version} are not newer than v{newest}",
                                key=topics.MODEL_WEIGHTS.name)
            return
        try:
            model = model_from_weights(msg, self.cc.expected_architecture, self.dt)
            _probe(model)
        except ModelRejected as exc:
            self.bus.diagnostic("model_refused", str(exc), key=topics.MODEL_WEIGHTS.name, level="error")
            return
        loaded = LoadedModel(model, msg.version)
        with self._lock:
            if not self.follow_pushes:
                self.latest = loaded
                log.info("model v%d verified (kept: the controller is pinned to %s)", msg.version, self.version)
                return
            if self.candidate is not None:
                log.info("candidate v%d replaced by the newer v%d", self.candidate.version, msg.version)
            self.candidate = loaded
            self._candidate_seen = -1
        log.info("model v%d verified", msg.version)
        self._judge_candidate()

    def _on_reference(self, msg: m.ReferenceTrajectory) -> None:
        try:
            ref = reference_from_message(msg)
        except ValueError as exc:
            self.bus.diagnostic("reference_refused", str(exc), key=topics.REFERENCE.name)
            return
        with self._lock:
            self.reference, self.reference_kind = ref, msg.kind
            self.ref_t0_ns = msg.start_time_ns or None
            self.law.reset()
            self.tracking.reset()

    def _on_state(self, msg: m.RobotState) -> None:
        R = np.array(quat_to_rotation(msg.orientation.tolist())).reshape(3, 3)
        zeta = np.concatenate((msg.linear_velocity, msg.angular_velocity))
        with self._lock:
            self._state = (msg, time.monotonic(), R, zeta)
        record = [(msg.stamp_ns / 1e9, msg.position, R, zeta)]
        try:
            if self.cc.trigger == "state":
                # the guard window takes the state once its command is out (before the
                # command is noted): the command does not wait for the window's bookkeeping
                self.tick(record)
        finally:
            self._record(record)

    def _record(self, record: list | None) -> None:
        """Add the state held in ``record`` (a one-element list, emptied) to the guard window."""
        if record:
            self.guard.window.add_state(*record.pop())

    # -- the guard ------------------------------------------------------------------------
    def _judge_candidate(self) -> None:
        """Take, refuse or keep waiting with the candidate (any thread)."""
        with self._lock:
            cand, current = self.candidate, self.current
            if cand is None:
                return
            self._candidate_seen = self.guard.window.intervals
        if not self.gp.enabled:
            verdict = Verdict("accept", None, None, 0, 0, "guard off")
        elif not self.active and self.gp.accept_when_inactive:
            verdict = Verdict("accept", None, None, 0, 0, "taken while the controller is inactive")
        else:
            try:
                verdict = self.guard.compare(cand.model, current.model)
            except Exception as exc:  # noqa: BLE001 - a model that cannot predict is not taken
                verdict = Verdict("refuse", None, None, 0, 0, f"prediction failed: {exc!r}")
        with self._lock:
            if self.candidate is not cand or (verdict.decision != "accept" and self.current is not current):
                return  # superseded, or the model it was compared with is gone: judge again
            if verdict.decision == "wait":
                self.bus.info.update(model_candidate=f"v{cand.version}")
                return
            self.candidate = None
            self.bus.info.update(model_candidate="")
            if verdict.decision == "accept":
                self.latest = cand
                self._pending = cand
                if verdict.error_m is not None:
                    self.proven.add(cand.version)
            else:
                self.refused.add(cand.version)
        if verdict.decision == "accept":
            self.bus.info.update(model_accepted=f"v{cand.version}")
            log.info("model v%d taken at the next tick: %s", cand.version, verdict.detail)
        else:
            self.bus.info.update(model_refused=f"v{cand.version}")
            self.bus.diagnostic("model_refused", f"weights v{cand.version} not taken, {current.model.version} "
                                f"kept: {verdict.detail}", key=f"{topics.MODEL_WEIGHTS.name}/v{cand.version}",
                                level="error")

    def _fallback(self, bad: LoadedModel) -> LoadedModel:
        """What replaces ``bad``: the model in use if ``bad`` has not taken over yet, else
        the newest earlier model not refused, else the nominal one (call under the lock)."""
        earlier = list(reversed(self.fallbacks))
        if self._pending is bad:
            earlier.insert(0, self.current)
        for prev in earlier:
            if prev is not bad and prev.version not in self.refused:
                return prev
        return self._nominal

    def _revert(self, bad: LoadedModel, reason: str) -> None:
        """Stop using ``bad`` (driving, or taken to drive from the next tick) for good."""
        with self._lock:
            if bad.version < 0 or bad.version in self.refused:
                return
            fallback = self._fallback(bad)
            if self._pending is bad:
                self._pending = None if fallback is self.current else fallback
            elif self.current is bad:
                self._pending = fallback
            else:
                return
            self.refused.add(bad.version)
            self.fallbacks = [f for f in self.fallbacks if f is not fallback]
            if self.latest is bad:
                self.latest = fallback if fallback.version >= 0 else None
        self.bus.info.update(reverted_from=bad.model.version, model_refused=bad.model.version)
        self.bus.diagnostic("model_reverted", f"model {bad.model.version} reverted to {fallback.model.version}: "
                            f"{reason}", key=f"{topics.MODEL_WEIGHTS.name}/v{bad.version}", level="error")

    def _guard_pass(self, force: bool = False) -> None:
        """Every ``check_every_ticks`` ticks (every tick for a pushed model not judged yet;
        ``force``: now, active or not): judge the candidate on new data, or check the pushed
        model that drives (or is about to)."""
        self._guard_ticks += 1
        if not self.gp.enabled:
            return
        with self._lock:
            waiting = self.candidate is not None and self._candidate_seen != self.guard.window.intervals
            driving = self._pending if self._pending is not None else self.current
            unjudged = driving.version >= 0 and driving.version not in self.proven
        if not (force or self._check_now or unjudged or self._guard_ticks >= self.gp.check_every_ticks):
            return
        seen = self.guard.window.intervals
        if not (force or self._check_now) and seen == self._checked_at:
            return  # nothing new to judge on (the robot stands still)
        self._guard_ticks, self._check_now, self._checked_at = 0, False, seen
        if waiting:
            self._judge_candidate()
            return
        if driving.version < 0 or driving.version in self.refused or not (self.active or force):
            return
        with self._lock:
            fallback = self._fallback(driving)
        try:
            verdict = self.guard.check(driving.model, fallback.model)
            if verdict.decision == "wait" and unjudged:
                verdict = self.guard.check(driving.model, fallback.model, early=True)
            elif verdict.decision == "keep":
                self.proven.add(driving.version)
        except Exception as exc:  # noqa: BLE001 - a model that cannot predict does not drive
            verdict = Verdict("revert", None, None, 0, 0, f"prediction failed: {exc!r}")
        if verdict.error_m is not None:
            self.bus.info.update(guard_error_m=round(verdict.error_m, 5))
        if verdict.decision == "revert":
            self._revert(driving, verdict.detail)

    # -- the control step ------------------------------------------------------------------
    def _swap_if_pending(self) -> None:
        with self._lock:
            pending, self._pending = self._pending, None
            if pending is not None and pending is not self.current:
                if self.current.version not in self.refused:
                    kept = [f for f in self.fallbacks if f is not self.current and f is not pending]
                    self.fallbacks = (kept + [self.current])[-FALLBACK_DEPTH:]
                self.tracking.reset()
                self._check_now = True
        if pending is not None:
            self.law.set_model(pending.model)
            self.current = pending
            self.bus.info.update(model_version=self.version)
            log.info("now using model %s", self.version)

    def _zero(self, reason: str, record: list | None = None) -> None:
        self.pub_cmd.put(m.WheelCommand(mode=self.mode, left=0.0, right=0.0, stop=True, model_version=self.version))
        self._record(record)
        self.guard.window.note_command(np.zeros(2))
        self.bus.count(reason)

    def tick(self, record: list | None = None) -> None:
        """One control step on the newest state: the command first, then the bookkeeping
        (``record``: the state that triggered the step, for the guard window, see
        :meth:`_on_state`), the status and the guard."""
        t_start = time.perf_counter()
        self._swap_if_pending()
        with self._lock:
            entry, ref = self._state, self.reference
        if entry is None or not self.active:
            return
        state, received, R, zeta = entry
        if time.monotonic() - received > self.cc.max_state_age_s:
            self._zero("stale_state", record)
            return
        if self.ref_t0_ns is None:
            self.ref_t0_ns = state.stamp_ns
        t = (state.stamp_ns - self.ref_t0_ns) / 1e9
        try:
            res = self.law.compute(t, state.position, R, zeta, ref)
            u = res.u
            ul = u.tolist()
        except Exception as exc:  # noqa: BLE001 - the robot must always get a command
            self.bus.diagnostic("control_error", repr(exc), level="error")
            self._zero("control_error", record)
            return
        if not all(map(math.isfinite, ul)):
            self.bus.diagnostic("nonfinite_command", f"law produced {ul}", level="error")
            self._zero("nonfinite_command", record)
            return
        stamp = state.stamp_ns
        self.pub_cmd.put(m.WheelCommand(stamp_ns=stamp, mode=self.mode, left=ul[0], right=ul[1],
                                        model_version=self.version))
        self._record(record)
        self.guard.window.note_command(u)
        self.ticks += 1
        self.pub_status.put(m.ControllerStatus(
            stamp_ns=stamp, model_version=self.version, reference_kind=self.reference_kind,
            position_error_m=res.position_error_m, yaw_error_rad=res.yaw_error_rad, saturated=res.saturated,
            matching_residual=res.matching_residual_norm, compute_ms=(time.perf_counter() - t_start) * 1e3,
        ))
        # the guard, after the command is out
        if self.guard.window.jumps != self._jumps_seen:  # the robot was moved: a new start
            self._jumps_seen = self.guard.window.jumps
            self.tracking.reset()
        current = self.current
        if self.gp.enabled and current.version >= 0 and self.tracking.exceeded(res.position_error_m):
            self._revert(current, f"position error {res.position_error_m:.3f} m grew more than "
                         f"{self.gp.max_tracking_error_m:.3f} m above its best {self.tracking.best:.3f} m "
                         f"since it took over")
        self._guard_pass()

    def run(self, stop: threading.Event) -> None:
        self.bus.set_ready()
        if self.cc.trigger == "state":
            stop.wait()
            return
        run_periodic(self.dt, self.tick, stop, on_late=lambda: self.bus.count("late_ticks"))


def main(cfg: DlfoConfig) -> int:
    return run_service("controller", cfg, lambda bus, c, stop: ControllerService(bus, c).run(stop))
