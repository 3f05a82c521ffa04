"""The IDA-PBC tracking controller on the current Hamiltonian model, with guarded hot-swap.

Run it: ``dlfo run controller`` (nominal, then pushed models), ``--set
controller.model=nominal`` (or ``oracle``, or a ``.safetensors`` file) to pin a model.
Reads the robot state (``state/truth``, ``state/lidar_odom`` or an estimator topic),
follows the reference (configured, or the latest ``reference/trajectory``), publishes
``cmd/wheels`` stamped with the model version used and ``controller/status``.

A ``model/weights`` push is verified in the subscriber thread (:func:`dlfo.model.loading.
load_control_model`); whether it takes over, is refused or is reverted later is decided
by :class:`dlfo.control.hotswap.HotSwap` on the guard's live predictions
(``controller.guard``), which this service feeds with the bus's events; a model taken
replaces the old one between two ticks. ``select_model`` (``controller/command``): ``nominal``,
``latest``, ``oracle`` (with a payload) or a file in ``controller.model_dir``. A change of the
robot's dynamics seen in the driving model's error (``controller.change``) goes on ``model/change``.
Status ``info``: ``model_version``, ``model_candidate``, ``model_accepted``, ``model_refused``,
``reverted_from``, ``guard_error_m`` [m], ``dynamics_changes``, ``dynamics_change_since_ns``.

Safety: a state older than ``controller.max_state_age_s`` gives a zero command; a
non-finite command is never sent (zero instead, plus a diagnostic). Between a state and
its command (``trigger=state``) the controller only converts the state, runs the law and
sends; the guard window, the status and the guard follow.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from dlfo.config import ConfigError, DlfoConfig, factories
from dlfo.control.guard import ModelGuard
from dlfo.control.hotswap import INITIAL_INFO, Check, Diagnostic, HotSwap, Info, Judgement, LoadedModel, evaluate
from dlfo.control.ida_pbc import IdaPbcController
from dlfo.control.references import Reference
from dlfo.control.scalar import quat_to_rotation
from dlfo.model.loading import NAMED_MODELS, ModelRejected, load_model_file, load_pushed_model, selectable_model
from dlfo.physics.terms import HamiltonianModelLike
from dlfo.runtime.bus import Bus
from dlfo.runtime.service import run_periodic, run_service
from dlfo.wire import messages as m
from dlfo.wire import topics
from dlfo.wire.topics import Topic


class ControllerService:
    def __init__(self, bus: Bus, cfg: DlfoConfig) -> None:
        self.bus, self.cfg, self.cc = bus, cfg, cfg.controller
        self.dt = 1.0 / self.cc.rate_hz
        initial = LoadedModel(self._initial_model(self.cc.model), -1)
        self.version = initial.name
        self.swap = HotSwap(initial, LoadedModel(factories.nominal_control_model(cfg), -1), self.cc.guard,
                            follow_pushes=self.cc.model == "latest", active=self.cc.autostart,
                            key=topics.MODEL_WEIGHTS.name, change=self.cc.change)
        self.guard = ModelGuard(self.cc.guard, self.dt)
        self.law = IdaPbcController(initial.model, self.cc.law)
        self.reference: Reference = factories.reference_from_config(self.cc.reference)
        self.reference_kind = self.cc.reference.kind
        self.ref_t0_ns: int | None = None
        self._lock = threading.Lock()  # around every call of self.swap, and the state/reference
        # the newest state, when it arrived (monotonic [s]), its R (3, 3) and zeta (6,)
        self._state: tuple[m.RobotState, float, np.ndarray, np.ndarray] | None = None
        self.mode = cfg.sim.input.mode
        self.pub_cmd = bus.publisher(topics.CMD_WHEELS)
        self.pub_status, self.pub_change = bus.publisher(topics.CONTROLLER_STATUS), bus.publisher(topics.MODEL_CHANGE)
        self.ticks = 0
        src = {"truth": topics.STATE_TRUTH, "lidar_odom": topics.STATE_LIDAR_ODOM}.get(self.cc.state_source)
        self.state_topic = src or Topic(self.cc.estimator_topic, m.RobotState, "state")
        bus.subscribe(self.state_topic, self._on_state)
        bus.subscribe(topics.REFERENCE, self._on_reference)
        if self.follow_pushes:
            import dlfo.model.checkpoint  # noqa: F401 - import torch now, not on the first push
        bus.subscribe(topics.MODEL_WEIGHTS, self._on_weights)
        bus.subscribe(topics.CONTROLLER_COMMAND, self._on_command)
        bus.info.update(INITIAL_INFO, model_version=self.version)

    @property
    def follow_pushes(self) -> bool:
        return self.swap.follow_pushes

    def _initial_model(self, choice: str) -> HamiltonianModelLike:
        if choice in NAMED_MODELS:
            return factories.named_control_model(choice, self.cfg)
        try:
            return load_model_file(choice, self.dt)
        except OSError as exc:  # the configured file is missing or unreadable: stop, naming the key
            raise ConfigError(f"controller.model={choice}: {exc.strerror or exc}") from None
        except ModelRejected as exc:
            raise ConfigError(f"controller.model={choice}: {exc.reason}") from None

    # -- the hot-swap core's requests and actions -------------------------------------------
    def _run(self, request: Judgement | Check | None, actions: tuple[Info | Diagnostic, ...] = ()) -> None:
        """Carry out ``actions``; run the guard's predictions for ``request`` (no lock held)."""
        for a in actions:
            if isinstance(a, Info):
                self.bus.info.update(a.fields)
            elif isinstance(a, Diagnostic):
                self.bus.diagnostic(a.code, a.detail, key=a.key, level=a.level)
            else:  # a ChangeReport
                self.pub_change.put(m.DynamicsChange(**a.fields))
        if request is not None:
            result = evaluate(self.guard, request)
            with self._lock:
                actions = self.swap.resolve(request, result)
            self._run(None, actions)

    # -- inputs (subscriber threads) ------------------------------------------------------
    def _on_command(self, cmd: m.ControllerCommand) -> None:
        if cmd.action in ("activate", "deactivate"):
            activate = cmd.action == "activate"
            if activate and not self.swap.active:  # judge what is about to drive, before it commands
                with self._lock:
                    request = self.swap.guard_pass(self.guard.window.intervals, force=True)
                self._run(request)
            with self._lock:
                request = self.swap.set_active(activate, self.guard.window.intervals)
                self.law.reset()
                self.ref_t0_ns = None
            if not activate:
                self.guard.window.note_silence()
            self._run(request)  # stopped: a waiting candidate is taken now
            if activate and self.cc.trigger == "state":
                self.tick()  # a lockstep simulator waits for a command (a stale state: zero) first
            return
        try:
            choice = selectable_model(cmd.model, self.cc.model_dir, allow_oracle=self.cc.allow_oracle)
            named = choice in NAMED_MODELS
            chosen = None if choice == "latest" else LoadedModel(
                factories.named_control_model(choice, self.cfg, cmd.payload_mass_kg, cmd.payload_offset_m) if named
                else load_model_file(choice, self.dt), -1)
        except (ModelRejected, OSError, ValueError, KeyError, RuntimeError) as exc:
            why = exc.reason if isinstance(exc, ModelRejected) else exc
            self.bus.diagnostic("model_refused", f"select {cmd.model!r:.200}: {why}",
                                key=topics.CONTROLLER_COMMAND.name, level="error")
            self.bus.info.update(model_refused=f"select {cmd.model!r:.200}")
            return
        with self._lock:
            self.swap.select(chosen)

    def _on_weights(self, msg: m.ModelWeights) -> None:
        with self._lock:
            refusal = self.swap.admit(msg.version)
        if refusal:
            return self._run(None, refusal)
        try:
            model = load_pushed_model(msg, self.dt, self.cc.expected_architecture)
        except ModelRejected as exc:
            self.bus.diagnostic("model_refused", str(exc), key=topics.MODEL_WEIGHTS.name, level="error")
            return
        with self._lock:
            request = self.swap.pushed(LoadedModel(model, msg.version), self.guard.window.intervals)
        self._run(request)

    def _on_reference(self, msg: m.ReferenceTrajectory) -> None:
        try:
            ref = factories.reference_from_message(msg)
        except ValueError as exc:
            self.bus.diagnostic("reference_refused", str(exc), key=topics.REFERENCE.name)
            return
        with self._lock:
            self.reference, self.reference_kind = ref, msg.kind
            self.ref_t0_ns = msg.start_time_ns or None
            self.law.reset()
            self.swap.reference_changed()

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

    # -- the control step ------------------------------------------------------------------
    def _zero(self, reason: str, record: list | None = None, detail: str = "") -> None:
        if detail:
            self.bus.diagnostic(reason, detail, level="error")
        self.pub_cmd.put(m.WheelCommand(mode=self.mode, left=0.0, right=0.0, stop=True, model_version=self.version))
        self._record(record)
        self.guard.window.note_command(np.zeros(2))
        self.bus.count(reason)

    def tick(self, record: list | None = None) -> None:
        """One control step on the newest state: the command, then the guard window (``record``:
        the state that triggered the step, see :meth:`_on_state`), the status and the guard."""
        t_start = time.perf_counter()
        with self._lock:
            taken = self.swap.take_pending()
            entry, ref = self._state, self.reference
        if taken is not None:  # a single reference swap between two ticks
            self.law.set_model(taken.model)
            self.version = taken.name
            self.bus.info.update(model_version=self.version)
        if entry is None or not self.swap.active:
            return
        state, received, R, zeta = entry
        if time.monotonic() - received > self.cc.max_state_age_s:
            return self._zero("stale_state", record)
        if self.ref_t0_ns is None:
            self.ref_t0_ns = state.stamp_ns
        t = (state.stamp_ns - self.ref_t0_ns) / 1e9
        try:
            res = self.law.compute(t, state.position, R, zeta, ref)
            u = res.u
            ul = u.tolist()
        except Exception as exc:  # noqa: BLE001 - the robot must always get a command
            return self._zero("control_error", record, repr(exc))
        if not all(map(math.isfinite, ul)):
            return self._zero("nonfinite_command", record, f"law produced {ul}")
        stamp, version = state.stamp_ns, self.version
        self.pub_cmd.put(m.WheelCommand(stamp_ns=stamp, mode=self.mode, left=ul[0], right=ul[1], model_version=version))
        self._record(record)
        self.guard.window.note_command(u)
        self.ticks += 1
        self.pub_status.put(m.ControllerStatus(
            stamp_ns=stamp, model_version=self.version, reference_kind=self.reference_kind,
            reference_t0_ns=self.ref_t0_ns or 0,
            position_error_m=res.position_error_m, yaw_error_rad=res.yaw_error_rad, saturated=res.saturated,
            matching_residual=res.matching_residual_norm, compute_ms=(time.perf_counter() - t_start) * 1e3,
        ))
        # the guard, after the command is out
        window = self.guard.window
        with self._lock:
            actions = self.swap.tracked(res.position_error_m, window.jumps)
            request = self.swap.guard_pass(window.intervals)
        self._run(request, actions)

    def run(self, stop: threading.Event) -> None:
        self.bus.set_ready()
        if self.cc.trigger == "state":
            stop.wait()
            return
        run_periodic(self.dt, self.tick, stop, on_late=lambda: self.bus.count("late_ticks"))


def main(cfg: DlfoConfig) -> int:
    return run_service("controller", cfg, lambda bus, c, stop: ControllerService(bus, c).run(stop))
