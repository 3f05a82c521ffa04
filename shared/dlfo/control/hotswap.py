"""Which model drives the controller: the guarded hot-swap as a state machine.

:class:`HotSwap` holds the model in use, the model taken to drive from the next tick, a
pushed model waiting to be judged, the fallback chain and the versions never to be taken
again. Its methods are the events (a push, a judgement, a guard check, a tick, a tracking
error, an activation, a selection); they return what the caller must do: a
:class:`Judgement` or :class:`Check` to evaluate with a :class:`dlfo.control.guard.
ModelGuard` (:func:`evaluate`, which may take hundreds of milliseconds, so run it outside
the caller's lock) and actions to carry out (:class:`Info` status fields,
:class:`Diagnostic` messages). It has no bus, no thread and no clock of its own and is not
thread safe: a caller driving it from several threads holds one lock around each call.

Phases (:attr:`HotSwap.phase`, derived from the fields so that they cannot disagree):

- ``STEADY``: the driving model is pinned (nominal, oracle, a file: version -1) or a
  pushed model judged on a full window; nothing waits.
- ``CANDIDATE``: a verified push waits for enough live data to be judged (it is judged
  against the model that drives from the next tick).
- ``PENDING``: a model was taken (a judged push, a selection, a revert's fallback); it
  drives from the next tick (:meth:`HotSwap.take_pending`).
- ``PROBATION``: a pushed model drives that has not been judged on a full window (taken
  while the controller was inactive, or by selection): it is checked at every guard pass,
  on one-interval predictions while the window is too short.

Transitions (the guard of ``controller.guard``, :class:`dlfo.control.params.GuardParams`):

- push (:meth:`~HotSwap.pushed`): not newer than every version seen -> refused
  (``model_not_newer``, :meth:`~HotSwap.admit`); pinned -> kept as ``latest``, nothing
  else changes; else -> ``CANDIDATE`` (a newer push replaces a waiting one).
- judgement (:meth:`~HotSwap.judgement`, :meth:`~HotSwap.resolve`): guard off, or the
  controller inactive with ``accept_when_inactive`` -> taken at once (``PENDING``, not
  proven); error <= (1 + tolerance) x the error of the model it would replace + floor_m
  -> taken (``PENDING``, proven); above -> refused for good (``model_refused``); too little
  data -> stays ``CANDIDATE``. A verdict on a candidate that was replaced meanwhile, or
  (unless taken) against a model no longer next to drive, is dropped: judged again.
- tick (:meth:`~HotSwap.take_pending`): ``PENDING`` -> the taken model drives; the one
  it replaces joins the fallbacks (unless refused), the tracking bound restarts and the
  next guard pass checks at once.
- guard pass (:meth:`~HotSwap.guard_pass`, every ``check_every_ticks`` ticks, every tick
  in ``PROBATION``, at once after a swap and at activation): a waiting candidate with new
  data -> judgement; else a pushed driving model -> :class:`Check`; its verdict ``keep``
  on a full window proves it (``STEADY``), ``revert`` reverts it.
- tracking (:meth:`~HotSwap.tracked`): the position error of a pushed driving model grew
  more than ``max_tracking_error_m`` above its best since it took over (or since the last
  activation, reference change or jump of the pose) -> revert.
- revert (:meth:`~HotSwap.revert`): the model (driving, or taken to drive next) is
  refused for good; the fallback (:meth:`~HotSwap.fallback_for`: the model in use if the
  bad one has not taken over yet, else the newest earlier model not refused, else the
  nominal one) becomes ``PENDING`` (``model_reverted``).
- selection (:meth:`~HotSwap.select`): a pinned model, or ``latest`` (the newest verified
  push not refused, else the nominal one) -> ``PENDING``; pinning moves a waiting
  candidate to ``latest`` without judging it.
- activation (:meth:`~HotSwap.set_active`): restarts the tracking bound; while inactive
  pushes are taken at once (above).
- dynamics change (``controller.change``, :class:`dlfo.control.change.ChangeDetector`): a
  model not pushed (nominal, oracle, a file) is also checked at the guard passes while the
  controller drives (:class:`Check` with ``observe``: its error only, never a revert); the
  full-window error of the model that drives feeds the detector, which re-arms whenever
  another model takes over and at a new reference. A change gives a :class:`ChangeReport`
  (the ``model/change`` message), status fields ``dynamics_changes``,
  ``dynamics_change_since_ns`` and a ``dynamics_changed`` warning.

Versions only grow, and a refused or reverted version is never taken again.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from enum import Enum

from dlfo.control.change import ChangeDetector, ChangeEvent
from dlfo.control.guard import ModelGuard, TrackingMonitor, Verdict
from dlfo.control.params import ChangeParams, GuardParams
from dlfo.physics.terms import HamiltonianModelLike

log = logging.getLogger(__name__)

#: Models that drove before the current one, kept as fallbacks.
FALLBACK_DEPTH = 8

#: The status fields the actions set (besides ``guard_error_m``).
STATUS_FIELDS = ("model_candidate", "model_accepted", "model_refused", "reverted_from")
#: The status fields at start-up (``dynamics_change_since_ns``: 0 while none was seen).
INITIAL_INFO: dict = {**dict.fromkeys(STATUS_FIELDS, ""), "dynamics_changes": 0, "dynamics_change_since_ns": 0}

_NOTHING: tuple = ()


class Phase(Enum):
    """Where the hot-swap stands (see the module docstring)."""

    STEADY = "steady"
    CANDIDATE = "candidate"
    PENDING = "pending"
    PROBATION = "probation"


@dataclass(frozen=True, eq=False)
class LoadedModel:
    """A model for the control law and its version (the learner's; -1 for a model not
    pushed: nominal, oracle, a file). Compared by identity."""

    model: HamiltonianModelLike
    version: int

    @property
    def pushed(self) -> bool:
        return self.version >= 0

    @property
    def name(self) -> str:
        return self.model.version


@dataclass(frozen=True)
class Info:
    """Status fields to set (the service's ``info``)."""

    fields: dict


@dataclass(frozen=True)
class Diagnostic:
    """A diagnostic to publish."""

    code: str
    detail: str
    key: str
    level: str = "error"


@dataclass(frozen=True)
class ChangeReport:
    """The robot's dynamics changed: the fields of the ``model/change`` message to publish
    (``stamp_ns``, ``since_ns`` on the clock of the robot states, ``error_m``, ``baseline_m``
    [m], ``model_version``, ``source``)."""

    fields: dict


@dataclass(frozen=True, eq=False)
class Judgement:
    """Judge ``candidate`` against ``against`` (the model that drives next); ``verdict``
    set: decided without predictions (guard off, controller inactive)."""

    candidate: LoadedModel
    against: LoadedModel
    verdict: Verdict | None = None


@dataclass(frozen=True, eq=False)
class Check:
    """Check the pushed model that drives (or is about to) against its ``fallback``;
    ``unjudged``: not yet judged on a full window (one-interval check while it is short);
    ``observe``: a model not pushed, whose error is only measured (never reverted)."""

    driving: LoadedModel
    fallback: LoadedModel
    unjudged: bool
    observe: bool = False


@dataclass(frozen=True)
class Evaluation:
    """A guard verdict on a request; ``full_window`` False for the one-interval check;
    ``t_s``: the time of the newest state in the window [s] (None: unknown)."""

    verdict: Verdict
    full_window: bool = True
    t_s: float | None = None


def evaluate(guard: ModelGuard, request: Judgement | Check) -> Evaluation:
    """Run the guard's prediction for a request (any thread, no lock held: it may take
    hundreds of milliseconds). A model whose prediction fails is refused or reverted."""
    if isinstance(request, Judgement):
        if request.verdict is not None:
            return Evaluation(request.verdict)
        try:
            return Evaluation(guard.compare(request.candidate.model, request.against.model))
        except Exception as exc:  # noqa: BLE001 - a model that cannot predict is not taken
            return Evaluation(Verdict("refuse", None, None, 0, 0, f"prediction failed: {exc!r}"))
    window = getattr(guard, "window", None)  # a stand-in guard may have none
    t_s = window.newest_s if window is not None else None
    if request.observe:
        try:
            s = guard.score(request.driving.model)
        except Exception as exc:  # noqa: BLE001 - a model not pushed is never reverted
            return Evaluation(Verdict("wait", None, None, 0, 0, f"prediction failed: {exc!r}"), t_s=t_s)
        return Evaluation(Verdict("keep" if s.error_m is not None else "wait", s.error_m, None, s.rollouts,
                                  s.moving, "observed"), t_s=t_s)
    try:
        verdict = guard.check(request.driving.model, request.fallback.model)
        if verdict.decision == "wait" and request.unjudged:
            return Evaluation(guard.check(request.driving.model, request.fallback.model, early=True), False)
        return Evaluation(verdict, t_s=t_s)
    except Exception as exc:  # noqa: BLE001 - a model that cannot predict does not drive
        return Evaluation(Verdict("revert", None, None, 0, 0, f"prediction failed: {exc!r}"))


class HotSwap:
    """The hot-swap state (see the module docstring).

    Args:
        initial: the model that drives first.
        nominal: the last fallback.
        params: the guard's settings.
        follow_pushes: pushes may take over (``latest``); False: pinned to ``initial``.
        active: the controller drives.
        key: the diagnostics' key prefix for pushed models (``<key>/v<version>``).
        change: the dynamics-change rule (None or disabled: no detection).
        change_key: the key of the ``dynamics_changed`` diagnostic.
    """

    def __init__(self, initial: LoadedModel, nominal: LoadedModel, params: GuardParams, *,
                 follow_pushes: bool, active: bool, key: str = "model/weights",
                 change: ChangeParams | None = None, change_key: str = "model/change") -> None:
        self.params, self.key, self.change_key = params, key, change_key
        self.change = ChangeDetector(change) if change is not None and change.enabled else None
        self.current = initial
        self.nominal = nominal
        self.follow_pushes, self.active = follow_pushes, active
        self.pending: LoadedModel | None = None     # drives from the next tick
        self.candidate: LoadedModel | None = None   # a verified push waiting to be judged
        self.latest: LoadedModel | None = None      # the newest verified push not refused
        self.fallbacks: list[LoadedModel] = []      # models that drove before, oldest first
        self.refused: set[int] = set()              # versions refused or reverted: never again
        self.proven: set[int] = set()               # versions judged on a full window
        self.tracking = TrackingMonitor(params.max_tracking_error_m)
        self._candidate_seen = -1   # window intervals when the candidate was last judged
        self._check_now = False
        self._guard_ticks = 0
        self._checked_at = -1       # window intervals at the last guard pass that ran
        self._jumps_seen = 0

    @property
    def next_model(self) -> LoadedModel:
        """The model that drives from the next tick."""
        return self.pending if self.pending is not None else self.current

    @property
    def phase(self) -> Phase:
        if self.pending is not None and self.pending is not self.current:
            return Phase.PENDING
        if self.candidate is not None:
            return Phase.CANDIDATE
        if self.current.pushed and self.current.version not in self.proven:
            return Phase.PROBATION
        return Phase.STEADY

    # -- pushes ---------------------------------------------------------------------------
    def admit(self, version: int) -> tuple[Diagnostic, ...]:
        """Is a push of ``version`` newer than every version seen? () if so, else the refusal."""
        seen = [x.version for x in (self.latest, self.pending, self.candidate) if x is not None]
        newest = max([-1, *self.refused, *seen])
        if version > newest:
            return _NOTHING
        return (Diagnostic("model_not_newer", f"weights v{version} are not newer than v{newest}", self.key,
                           "warn"),)

    def pushed(self, loaded: LoadedModel, intervals: int) -> Judgement | None:
        """A verified push arrived: it becomes the candidate, to judge now (the request);
        pinned: kept as ``latest``, None. ``intervals``: the live window's interval count."""
        if not self.follow_pushes:
            self.latest = loaded
            log.info("model v%d verified (kept: the controller is pinned to %s)", loaded.version,
                     self.current.name)
            return None
        if self.candidate is not None:
            log.info("candidate v%d replaced by the newer v%d", self.candidate.version, loaded.version)
        self.candidate = loaded
        log.info("model v%d verified", loaded.version)
        return self.judgement(intervals)

    def judgement(self, intervals: int) -> Judgement | None:
        """Judge the candidate now (``intervals``: the live window's interval count)."""
        cand = self.candidate
        if cand is None:
            return None
        self._candidate_seen = intervals
        verdict = None
        if not self.params.enabled:
            verdict = Verdict("accept", None, None, 0, 0, "guard off")
        elif not self.active and self.params.accept_when_inactive:
            verdict = Verdict("accept", None, None, 0, 0, "taken while the controller is inactive")
        return Judgement(cand, self.next_model, verdict)

    def resolve(self, request: Judgement | Check,
                result: Evaluation) -> tuple[Info | Diagnostic | ChangeReport, ...]:
        """Apply the guard's verdict on a request from :meth:`judgement` or :meth:`guard_pass`."""
        if isinstance(request, Judgement):
            return self._judged(request, result.verdict)
        verdict, driving = result.verdict, request.driving
        if verdict.decision == "keep" and result.full_window and not request.observe:
            self.proven.add(driving.version)
        out: tuple = _NOTHING
        if verdict.error_m is not None:
            out = (Info({"guard_error_m": round(verdict.error_m, 5)}),)
        if verdict.decision == "revert" and not request.observe:
            return out + self.revert(driving, verdict.detail)
        if (self.change is not None and result.full_window and verdict.error_m is not None
                and result.t_s is not None and driving is self.current and self.pending in (None, driving)):
            event = self.change.update(result.t_s, verdict.error_m)
            if isinstance(event, ChangeEvent):
                out = out + self._changed(event, driving)
        return out

    def _changed(self, event: ChangeEvent, driving: LoadedModel) -> tuple[Info | Diagnostic | ChangeReport, ...]:
        since_ns = max(0, int(round(event.since_s * 1e9)))
        log.warning("dynamics changed under model %s: %s", driving.name, event.describe())
        return (Info({"dynamics_changes": self.change.changes if self.change else 0,
                      "dynamics_change_since_ns": since_ns}),
                Diagnostic("dynamics_changed", f"model {driving.name}: {event.describe()}", self.change_key, "warn"),
                ChangeReport({"stamp_ns": max(0, int(round(event.t_s * 1e9))), "since_ns": since_ns,
                              "error_m": event.error_m, "baseline_m": event.baseline_m,
                              "model_version": driving.name, "source": event.source}))

    def _judged(self, req: Judgement, verdict: Verdict) -> tuple[Info | Diagnostic, ...]:
        cand = req.candidate
        if self.candidate is not cand or (verdict.decision != "accept" and self.next_model is not req.against):
            return _NOTHING  # superseded, or the model it was compared with is gone: judge again
        if verdict.decision == "wait":
            return (Info({"model_candidate": f"v{cand.version}"}),)
        self.candidate = None
        if verdict.decision == "accept":
            displaced = self.pending
            if displaced is not None and displaced is not self.current and displaced.version not in self.refused:
                self._add_fallback(displaced)  # e.g. a revert's fallback: still one to return to
            self.latest = self.pending = cand
            if verdict.error_m is not None:
                self.proven.add(cand.version)
            log.info("model v%d taken at the next tick: %s", cand.version, verdict.detail)
            return (Info({"model_candidate": "", "model_accepted": f"v{cand.version}"}),)
        self.refused.add(cand.version)
        return (Info({"model_candidate": "", "model_refused": f"v{cand.version}"}),
                Diagnostic("model_refused", f"weights v{cand.version} not taken, {req.against.name} kept: "
                           f"{verdict.detail}", f"{self.key}/v{cand.version}"))

    # -- operator ---------------------------------------------------------------------------
    def select(self, chosen: LoadedModel | None) -> None:
        """Drive ``chosen`` from the next tick, pinned; None: follow pushes (``latest``)."""
        self.follow_pushes = chosen is None
        if chosen is None:
            chosen = self.latest or self.nominal
        elif self.candidate is not None:  # pinned: a waiting push is kept, not judged
            self.latest, self.candidate = self.candidate, None
        self.pending = chosen

    def set_active(self, active: bool, intervals: int) -> Judgement | None:
        """The controller starts or stops driving: the tracking bound restarts; stopped, a
        waiting candidate is judged at once (the request)."""
        self.active = active
        self.tracking.reset()
        return None if active else self.judgement(intervals)

    def reference_changed(self) -> None:
        """A new reference: the tracking bound restarts, and the dynamics-change baseline (the
        error depends on the motion asked for)."""
        self.tracking.reset()
        if self.change is not None:
            self.change.rearm()

    # -- the control step -----------------------------------------------------------------
    def take_pending(self) -> LoadedModel | None:
        """Between two ticks: the model that now drives, if it changed (else None)."""
        pending, self.pending = self.pending, None
        if pending is None or pending is self.current:
            return None
        if self.current.version not in self.refused:
            self._add_fallback(self.current, pending)
        self.tracking.reset()
        self._check_now = True
        self.current = pending
        if self.change is not None:
            self.change.rearm()  # the error is the new model's: a new baseline
        log.info("now using model %s", pending.name)
        return pending

    def tracked(self, position_error_m: float, jumps: int) -> tuple[Info | Diagnostic, ...]:
        """A command went out with this position error [m]; ``jumps``: the live window's
        jump count (a jump of the pose restarts the tracking bound)."""
        if jumps != self._jumps_seen:
            self._jumps_seen = jumps
            self.tracking.reset()
        current = self.current
        if not (self.params.enabled and current.pushed and self.tracking.exceeded(position_error_m)):
            return _NOTHING
        return self.revert(current, f"position error {position_error_m:.3f} m grew more than "
                           f"{self.params.max_tracking_error_m:.3f} m above its best {self.tracking.best:.3f} m "
                           f"since it took over")

    def guard_pass(self, intervals: int, force: bool = False) -> Judgement | Check | None:
        """After a tick (``force``: at activation, active or not): what to evaluate, if anything."""
        self._guard_ticks += 1
        if not self.params.enabled:
            return None
        waiting = self.candidate is not None and self._candidate_seen != intervals
        driving = self.next_model
        unjudged = driving.pushed and driving.version not in self.proven
        now = force or self._check_now
        if not (now or unjudged or self._guard_ticks >= self.params.check_every_ticks):
            return None
        if not now and intervals == self._checked_at:
            return None  # nothing new to judge on (the robot stands still)
        self._guard_ticks, self._check_now, self._checked_at = 0, False, intervals
        if waiting:
            return self.judgement(intervals)
        if not (self.active or force):
            return None
        if not driving.pushed or driving.version in self.refused:
            # only watched for a change of the dynamics, while it drives
            return Check(driving, driving, False, observe=True) if self.change is not None and self.active else None
        return Check(driving, self.fallback_for(driving), unjudged)

    # -- reverting ------------------------------------------------------------------------
    def fallback_for(self, bad: LoadedModel) -> LoadedModel:
        """What replaces ``bad``: the model in use if ``bad`` has not taken over yet, else
        the newest earlier model not refused, else the nominal one."""
        earlier = list(reversed(self.fallbacks))
        if self.pending is bad:
            earlier.insert(0, self.current)
        for prev in earlier:
            if prev is not bad and prev.version not in self.refused:
                return prev
        return self.nominal

    def revert(self, bad: LoadedModel, reason: str) -> tuple[Info | Diagnostic, ...]:
        """Stop using ``bad`` (driving, or taken to drive from the next tick) for good."""
        if not bad.pushed or bad.version in self.refused:
            return _NOTHING
        fallback = self.fallback_for(bad)
        if self.pending is bad:
            self.pending = None if fallback is self.current else fallback
        elif self.current is bad:
            self.pending = fallback
        else:
            return _NOTHING  # no longer driving
        self.refused.add(bad.version)
        self.fallbacks = [f for f in self.fallbacks if f is not fallback]
        if self.latest is bad:
            self.latest = fallback if fallback.pushed else None
        return (Info({"reverted_from": bad.name, "model_refused": bad.name}),
                Diagnostic("model_reverted", f"model {bad.name} reverted to {fallback.name}: {reason}",
                           f"{self.key}/v{bad.version}"))

    def _add_fallback(self, model: LoadedModel, *besides: LoadedModel) -> None:
        kept = [f for f in self.fallbacks if f is not model and all(f is not b for b in besides)]
        self.fallbacks = (kept + [model])[-FALLBACK_DEPTH:]
