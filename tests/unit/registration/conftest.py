"""Shared fixtures: synthetic scan pairs with exact ground truth (dlfo.registration.synthetic)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from dlfo.registration import PreparedScan, RegistrationParams, prepare_scan
from dlfo.registration import synthetic as syn
from dlfo.registration.filtering import FilterParams, preprocess_scan

#: Pairs per accuracy fixture (4 rooms x 5 random free poses).
N_ROOMS, PAIRS_PER_ROOM = 4, 5


@dataclass(frozen=True)
class Pair:
    """One registered-ready scan pair with its exact relative transform."""

    scan_n: PreparedScan
    scan_next: PreparedScan
    T_true: np.ndarray  # (4, 4) body(n+1) -> body(n)


@pytest.fixture(scope="session")
def robot() -> syn.RobotGeometry:
    return syn.RobotGeometry()


@pytest.fixture(scope="session")
def filter_params(robot: syn.RobotGeometry) -> FilterParams:
    return FilterParams(body_box_min=robot.body_box_min, body_box_max=robot.body_box_max)


@pytest.fixture(scope="session")
def reg_params(robot: syn.RobotGeometry) -> RegistrationParams:
    return RegistrationParams(sensor_origin_m=tuple(robot.T_body_sensor[:3, 3]))


def make_pairs(
    seed: int,
    robot: syn.RobotGeometry,
    filt: FilterParams,
    params: RegistrationParams,
    n_rooms: int = N_ROOMS,
    per_room: int = PAIRS_PER_ROOM,
    speed: float = 1.0,
) -> list[Pair]:
    """Random-room scan pairs 0.05 s apart at ``speed`` [m/s], 1 cm range noise, 16x1024."""
    rng = np.random.default_rng(seed)
    pairs = []
    for _ in range(n_rooms):
        scene = syn.random_room(rng)
        for _ in range(per_room):
            sp = syn.scan_pair(scene, rng, robot=robot, speed=speed)
            a = prepare_scan(preprocess_scan(sp.points_n, robot.T_body_sensor, filt), params)
            b = prepare_scan(preprocess_scan(sp.points_next, robot.T_body_sensor, filt), params)
            pairs.append(Pair(a, b, sp.T_n_next))
    return pairs


@pytest.fixture(scope="session")
def pairs16(robot, filter_params, reg_params) -> list[Pair]:  # type: ignore[no-untyped-def]
    return make_pairs(2024, robot, filter_params, reg_params)
