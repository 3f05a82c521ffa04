"""The IDA-PBC tracking controller on the current Hamiltonian model, with live hot-swap.

Run it::

    dlfo run controller                                   # nominal, then pushed models
    dlfo run controller --set controller.model=nominal    # pin the nominal model
    dlfo run controller --set controller.model=out/train/model.safetensors
    dlfo run controller --set controller.reference.kind=circle

Reads the robot state (``state/truth``, ``state/lidar_odom`` or an estimator topic),
follows the reference (configured, or the latest ``reference/trajectory``), publishes
``cmd/wheels`` stamped with the model version used and ``controller/status``.

Model hot-swap: a ``model/weights`` push is checked (sha256, architecture fingerprint,
finite weights, stability on probe states, finite terms at the current state) in the
subscriber thread, and the new model replaces the old one between two ticks by a single
reference swap: no tick waits for it. An older or invalid model is refused with a
diagnostic and the current one kept. A restarted controller receives the newest weights
from the learner's cache (late joiner).

Safety: a state older than ``controller.max_state_age_s`` gives a zero command; a
non-finite command is never sent (zero instead, plus a diagnostic).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dlfo import messages as m
from dlfo import topics
from dlfo.bus import Bus
from dlfo.config import DlfoConfig
from dlfo.control.ida_pbc import IdaPbcController
from dlfo.control.models import nominal_jackal_model
from dlfo.control.references import CircleReference, LemniscateReference, PoseGoal, Reference, WaypointTrajectory
from dlfo.geometry import quat_to_matrix
from dlfo.hamiltonian_api import HamiltonianModelLike
from dlfo.runtime import run_periodic, run_service
from dlfo.topics import Topic

log = logging.getLogger("dlfo.controller")


class ModelRejected(ValueError):
    """A pushed model that failed verification; the text says why."""


@dataclass
class LoadedModel:
    model: HamiltonianModelLike
    version: int  # -1 for models not pushed by the learner


def reference_from_config(rc) -> Reference:  # type: ignore[no-untyped-def]
    if rc.kind == "circle":
        return CircleReference(radius_m=rc.radius_m, period_s=rc.period_s, center=rc.center)
    if rc.kind == "lemniscate":
        return LemniscateReference(a_m=rc.a_m, period_s=rc.period_s, center=rc.center)
    x, y, yaw = rc.goal
    return PoseGoal(x=x, y=y, yaw=yaw)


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
        self.latest: LoadedModel | None = None  # newest verified push, kept while pinned
        self.follow_pushes = self.cc.model == "latest"
        self.current = LoadedModel(self._initial_model(self.cc.model), -1)
        self.law = IdaPbcController(self.current.model, self.cc.law)
        self.reference: Reference = reference_from_config(self.cc.reference)
        self.reference_kind = self.cc.reference.kind
        self.ref_t0_ns: int | None = None
        self._pending: LoadedModel | None = None
        self._lock = threading.Lock()
        self._state: tuple[m.RobotState, float] | None = None
        self.mode = cfg.sim.input.mode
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
        bus.info.update(model_version=self.version)

    @property
    def version(self) -> str:
        return self.current.model.version

    def _initial_model(self, choice: str) -> HamiltonianModelLike:
        if choice in ("nominal", "latest"):
            return nominal_jackal_model()
        if choice == "oracle":
            from dlfo.services.sim_robot.main import sim_params
            from dlfo.sim.truth import TrueDiffDriveModel

            model = TrueDiffDriveModel(sim_params(self.cfg))
            model.version = "oracle"
            return model
        return _model_from_file(choice, self.dt)

    # -- inputs (subscriber threads) ------------------------------------------------------
    def _on_command(self, cmd: m.ControllerCommand) -> None:
        if cmd.action in ("activate", "deactivate"):
            self.active = cmd.action == "activate"
            with self._lock:
                self.law.reset()
                self.ref_t0_ns = None
            if self.active and self.cc.trigger == "state":
                # A lockstep simulator waits for a command before its next state: answer
                # at once (a stale state gives a zero command, which starts the loop).
                self.tick()
            return
        try:
            if cmd.model == "latest":
                self.follow_pushes = True
                chosen = self.latest or LoadedModel(nominal_jackal_model(), -1)
            else:
                self.follow_pushes = False
                chosen = LoadedModel(self._initial_model(cmd.model), -1)
        except (ModelRejected, OSError, ValueError) as exc:
            self.bus.diagnostic("model_refused", f"select {cmd.model!r}: {exc}", key=topics.CONTROLLER_COMMAND.name)
            return
        with self._lock:
            self._pending = chosen

    def _on_weights(self, msg: m.ModelWeights) -> None:
        with self._lock:
            newest = max(self.latest.version if self.latest else -1, self._pending.version if self._pending else -1)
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
            self.latest = loaded
            if self.follow_pushes:
                self._pending = loaded
        log.info("model v%d verified%s", msg.version, "; swapping at the next tick" if self.follow_pushes else "")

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

    def _on_state(self, msg: m.RobotState) -> None:
        with self._lock:
            self._state = (msg, time.monotonic())
        if self.cc.trigger == "state":
            self.tick()

    # -- the control step ------------------------------------------------------------------
    def _swap_if_pending(self) -> None:
        with self._lock:
            pending, self._pending = self._pending, None
        if pending is not None:
            self.law.set_model(pending.model)
            self.current = pending
            self.bus.info.update(model_version=self.version)
            log.info("now using model %s", self.version)

    def _zero(self, reason: str) -> None:
        self.pub_cmd.put(m.WheelCommand(mode=self.mode, left=0.0, right=0.0, model_version=self.version))
        self.bus.count(reason)

    def tick(self) -> None:
        t_start = time.perf_counter()
        self._swap_if_pending()
        with self._lock:
            entry, ref = self._state, self.reference
        if entry is None or not self.active:
            return
        state, received = entry
        if time.monotonic() - received > self.cc.max_state_age_s:
            self._zero("stale_state")
            return
        if self.ref_t0_ns is None:
            self.ref_t0_ns = state.stamp_ns
        t = (state.stamp_ns - self.ref_t0_ns) / 1e9
        zeta = np.concatenate([state.linear_velocity, state.angular_velocity])
        try:
            res = self.law.compute(t, state.position, quat_to_matrix(state.orientation), zeta, ref)
            u = res.u
        except Exception as exc:  # noqa: BLE001 - the robot must always get a command
            self.bus.diagnostic("control_error", repr(exc), level="error")
            self._zero("control_error")
            return
        if not np.all(np.isfinite(u)):
            self.bus.diagnostic("nonfinite_command", f"law produced {u.tolist()}", level="error")
            self._zero("nonfinite_command")
            return
        stamp = state.stamp_ns
        self.pub_cmd.put(m.WheelCommand(stamp_ns=stamp, mode=self.mode, left=float(u[0]), right=float(u[1]),
                                        model_version=self.version))
        self.ticks += 1
        self.pub_status.put(m.ControllerStatus(
            stamp_ns=stamp, model_version=self.version, reference_kind=self.reference_kind,
            position_error_m=res.position_error_m, yaw_error_rad=res.yaw_error_rad, saturated=res.saturated,
            matching_residual=res.matching_residual_norm, compute_ms=(time.perf_counter() - t_start) * 1e3,
        ))

    def run(self, stop: threading.Event) -> None:
        self.bus.set_ready()
        if self.cc.trigger == "state":
            stop.wait()
            return
        run_periodic(self.dt, self.tick, stop, on_late=lambda: self.bus.count("late_ticks"))


def main(cfg: DlfoConfig) -> int:
    return run_service("controller", cfg, lambda bus, c, stop: ControllerService(bus, c).run(stop))
