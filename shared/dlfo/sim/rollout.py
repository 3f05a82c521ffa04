"""Run a trajectory plan on a :class:`~dlfo.sim.robot.SimRobot` (in-process data collection).

One trajectory of DLFO Sec. 5.1: scans Y_0..Y_N, inputs u_0..u_{N-1}, start state x_0,
sampled every control period. :func:`collision_free_plans` places each trajectory so that
its whole path stays clear of walls and obstacles (contacts would add unmodelled forces).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dlfo.sim.errors import SimError
from dlfo.sim.excitation import (
    PAPER_N_TRAJECTORIES,
    Excitation,
    ExcitationParams,
    TrajectoryPlan,
    make_excitation,
    sample_start_pose,
)
from dlfo.sim.lidar import LidarScan
from dlfo.sim.params import SimParams
from dlfo.sim.robot import SimRobot, SimState
from dlfo.sim.world import WorldSpec


@dataclass(frozen=True)
class Rollout:
    """One recorded trajectory.

    Attributes:
        states: N + 1 ground-truth states, states[0] at the start.
        commands: (N, 2) commands sent to ``step`` (before saturation).
        applied: (N, 2) commands after saturation (``SimState.u_applied``).
        scans: N + 1 scans taken at each state, or None when not recorded.
    """

    states: list[SimState]
    commands: np.ndarray
    applied: np.ndarray
    scans: list[LidarScan] | None

    def poses(self) -> np.ndarray:
        """(N + 1, 4, 4) body -> world poses."""
        return np.stack([s.T_world_body for s in self.states])

    def twists(self) -> np.ndarray:
        """(N + 1, 6) body twists (v, omega)."""
        return np.stack([s.twist for s in self.states])


def rollout(robot: SimRobot, plan: TrajectoryPlan, *, with_scans: bool = True) -> Rollout:
    """Reset ``robot`` at the plan's start and apply its N inputs, one per control period."""
    exc = plan.excitation
    state = robot.reset(*plan.start)
    states, scans = [state], [robot.scan()] if with_scans else None
    commands = np.empty((exc.n_steps, 2))
    applied = np.empty((exc.n_steps, 2))
    for k in range(exc.n_steps):
        commands[k] = exc.command(k, state.wheel_speeds)
        state = robot.step(commands[k])
        applied[k] = state.u_applied
        states.append(state)
        if scans is not None:
            scans.append(robot.scan())
    return Rollout(states=states, commands=commands, applied=applied, scans=scans)


def relative_path(probe: SimRobot, excitation: Excitation) -> np.ndarray:
    """(N + 1, 2) planar path of the body origin in the start frame, driven on a flat floor.

    On a flat floor the motion is invariant to the start pose, so this path, rotated and
    translated, is the path the robot will take from any start pose (until it touches
    something).
    """
    out = rollout(
        probe, TrajectoryPlan(start=(0.0, 0.0, 0.0), excitation=excitation), with_scans=False
    )
    return np.stack([s.p[:2] for s in out.states])


def collision_free_plans(
    world: WorldSpec,
    params: SimParams,
    excitation: ExcitationParams | None = None,
    *,
    n_trajectories: int = PAPER_N_TRAJECTORIES,
    seed: int = 0,
    clearance: float = 0.6,
    pose_tries: int = 2000,
    max_redraws: int = 20,
) -> list[TrajectoryPlan]:
    """D plans whose whole path stays ``clearance`` [m] away from walls and obstacles.

    Each excitation is first driven on an empty floor by a robot with the same ``params``
    (the path shape does not depend on the start pose); then start poses are drawn until
    the transformed path is free. An excitation whose path fits nowhere is redrawn.
    Trajectory i depends only on (seed, i). About 0.1 s of simulation per trajectory.

    Raises:
        SimError: no collision-free placement after ``max_redraws`` excitations.
    """
    p = excitation or ExcitationParams(mode=params.input.mode)
    probe_params = params.model_copy(
        update={"lidar": params.lidar.model_copy(update={"n_threads": 1, "motion_skew": False})}
    )
    probe = SimRobot(probe_params, world="empty")
    plans = []
    try:
        for child in np.random.SeedSequence(seed).spawn(n_trajectories):
            rng = np.random.default_rng(child)
            plans.append(_free_plan(world, probe, p, rng, clearance, pose_tries, max_redraws))
    finally:
        probe.close()
    return plans


def _free_plan(
    world: WorldSpec,
    probe: SimRobot,
    params: ExcitationParams,
    rng: np.random.Generator,
    clearance: float,
    pose_tries: int,
    max_redraws: int,
) -> TrajectoryPlan:
    """One plan: draw an excitation, then a start pose whose transformed path is free."""
    for _ in range(max_redraws):
        exc = make_excitation(params, rng)
        path = relative_path(probe, exc)  # (N + 1, 2) start frame
        for _ in range(pose_tries):
            x, y, yaw = sample_start_pose(world, rng, clearance=clearance)
            c, s = np.cos(yaw), np.sin(yaw)
            world_path = path @ np.array([[c, s], [-s, c]]) + np.array([x, y])  # (N + 1, 2)
            if world.free_mask(world_path, clearance).all():
                return TrajectoryPlan(start=(x, y, yaw), excitation=exc)
    raise SimError(f"no collision-free placement in world {world.name!r} after {max_redraws} draws")
