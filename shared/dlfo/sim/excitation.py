"""Persistently exciting wheel inputs and start poses for data collection.

Learning the port-Hamiltonian model needs a diverse range of linear and rotational motion
(DLFO Sec. 5.1: persistence of excitation). Inputs are built from a forward component c
and a turning component d, mixed as (left, right) = (c - d, c + d), so that forward and
yaw excitation can be scaled independently.

Generators (all seeded, no global RNG):
- "ou": Ornstein-Uhlenbeck processes for c and d, low-pass smoothed;
- "chirp": sine sweeps from ``chirp_f0_hz`` to ``chirp_f1_hz`` with random phases;
- "steps": piecewise-constant levels with random hold times (joystick-like);
- "mix": one of the three per trajectory, with random amplitude scales and forward bias.

In "torque" mode the targets are wheel torques [N m] applied open loop. In "velocity"
mode the targets are wheel-speed set-points omega* [rad/s] and the command sent is
u = omega* - omega (the DLFO Sec. 5.3 input), computed from the measured wheel speeds.
The default shape is the paper's dataset: D = 32 trajectories of N = 250 steps, dt = 0.05 s.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PositiveFloat, PositiveInt

from dlfo.sim.errors import SimError
from dlfo.sim.world import WorldSpec

#: Paper dataset shape (DLFO Sec. 5.2): trajectories, steps per trajectory, sampling period [s].
PAPER_N_TRAJECTORIES = 32
PAPER_N_STEPS = 250
PAPER_DT_S = 0.05
#: Default amplitudes per input mode: (forward c max, turning d max).
#: Torque [N m]: 2.5 N m per wheel is about 0.9 m/s for the default robot; 0.6 N m about 1.5 rad/s.
#: Velocity [rad/s]: 10 rad/s is 0.98 m/s; 3 rad/s differential is about 1.9 rad/s of yaw.
DEFAULT_AMPLITUDES: dict[str, tuple[float, float]] = {"torque": (2.5, 0.6), "velocity": (10.0, 3.0)}
#: Attempts of rejection sampling before a start pose search gives up.
MAX_POSE_TRIES = 10_000

Kind = Literal["ou", "chirp", "steps", "mix"]


class ExcitationParams(BaseModel):
    """How one trajectory's inputs are drawn.

    Attributes:
        kind: generator (see module docstring).
        mode: "torque" (targets are torques) or "velocity" (targets are wheel speeds).
        n_steps: N, inputs per trajectory.
        dt_s: control period [s].
        forward_max / turn_max: bounds of |c| and |d|; None: :data:`DEFAULT_AMPLITUDES`.
        forward_bias: mean of c as a fraction of ``forward_max`` (positive drives forward).
        ou_rate_hz: OU mean-reversion rate theta [1/s] (correlation time 1/theta).
        smoothing_s: time constant of the first-order low-pass applied to OU samples [s].
        chirp_f0_hz / chirp_f1_hz: chirp start / end frequency [Hz].
        hold_s: (min, max) hold time of the "steps" generator [s].
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: Kind = "mix"
    mode: Literal["torque", "velocity"] = "torque"
    n_steps: PositiveInt = PAPER_N_STEPS
    dt_s: PositiveFloat = PAPER_DT_S
    forward_max: PositiveFloat | None = None
    turn_max: PositiveFloat | None = None
    forward_bias: float = Field(default=0.0, ge=-1.0, le=1.0)
    ou_rate_hz: PositiveFloat = 1.0
    smoothing_s: float = Field(default=0.2, ge=0.0)
    chirp_f0_hz: PositiveFloat = 0.05
    chirp_f1_hz: PositiveFloat = 1.0
    hold_s: tuple[float, float] = (0.5, 2.5)

    def amplitudes(self) -> tuple[float, float]:
        """(forward max, turn max) for the active mode."""
        c_def, d_def = DEFAULT_AMPLITUDES[self.mode]
        return (self.forward_max or c_def, self.turn_max or d_def)


@dataclass(frozen=True)
class Excitation:
    """One trajectory's input plan.

    Attributes:
        kind: generator that produced it ("ou", "chirp" or "steps").
        mode: "torque" or "velocity".
        targets: (N, 2) float64 (left, right): torques [N m] or wheel-speed set-points [rad/s].
        dt_s: control period [s].
    """

    kind: str
    mode: str
    targets: np.ndarray
    dt_s: float

    @property
    def n_steps(self) -> int:
        return int(self.targets.shape[0])

    def command(self, k: int, wheel_speeds: np.ndarray) -> np.ndarray:
        """(2,) command for step k: the torque, or omega*_k - omega (velocity mode)."""
        if self.mode == "torque":
            return self.targets[k].copy()
        return self.targets[k] - np.asarray(wheel_speeds, dtype=np.float64)


def ornstein_uhlenbeck(
    n: int, dt: float, rate_hz: float, std: float, rng: np.random.Generator, mean: float = 0.0
) -> np.ndarray:
    """(n,) stationary OU samples, exact discretisation x' = a x + std sqrt(1 - a^2) eps."""
    a = float(np.exp(-rate_hz * dt))
    eps = rng.standard_normal(n)
    x = np.empty(n)
    x[0] = std * eps[0]
    scale = std * np.sqrt(1.0 - a * a)
    for k in range(1, n):
        x[k] = a * x[k - 1] + scale * eps[k]
    return x + mean


def low_pass(x: np.ndarray, dt: float, tau: float) -> np.ndarray:
    """(n,) first-order low-pass with time constant ``tau`` [s] (identity for tau = 0)."""
    if tau <= 0.0:
        return x.copy()
    b = 1.0 - float(np.exp(-dt / tau))
    y = np.empty_like(x)
    y[0] = x[0]
    for k in range(1, x.size):
        y[k] = y[k - 1] + b * (x[k] - y[k - 1])
    return y


def chirp(n: int, dt: float, f0: float, f1: float, phase: float) -> np.ndarray:
    """(n,) unit-amplitude linear chirp sin(2 pi (f0 t + (f1 - f0) t^2 / (2 T)) + phase)."""
    t = np.arange(n) * dt
    duration = max(n * dt, dt)
    return np.sin(2.0 * np.pi * (f0 * t + 0.5 * (f1 - f0) * t * t / duration) + phase)


def random_steps(
    n: int, dt: float, hold_s: tuple[float, float], rng: np.random.Generator
) -> np.ndarray:
    """(n,) piecewise-constant levels uniform in [-1, 1], each held for U(hold_s) seconds."""
    out = np.empty(n)
    k = 0
    while k < n:
        hold = max(1, int(round(rng.uniform(*hold_s) / dt)))
        out[k : k + hold] = rng.uniform(-1.0, 1.0)
        k += hold
    return out


def _components(
    kind: str, p: ExcitationParams, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Unit-scale forward and turning components (c, d), each (N,), roughly within [-1, 1]."""
    n, dt = p.n_steps, p.dt_s
    if kind == "ou":
        c, d = (
            low_pass(ornstein_uhlenbeck(n, dt, p.ou_rate_hz, 0.5, rng), dt, p.smoothing_s)
            for _ in range(2)
        )
    elif kind == "chirp":
        c = chirp(n, dt, p.chirp_f0_hz, p.chirp_f1_hz, float(rng.uniform(0, 2 * np.pi)))
        d = chirp(n, dt, p.chirp_f0_hz * 1.7, p.chirp_f1_hz * 0.6, float(rng.uniform(0, 2 * np.pi)))
    elif kind == "steps":
        c, d = random_steps(n, dt, p.hold_s, rng), random_steps(n, dt, p.hold_s, rng)
    else:
        raise SimError(f"unknown excitation kind {kind!r}")
    return c, d


def make_excitation(params: ExcitationParams, rng: np.random.Generator) -> Excitation:
    """Draw one trajectory's inputs: (left, right) = (c - d, c + d), clipped to the amplitudes."""
    c_max, d_max = params.amplitudes()
    kind, bias, c_scale, d_scale = params.kind, params.forward_bias, 1.0, 1.0
    if kind == "mix":
        kind = str(rng.choice(["ou", "chirp", "steps"]))
        bias = float(rng.uniform(-0.2, 0.5))
        c_scale, d_scale = float(rng.uniform(0.3, 1.0)), float(rng.uniform(0.3, 1.0))
    c, d = _components(kind, params, rng)
    c = np.clip(c_max * (bias + c_scale * c), -c_max, c_max)  # (N,)
    d = np.clip(d_max * d_scale * d, -d_max, d_max)  # (N,)
    targets = np.stack([c - d, c + d], axis=1)  # (N, 2) left, right
    return Excitation(kind=kind, mode=params.mode, targets=targets, dt_s=params.dt_s)


def sample_start_pose(
    world: WorldSpec,
    rng: np.random.Generator,
    *,
    clearance: float = 1.0,
    region: tuple[float, float, float, float] | None = None,
) -> tuple[float, float, float]:
    """Uniform free pose (x [m], y [m], yaw [rad]) at least ``clearance`` from walls and obstacles.

    Args:
        world: world to sample in.
        rng: seeded generator.
        clearance: free radius required around (x, y) [m].
        region: optional (x_min, x_max, y_min, y_max) to sample in, intersected with the world
            bounds (unbounded worlds such as "empty" need one; default +-5 m there).

    Raises:
        SimError: no free pose found in :data:`MAX_POSE_TRIES` attempts.
    """
    x0, x1, y0, y1 = world.bounds
    if region is None and max(x1 - x0, y1 - y0) > 100.0:
        region = (-5.0, 5.0, -5.0, 5.0)
    if region is not None:
        x0, x1, y0, y1 = (
            max(x0, region[0]),
            min(x1, region[1]),
            max(y0, region[2]),
            min(y1, region[3]),
        )
    for _ in range(MAX_POSE_TRIES):
        x, y = float(rng.uniform(x0, x1)), float(rng.uniform(y0, y1))
        if world.is_free(x, y, clearance):
            return x, y, float(rng.uniform(-np.pi, np.pi))
    raise SimError(f"no free start pose with clearance {clearance} m in world {world.name!r}")


@dataclass(frozen=True)
class TrajectoryPlan:
    """Start pose and inputs of one trajectory (x0 and u_n of DLFO Sec. 5.1)."""

    start: tuple[float, float, float]
    excitation: Excitation


def make_plan(
    world: WorldSpec,
    params: ExcitationParams | None = None,
    *,
    n_trajectories: int = PAPER_N_TRAJECTORIES,
    seed: int = 0,
    clearance: float = 1.0,
) -> list[TrajectoryPlan]:
    """D trajectory plans; trajectory i depends only on (seed, i), not on D."""
    p = params or ExcitationParams()
    children = np.random.SeedSequence(seed).spawn(n_trajectories)
    plans = []
    for child in children:
        rng = np.random.default_rng(child)
        start = sample_start_pose(world, rng, clearance=clearance)
        plans.append(TrajectoryPlan(start=start, excitation=make_excitation(p, rng)))
    return plans
