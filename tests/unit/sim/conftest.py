"""Shared fixtures of the simulator tests."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from dlfo.sim.params import LidarParams, SimParams
from dlfo.sim.robot import SimRobot


def make_robot(params: SimParams | None = None, *, world: str = "empty", seed: int = 0) -> SimRobot:
    """A robot with single-threaded ray casting (tests run on shared cores)."""
    p = params or SimParams()
    p = p.model_copy(update={"lidar": p.lidar.model_copy(update={"n_threads": 1})})
    return SimRobot(p, world=world, seed=seed)


@pytest.fixture
def robot() -> Iterator[SimRobot]:
    """Default (true-parameter) robot, torque mode, in the empty world."""
    r = make_robot()
    yield r
    r.close()


def noiseless_lidar(**kwargs: object) -> LidarParams:
    """LiDAR parameters without range noise and dropout."""
    return LidarParams(range_noise_std_m=0.0, dropout_prob=0.0, n_threads=1, **kwargs)  # type: ignore[arg-type]
