"""Simulated Clearpath Jackal (MuJoCo): true dynamics, worlds, a spinning LiDAR, excitation.

Transport-free numerical core. Typical use::

    import numpy as np
    from dlfo.sim import SimParams, SimRobot

    robot = SimRobot(SimParams(), world="room", seed=0)
    state = robot.reset(0.0, 0.0, 0.0)
    state = robot.step(np.array([1.0, 1.2]))  # tau_L, tau_R [N m] held for 0.05 s
    scan = robot.scan()  # scan.points: (N, 3) float32 in the sensor frame

Modules: :mod:`~dlfo.sim.params` (pydantic parameter models, nominal preset),
:mod:`~dlfo.sim.world` (world registry), :mod:`~dlfo.sim.mjcf` (MJCF builder),
:mod:`~dlfo.sim.robot` (:class:`SimRobot`), :mod:`~dlfo.sim.lidar` (ray-cast LiDAR),
:mod:`~dlfo.sim.excitation` (inputs and start poses), :mod:`~dlfo.sim.rollout`
(trajectories, collision-free plans), :mod:`~dlfo.sim.truth` (the true M, D, g),
:mod:`~dlfo.sim.bench`.
"""

from typing import TYPE_CHECKING

from dlfo.lazy import lazy_getattr
from dlfo.sim.errors import (
    InvalidCommandError,
    InvalidPoseError,
    SimDivergedError,
    SimError,
    UnknownWorldError,
)
from dlfo.sim.params import SimParams, nominal_sim_params

#: Names that load MuJoCo (or the ray caster) are imported on first use, so that code
#: needing only the parameter models (the configuration tree) does not load mujoco.
_LAZY = {
    "LidarScan": "dlfo.sim.lidar",
    "SimRobot": "dlfo.sim.robot",
    "SimState": "dlfo.sim.robot",
    "TrueDiffDriveModel": "dlfo.sim.truth",
    "WORLDS": "dlfo.sim.world",
    "WorldSpec": "dlfo.sim.world",
    "make_world": "dlfo.sim.world",
}

if TYPE_CHECKING:
    from dlfo.sim.lidar import LidarScan
    from dlfo.sim.robot import SimRobot, SimState
    from dlfo.sim.truth import TrueDiffDriveModel
    from dlfo.sim.world import WORLDS, WorldSpec, make_world


__getattr__ = lazy_getattr(__name__, _LAZY)


__all__ = [
    "WORLDS",
    "InvalidCommandError",
    "InvalidPoseError",
    "LidarScan",
    "SimDivergedError",
    "SimError",
    "SimParams",
    "SimRobot",
    "SimState",
    "TrueDiffDriveModel",
    "UnknownWorldError",
    "WorldSpec",
    "make_world",
    "nominal_sim_params",
]
