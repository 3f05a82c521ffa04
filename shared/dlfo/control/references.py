"""References for the controller: pose goals and time-parameterised planar trajectories.

Each reference gives at time t [s] a :class:`ReferenceSample`: the reference pose (p*, R*)
in the world frame, its body twist zeta* = (v*, omega*) expressed in the reference body
frame (so that dp*/dt = R* v* and dR*/dt = R* hat(omega*)), and the time derivative of that
body twist (dv*/dt, domega*/dt), which the feedforward of the desired-momentum rate needs.

For a planar curve p(t) = (x, y) driven forward, heading psi = atan2(ydot, xdot), and with
s = |pdot|:
    v* = (s, 0, 0),  omega* = (0, 0, k),  k = (xdot yddot - ydot xddot) / s^2
    dv*/dt = ((xdot xddot + ydot yddot) / s, 0, 0)
    domega*/dt = (xdot y''' - ydot x''') / s^2 - 2 k (xdot xddot + ydot yddot) / s^2
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Protocol, runtime_checkable

import numpy as np

from dlfo.control.errors import ControlInputError
from dlfo.geometry import rot_z

#: Below this speed [m/s] a curve's heading and curvature are undefined.
MIN_CURVE_SPEED_MPS = 1e-9

ReferenceKind = Literal["pose", "trajectory"]


@dataclass(frozen=True)
class ReferenceSample:
    """Reference state at one time. Frames: p world [m]; R body->world; twists body frame.

    Attributes:
        p: (3,) reference position [m].
        R: (3, 3) reference attitude.
        yaw: reference heading [rad].
        v: (3,) reference body linear velocity [m/s].
        omega: (3,) reference body angular velocity [rad/s].
        dv: (3,) time derivative of v [m/s^2].
        domega: (3,) time derivative of omega [rad/s^2].
    """

    p: np.ndarray
    R: np.ndarray
    yaw: float
    v: np.ndarray
    omega: np.ndarray
    dv: np.ndarray
    domega: np.ndarray


@runtime_checkable
class Reference(Protocol):
    """Anything that yields a reference sample at a time. ``kind`` selects the potential."""

    kind: ReferenceKind

    def sample(self, t: float) -> ReferenceSample:
        """The reference at time t [s]."""
        ...


_Z3 = np.zeros(3)


class PoseGoal:
    """A fixed planar pose to stabilise to (zero reference twist). kind = "pose"."""

    kind: ReferenceKind = "pose"

    def __init__(self, x: float = 0.0, y: float = 0.0, yaw: float = 0.0, z: float = 0.0):
        vals = (x, y, yaw, z)
        if not all(math.isfinite(float(v)) for v in vals):
            raise ControlInputError(f"pose goal must be finite, got {vals}")
        arrays = [np.array([x, y, z], dtype=float), rot_z(float(yaw))] + [_Z3.copy() for _ in range(4)]
        for a in arrays:
            a.setflags(write=False)  # one sample for every t: nobody may change it
        p, R, v, omega, dv, domega = arrays
        self._sample = ReferenceSample(p=p, R=R, yaw=float(yaw), v=v, omega=omega, dv=dv, domega=domega)

    def sample(self, t: float) -> ReferenceSample:
        """The goal pose with zero twist (the same read-only sample at every t)."""
        return self._sample


def _curve_sample(pos: tuple[float, float], d1: tuple[float, float], d2: tuple[float, float],
                  d3: tuple[float, float]) -> ReferenceSample:
    """Reference sample of a forward-driven planar curve from (x, y) and its first three
    derivatives, each a pair of floats [m, m/s, m/s^2, m/s^3]."""
    xd, yd = d1
    s2 = xd * xd + yd * yd
    s = math.sqrt(s2)
    if s < MIN_CURVE_SPEED_MPS:
        raise ControlInputError("curve speed is zero: heading undefined")
    cross12 = xd * d2[1] - yd * d2[0]
    dot12 = xd * d2[0] + yd * d2[1]
    k = cross12 / s2
    dk = (xd * d3[1] - yd * d3[0]) / s2 - 2.0 * k * dot12 / s2
    yaw = math.atan2(yd, xd)
    c, sn = math.cos(yaw), math.sin(yaw)
    return ReferenceSample(
        p=np.array([pos[0], pos[1], 0.0]), R=np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]]),
        yaw=yaw, v=np.array([s, 0.0, 0.0]), omega=np.array([0.0, 0.0, k]),
        dv=np.array([dot12 / s, 0.0, 0.0]), domega=np.array([0.0, 0.0, dk]),
    )


class CircleReference:
    """Counter-clockwise circle p(t) = c + r (cos a, sin a), a = a0 + 2 pi t / T.

    Defaults: radius 2 m, period 20 s (0.63 m/s), centre (0, 0), starting at a0 = -pi/2
    i.e. at (0, -2) heading +x.
    """

    kind: ReferenceKind = "trajectory"

    def __init__(self, radius_m: float = 2.0, period_s: float = 20.0,
                 center: tuple[float, float] = (0.0, 0.0), phase_rad: float = -math.pi / 2):
        if radius_m <= 0.0 or period_s <= 0.0:
            raise ControlInputError("circle radius and period must be positive")
        self.radius_m, self.period_s = float(radius_m), float(period_s)
        self.center = np.asarray(center, dtype=float)
        self._center = (float(self.center[0]), float(self.center[1]))
        self.phase_rad = float(phase_rad)

    def sample(self, t: float) -> ReferenceSample:
        w = 2.0 * math.pi / self.period_s
        a = self.phase_rad + w * t
        c, s, r = math.cos(a), math.sin(a), self.radius_m
        cx, cy = self._center
        r1, r2, r3 = r * w, r * w**2, r * w**3
        return _curve_sample((cx + r * c, cy + r * s), (r1 * -s, r1 * c), (r2 * -c, r2 * -s),
                             (r3 * s, r3 * -c))


class LemniscateReference:
    """Lemniscate of Gerono: x = a sin s, y = a sin s cos s, s = 2 pi t / T.

    Defaults: a = 2 m, period 30 s (at most 0.59 m/s). Starts at the origin heading +45 deg;
    the speed a s' sqrt(cos^2 s + cos^2 2s) never vanishes.
    """

    kind: ReferenceKind = "trajectory"

    def __init__(self, a_m: float = 2.0, period_s: float = 30.0,
                 center: tuple[float, float] = (0.0, 0.0)):
        if a_m <= 0.0 or period_s <= 0.0:
            raise ControlInputError("lemniscate size and period must be positive")
        self.a_m, self.period_s = float(a_m), float(period_s)
        self.center = np.asarray(center, dtype=float)
        self._center = (float(self.center[0]), float(self.center[1]))

    def sample(self, t: float) -> ReferenceSample:
        w = 2.0 * math.pi / self.period_s
        s = w * t
        a, hs = self.a_m, 0.5 * self.a_m  # y = (a/2) sin 2s
        sn, cs, s2, c2 = math.sin(s), math.cos(s), math.sin(2 * s), math.cos(2 * s)
        cx, cy = self._center
        return _curve_sample((cx + a * sn, cy + hs * s2), (a * w * cs, 2 * hs * w * c2),
                             (-a * w**2 * sn, -4 * hs * w**2 * s2),
                             (-a * w**3 * cs, -8 * hs * w**3 * c2))


class WaypointTrajectory:
    """Trajectory through sampled waypoints (t, x, y, yaw), interpolated by cubic splines.

    x(t), y(t) and the unwrapped yaw(t) are each a C2 cubic spline (scipy CubicSpline,
    "not-a-knot" ends). The body twist is then v* = R*(yaw)^T pdot (it has a lateral part
    if the sampled yaw is not the direction of travel) and omega* = yawdot; its body-frame
    derivative is dv*/dt = R*^T pddot - omega* x v*. Outside [t_0, t_N] the reference holds
    the end pose with zero twist.

    Args:
        t: (N,) strictly increasing times [s], N >= 2.
        x, y: (N,) positions [m].
        yaw: (N,) headings [rad] (unwrapped internally).
    """

    kind: ReferenceKind = "trajectory"

    def __init__(self, t: np.ndarray, x: np.ndarray, y: np.ndarray, yaw: np.ndarray):
        from scipy.interpolate import CubicSpline

        arrs = [np.asarray(a, dtype=float) for a in (t, x, y, yaw)]
        n = arrs[0].shape
        if len(n) != 1 or n[0] < 2 or any(a.shape != n for a in arrs):
            raise ControlInputError("t, x, y, yaw must be 1-D arrays of equal length >= 2")
        if not all(np.all(np.isfinite(a)) for a in arrs):
            raise ControlInputError("waypoints must be finite")
        if np.any(np.diff(arrs[0]) <= 0.0):
            raise ControlInputError("waypoint times must be strictly increasing")
        self.t0, self.t1 = float(arrs[0][0]), float(arrs[0][-1])
        bc = "not-a-knot" if n[0] >= 4 else "natural"
        self._sx, self._sy, self._syaw = (
            CubicSpline(arrs[0], a, bc_type=bc) for a in (arrs[1], arrs[2], np.unwrap(arrs[3]))
        )

    def sample(self, t: float) -> ReferenceSample:
        moving = self.t0 <= t <= self.t1
        tc = min(max(t, self.t0), self.t1)
        x, y, yaw = float(self._sx(tc)), float(self._sy(tc)), float(self._syaw(tc))
        R = rot_z(yaw)
        if not moving:
            return ReferenceSample(np.array([x, y, 0.0]), R, yaw, _Z3.copy(), _Z3.copy(),
                                   _Z3.copy(), _Z3.copy())
        pd = np.array([self._sx(tc, 1), self._sy(tc, 1), 0.0])
        pdd = np.array([self._sx(tc, 2), self._sy(tc, 2), 0.0])
        omega = np.array([0.0, 0.0, float(self._syaw(tc, 1))])
        v = R.T @ pd
        dv = R.T @ pdd - np.cross(omega, v)
        domega = np.array([0.0, 0.0, float(self._syaw(tc, 2))])
        return ReferenceSample(np.array([x, y, 0.0]), R, yaw, v, omega, dv, domega)
