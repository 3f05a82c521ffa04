"""Detecting that the robot's dynamics changed (a payload, a worn tyre) from an error stream.

:class:`ChangeDetector` is fed (t [s], e [m]) samples: the driving model's live prediction
error as :class:`dlfo.control.guard.ModelGuard` computes it at each guard pass (or any
other error that a change of the dynamics raises, e.g. the tracking error). The rule
(:class:`dlfo.control.params.ChangeParams`):

- baseline b: the median of the samples of the first ``baseline_s`` seconds after the
  (re)arm (at least :data:`MIN_BASELINE_SAMPLES` of them); it stays fixed until the next
  (re)arm;
- level l(t): the median of the samples of the last ``window_s`` seconds;
- a change: l > max(``rise_factor`` x b, ``min_error_m``) at every sample for at least
  ``hold_s`` seconds. It began (``since_s``) at the oldest sample above that bound in the
  window when l first rose above it.

A disturbance shorter than ``hold_s`` (a bump, a collision) is no change. Samples further
apart than ``max_gap_s`` (the robot stood still) restart the level and a rise under way,
not the baseline. After a change the detector re-arms by itself: the new level becomes the
next baseline. The caller re-arms it (:meth:`ChangeDetector.rearm`) when another model
takes over, since the error is that of the model which drives.

Pure: no bus, no thread, no clock (time is passed in, in seconds); never raises on a
sample. Not thread safe.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from statistics import median
from typing import Literal

from dlfo.control.params import ChangeParams

#: The baseline needs at least this many samples, however long ``baseline_s`` lasted.
MIN_BASELINE_SAMPLES = 3

Source = Literal["prediction", "tracking"]


@dataclass(frozen=True)
class ChangeEvent:
    """A sustained rise of the error: detected at ``t_s``, begun at ``since_s`` [s]; the level
    ``error_m`` and the baseline ``baseline_m`` [m] it rose from."""

    t_s: float
    since_s: float
    error_m: float
    baseline_m: float
    source: Source = "prediction"

    def describe(self) -> str:
        return (f"{self.source} error {self.error_m:.4f} m, {self.error_m / max(self.baseline_m, 1e-12):.1f}x "
                f"its baseline {self.baseline_m:.4f} m, since t = {self.since_s:.2f} s "
                f"({self.t_s - self.since_s:.1f} s before t = {self.t_s:.2f} s)")


@dataclass(frozen=True)
class Ignored:
    """A sample that was not used, and why."""

    reason: str


class ChangeDetector:
    """The rule of the module docstring on one error stream.

    Args:
        params: the rule's settings.
        source: what the errors are (carried by the events).
    """

    def __init__(self, params: ChangeParams | None = None, source: Source = "prediction") -> None:
        self.params = params or ChangeParams()
        self.source: Source = source
        #: Samples ignored, by reason.
        self.ignored: dict[str, int] = {}
        #: Changes detected since the start.
        self.changes = 0
        self.last_event: ChangeEvent | None = None
        self._last_t: float | None = None
        self.rearm()

    # -- state --------------------------------------------------------------------------
    def rearm(self, t_s: float | None = None) -> None:
        """Take a new baseline from the samples from ``t_s`` on (None: from the next one)."""
        self.armed_s = t_s if t_s is not None and math.isfinite(t_s) else None
        self.baseline_m: float | None = None
        self._baseline: list[float] = []
        self._window: deque[tuple[float, float]] = deque()
        self._rise: tuple[float, float] | None = None   # (when l rose above the bound, since_s)

    @property
    def phase(self) -> str:
        """``baseline`` (collecting it), ``watching`` or ``rising`` (a rise under way)."""
        if self.baseline_m is None:
            return "baseline"
        return "watching" if self._rise is None else "rising"

    @property
    def bound_m(self) -> float | None:
        """The level above which the error has risen [m] (None: no baseline yet)."""
        if self.baseline_m is None:
            return None
        return max(self.params.rise_factor * self.baseline_m, self.params.min_error_m)

    def _ignore(self, reason: str) -> Ignored:
        self.ignored[reason] = self.ignored.get(reason, 0) + 1
        return Ignored(reason)

    # -- samples ------------------------------------------------------------------------
    def update(self, t_s: float, error_m: float | None) -> ChangeEvent | Ignored | None:
        """One sample: the error [m] at time t [s]. A :class:`ChangeEvent` when a change is
        detected, :class:`Ignored` for a sample not used, else None."""
        try:
            t, e = float(t_s), float(error_m)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            return self._ignore("not a number")
        if not math.isfinite(t):
            return self._ignore("non-finite time")
        if not math.isfinite(e) or e < 0.0:
            return self._ignore("non-finite or negative error")
        if self._last_t is not None and t <= self._last_t:
            return self._ignore("time not after the previous sample")
        if self.armed_s is not None and t < self.armed_s:
            return self._ignore("from before the re-arm")
        p = self.params
        if self._last_t is not None and t - self._last_t > p.max_gap_s:
            self._window.clear()
            self._rise = None
        self._last_t = t
        if self.armed_s is None:
            self.armed_s = t
        if self.baseline_m is None:
            self._baseline.append(e)
            if t - self.armed_s >= p.baseline_s and len(self._baseline) >= MIN_BASELINE_SAMPLES:
                self.baseline_m = median(self._baseline)
            return None
        window = self._window
        window.append((t, e))
        while window[0][0] <= t - p.window_s:
            window.popleft()
        level = median(x for _, x in window)
        bound = self.bound_m
        assert bound is not None
        if level <= bound:
            self._rise = None
            return None
        if self._rise is None:
            self._rise = (t, min(ts for ts, x in window if x > bound))
        began, since = self._rise
        if t - began < p.hold_s:
            return None
        event = ChangeEvent(t, since, level, self.baseline_m, self.source)
        self.changes += 1
        self.last_event = event
        self.rearm(t)
        self._last_t = t
        return event
