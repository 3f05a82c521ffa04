"""Guarding a model hot-swap with the live stream of states and commands.

A controller keeps the (state, applied command) pairs of its own recent driving in a
:class:`LiveWindow` and scores a model by how well it predicts them: from recorded states,
short open-loop rollouts under the recorded commands (:func:`dlfo.control.predict.
predict_planar` by default), compared with the states that followed. The score of a
model on a window (:meth:`ModelGuard.score`) is

    e = sqrt(mean over rollouts b and steps j of (|xy_bj - xy*_bj| + L |yaw_bj - yaw*_bj|)^2)

in metres: predicted (xy, yaw) against recorded (xy*, yaw*) at each of the H steps of a
``horizon_s`` rollout, L = ``yaw_weight_m`` metres per radian.

Two decisions are made from it (:class:`ModelGuard`):

- a candidate takes over only if e_candidate <= (1 + ``tolerance``) e_current +
  ``floor_m``; until the window holds ``min_rollouts`` rollouts and ``min_moving_samples``
  moving samples it waits;
- a model that drives is reverted when e_driving > ``max_prediction_error_m`` and it also
  predicts the same window worse than the model it would fall back to (so that a window
  no model predicts, e.g. a collision, does not swap models for nothing), or when the
  controller's position error has grown more than ``max_tracking_error_m`` above its
  smallest value since the model took over (:class:`TrackingMonitor`).

Window contents: a state closes the previous sample with the command sent since it (or,
for one interval, the command the robot still holds); a gap in time, time running
backwards, or a jump of the pose that the twists do not explain (a reset) breaks the
chain: no rollout spans it. Samples at rest following a sample at rest are not kept, so
the window holds the last ``window_s`` seconds of driving however long the robot has been
standing since: a model pushed while the robot waits at its goal is judged on the motion
before.

State conventions as in :mod:`dlfo.physics.terms`: p world [m], R body to world, zeta
body twist (v [m/s], w [rad/s]); commands in the model's input units.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np

from dlfo.control.params import GuardParams as GuardParams
from dlfo.control.predict import DEFAULT_SUBSTEPS, PLANAR_SUBSTEPS, predict, predict_planar
from dlfo.physics.terms import HamiltonianModelLike

#: A chain breaks where the position moves this much more than the twists explain [m] ...
JUMP_TOLERANCE_M = 0.05
#: ... or the heading this much more [rad] ...
JUMP_TOLERANCE_RAD = 0.1
#: ... or the interval exceeds this many control periods.
MAX_GAP_PERIODS = 2.5


@dataclass(frozen=True)
class WindowData:
    """A copy of the window: n samples in order, chains broken where ``u`` is NaN.

    t (n,) [s]; p (n, 3); R (n, 3, 3); zeta (n, 6); u (n, m): the command held from
    sample i to i + 1 (NaN: unknown, or no valid interval to the next sample).
    """

    t: np.ndarray
    p: np.ndarray
    R: np.ndarray
    zeta: np.ndarray
    u: np.ndarray

    def __len__(self) -> int:
        return int(self.t.shape[0])


class LiveWindow:
    """Ring buffer of the controller's own (state, applied command) pairs; thread safe.

    Args:
        capacity: samples kept (window length / control period).
        period_s: the control period [s] (for the gap check).
        n_inputs: command length.
        moving_speed_mps, moving_yaw_rate_rad_s: a sample at rest is below both.
    """

    def __init__(self, capacity: int, period_s: float, n_inputs: int = 2,
                 moving_speed_mps: float = 0.05, moving_yaw_rate_rad_s: float = 0.1) -> None:
        self.capacity, self.period_s, self.n_inputs = int(capacity), float(period_s), int(n_inputs)
        self.moving_speed, self.moving_rate = moving_speed_mps, moving_yaw_rate_rad_s
        n = self.capacity
        self._t = np.zeros(n)
        self._p = np.zeros((n, 3))
        self._R = np.zeros((n, 3, 3))
        self._z = np.zeros((n, 6))
        self._u = np.full((n, self.n_inputs), np.nan)
        self._n = 0          # samples stored so far (index of the next one: _n % capacity)
        self._cmd: np.ndarray | None = None     # command sent since the newest state
        self._held: np.ndarray | None = None    # command that closed the previous interval
        self._newest_at_rest = False
        self._tentative: tuple | None = None    # newest of a run of states at rest
        self._last: tuple | None = None         # the newest state received
        self._lock = threading.Lock()
        #: Incremented whenever a usable interval is added (new data to judge on) ...
        self.intervals = 0
        #: ... and whenever the state jumps (a reset, a gap in time): a new start.
        self.jumps = 0

    def __len__(self) -> int:
        return min(self._n, self.capacity)

    def _moving(self, zeta: np.ndarray) -> bool:
        return abs(zeta[0]) > self.moving_speed or abs(zeta[5]) > self.moving_rate

    def add_state(self, t: float, p: np.ndarray, R: np.ndarray, zeta: np.ndarray) -> None:
        """A new state arrived (t [s], p (3,), R (3, 3), zeta (6,))."""
        sample = (float(t), np.asarray(p, float), np.asarray(R, float), np.asarray(zeta, float))
        moving = self._moving(sample[3])
        with self._lock:
            last = self._last
            continuous = last is not None and _continuous(last, sample, self.period_s)
            self.jumps += int(last is not None and not continuous)
            self._last = sample
            if last is not None and not moving and self._newest_at_rest:
                # at rest after rest: held aside (only the newest), stored only if motion
                # follows it, so a long stop does not push the driving out of the window
                if self._tentative is None:
                    self._u[(self._n - 1) % self.capacity] = np.nan  # its successor is not kept
                self._tentative = sample
                self._cmd, self._held = None, None
                return
            if self._tentative is not None:
                self._append(*self._tentative)
                self._tentative = None
            if self._n:
                u = self._cmd if self._cmd is not None else self._held
                ok = u is not None and continuous
                self._u[(self._n - 1) % self.capacity] = u if ok else np.nan
                self._held = u if (ok and self._cmd is not None) else None
                self.intervals += int(ok)
            self._append(*sample)
            self._cmd = None
            self._newest_at_rest = not moving

    def _append(self, t: float, p: np.ndarray, R: np.ndarray, zeta: np.ndarray) -> None:
        j = self._n % self.capacity
        self._t[j], self._p[j], self._R[j], self._z[j] = t, p, R, zeta
        self._u[j] = np.nan
        self._n += 1

    @property
    def newest_s(self) -> float | None:
        """The time of the newest state received [s] (None: none yet)."""
        last = self._last
        return None if last is None else last[0]

    def note_command(self, u: np.ndarray) -> None:
        """The controller sent ``u`` (m,) for the newest state."""
        with self._lock:
            self._cmd = np.array(u, dtype=np.float64)

    def note_silence(self) -> None:
        """The controller stopped commanding: nothing is known about the next interval."""
        with self._lock:
            self._cmd, self._held = None, None

    def snapshot(self) -> WindowData:
        """A copy of the stored samples, oldest first."""
        with self._lock:
            n = len(self)
            idx = (np.arange(self._n - n, self._n)) % self.capacity
            return WindowData(self._t[idx].copy(), self._p[idx].copy(), self._R[idx].copy(),
                              self._z[idx].copy(), self._u[idx].copy())


def _continuous(a: tuple, b: tuple, period_s: float) -> bool:
    """Is state b = (t, p, R, zeta) one control interval after a, with no jump between?"""
    (t0, p0, R0, z0), (t1, p1, R1, z1) = a, b
    dt = t1 - t0
    if not 0.0 < dt <= MAX_GAP_PERIODS * period_s:
        return False
    # scalars: a few microseconds, where numpy on 3-vectors costs tens
    (a00, a01, a02), (a10, a11, a12) = R0[0].tolist(), R0[1].tolist()
    (b00, b01, b02), (b10, b11, b12) = R1[0].tolist(), R1[1].tolist()
    va, vb = z0.tolist(), z1.tolist()
    dx = float(p1[0] - p0[0]) - 0.5 * dt * (a00 * va[0] + a01 * va[1] + a02 * va[2]
                                           + b00 * vb[0] + b01 * vb[1] + b02 * vb[2])
    dy = float(p1[1] - p0[1]) - 0.5 * dt * (a10 * va[0] + a11 * va[1] + a12 * va[2]
                                           + b10 * vb[0] + b11 * vb[1] + b12 * vb[2])
    if math.hypot(dx, dy) > JUMP_TOLERANCE_M:
        return False
    dyaw = math.atan2(b10, b00) - math.atan2(a10, a00)
    dyaw = (dyaw + math.pi) % (2.0 * math.pi) - math.pi
    return abs(dyaw - 0.5 * (va[5] + vb[5]) * dt) <= JUMP_TOLERANCE_RAD


@dataclass(frozen=True)
class Score:
    """A model's prediction error on a window (``error_m`` None: not enough data)."""

    error_m: float | None
    rollouts: int
    moving: int


@dataclass(frozen=True)
class Verdict:
    """A guard decision.

    ``decision``: ``accept``, ``refuse`` or ``wait`` (candidates); ``keep``, ``revert`` or
    ``wait`` (a driving model). Errors [m] of the judged model and of the one it is
    compared with (None where not computed).
    """

    decision: str
    error_m: float | None
    other_error_m: float | None
    rollouts: int
    moving: int
    detail: str


class TrackingMonitor:
    """Growth of the position error above its smallest value since the last reset."""

    def __init__(self, bound_m: float) -> None:
        self.bound_m = float(bound_m)
        self.best: float | None = None

    def reset(self) -> None:
        self.best = None

    def exceeded(self, error_m: float) -> bool:
        """Record an error [m]; True once it is more than ``bound_m`` above the best."""
        if not math.isfinite(error_m):
            return False
        if self.best is None or error_m < self.best:
            self.best = error_m
        return error_m - self.best > self.bound_m


class ModelGuard:
    """Scores models on a :class:`LiveWindow` and makes the takeover and revert decisions.

    Args:
        params: the guard's settings.
        period_s: the control period [s].
        n_inputs: command length.
    """

    def __init__(self, params: GuardParams, period_s: float, n_inputs: int = 2) -> None:
        self.params = params
        self.period_s = float(period_s)
        self.horizon = max(1, int(round(params.horizon_s / period_s)))
        capacity = max(self.horizon + 2, int(math.ceil(params.window_s / period_s)) + 1)
        self.window = LiveWindow(capacity, period_s, n_inputs, params.moving_speed_mps,
                                 params.moving_yaw_rate_rad_s)
        default = PLANAR_SUBSTEPS if params.dynamics == "planar" else DEFAULT_SUBSTEPS
        self.substeps = params.substeps or default
        self._predict = predict_planar if params.dynamics == "planar" else predict

    # -- data ---------------------------------------------------------------------------
    def rollout_starts(self, data: WindowData, horizon: int | None = None,
                       stride: int | None = None) -> np.ndarray:
        """Indices where ``horizon`` (default: the configured one) known commands begin,
        every ``stride``-th counted back from the newest."""
        H = horizon or self.horizon
        n = len(data)
        if n < H + 1:
            return np.zeros(0, dtype=int)
        bad = np.isnan(data.u).any(axis=1).astype(int)                        # (n,)
        csum = np.concatenate(([0], np.cumsum(bad)))
        starts = np.arange(0, n - H)
        starts = starts[csum[starts + H] - csum[starts] == 0]
        if starts.size == 0:
            return starts
        # align the stride to the newest start so the latest data is always used
        return starts[(starts[-1] - starts) % (stride or self.params.stride) == 0]

    def _moving(self, data: WindowData, starts: np.ndarray, horizon: int) -> int:
        """Samples in motion among those the rollouts from ``starts`` cover."""
        if starts.size == 0:
            return 0
        mark = np.zeros(len(data) + 1, dtype=int)
        np.add.at(mark, starts, 1)
        np.add.at(mark, starts + horizon + 1, -1)
        covered = np.cumsum(mark[:-1]) > 0
        z = data.zeta[covered]
        return int(np.sum((np.abs(z[:, 0]) > self.params.moving_speed_mps)
                          | (np.abs(z[:, 5]) > self.params.moving_yaw_rate_rad_s)))

    # -- scores ---------------------------------------------------------------------------
    def score(self, model: HamiltonianModelLike, data: WindowData | None = None) -> Score:
        """The model's prediction error on the window (see the module docstring)."""
        data = data if data is not None else self.window.snapshot()
        starts = self.rollout_starts(data)
        moving = self._moving(data, starts, self.horizon)
        if starts.size < self.params.min_rollouts or moving < self.params.min_moving_samples:
            return Score(None, int(starts.size), moving)
        return Score(self.error(model, data, starts), int(starts.size), moving)

    def error(self, model: HamiltonianModelLike, data: WindowData, starts: np.ndarray,
              horizon: int | None = None) -> float:
        """RMS of the combined position + heading error [m] of rollouts from ``starts``."""
        H = horizon or self.horizon
        idx = starts[:, None] + np.arange(H + 1)                               # (B, H + 1)
        u = data.u[idx[:, :H]]                                                 # (B, H, m)
        dt = np.diff(data.t[idx], axis=1)                                      # (B, H)
        pred = self._predict(model, data.p[starts], data.R[starts], data.zeta[starts], u, dt,
                             substeps=self.substeps)
        rec_R = data.R[idx[:, 1:]]
        dxy = np.linalg.norm(pred.p[:, 1:, :2] - data.p[idx[:, 1:], :2], axis=-1)
        dyaw = pred.yaw[:, 1:] - np.arctan2(rec_R[..., 1, 0], rec_R[..., 0, 0])
        dyaw = np.abs((dyaw + np.pi) % (2.0 * np.pi) - np.pi)
        e = dxy + self.params.yaw_weight_m * dyaw
        err = float(np.sqrt(np.mean(e * e)))
        return err if math.isfinite(err) else math.inf

    # -- decisions ----------------------------------------------------------------------
    def compare(self, candidate: HamiltonianModelLike, current: HamiltonianModelLike) -> Verdict:
        """May ``candidate`` replace ``current``? ``accept``, ``refuse`` or ``wait``."""
        data = self.window.snapshot()
        starts = self.rollout_starts(data)
        moving = self._moving(data, starts, self.horizon)
        if starts.size < self.params.min_rollouts or moving < self.params.min_moving_samples:
            return Verdict("wait", None, None, int(starts.size), moving,
                           f"{starts.size} rollouts and {moving} moving samples in the window; "
                           f"waiting for {self.params.min_rollouts} and "
                           f"{self.params.min_moving_samples}")
        err = self.error(candidate, data, starts)
        cur = self.error(current, data, starts)
        bound = (1.0 + self.params.tolerance) * cur + self.params.floor_m
        ok = err <= bound
        detail = (f"live prediction error {err:.4f} m vs {cur:.4f} m of the model in use "
                  f"({'within' if ok else 'above'} the bound {bound:.4f} m; {starts.size} rollouts "
                  f"of {self.horizon * self.period_s:.2f} s)")
        return Verdict("accept" if ok else "refuse", err, cur, int(starts.size), moving, detail)

    def check(self, driving: HamiltonianModelLike, fallback: HamiltonianModelLike,
              early: bool = False) -> Verdict:
        """Should the driving model be reverted to ``fallback``? ``keep``, ``revert``, ``wait``.

        ``early``: for a model that drives without having been judged (taken while the
        controller was inactive) while the window is too short for the full check:
        one-interval predictions from every known interval (at least two), the bounds
        scaled by (1 / H)^2 as a position error grows with the square of the horizon under
        a wrong acceleration. A sign-inverted input gain shows at the second interval.
        """
        data = self.window.snapshot()
        H = 1 if early else self.horizon
        starts = self.rollout_starts(data, H, 1 if early else None)
        moving = self._moving(data, starts, H)
        need_r, need_m = ((2, 1) if early
                          else (self.params.min_rollouts, self.params.min_moving_samples))
        if starts.size < need_r or moving < need_m:
            return Verdict("wait", None, None, int(starts.size), moving, "not enough live data")
        scale = (H / self.horizon) ** 2
        limit, floor = self.params.max_prediction_error_m * scale, self.params.floor_m * scale
        err = self.error(driving, data, starts, H)
        what = f"{starts.size} rollouts of {H * self.period_s:.2f} s"
        if err <= limit:
            return Verdict("keep", err, None, int(starts.size), moving,
                           f"live prediction error {err:.4f} m <= {limit:.4f} m ({what})")
        fb = self.error(fallback, data, starts, H)
        worse = err > (1.0 + self.params.tolerance) * fb + floor
        detail = (f"live prediction error {err:.4f} m above {limit:.4f} m; the fallback "
                  f"predicts {fb:.4f} m ({what})")
        return Verdict("revert" if worse else "keep", err, fb, int(starts.size), moving, detail)
