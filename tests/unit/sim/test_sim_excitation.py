"""Excitation generators, start-pose sampling, plans and rollouts."""

from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from dlfo.sim.errors import SimError
from dlfo.sim.excitation import (
    PAPER_N_STEPS,
    PAPER_N_TRAJECTORIES,
    ExcitationParams,
    chirp,
    make_excitation,
    make_plan,
    ornstein_uhlenbeck,
    sample_start_pose,
)
from dlfo.sim.params import InputParams, SimParams
from dlfo.sim.rollout import collision_free_plans, rollout
from dlfo.sim.world import make_world

from .conftest import make_robot

KINDS = ["ou", "chirp", "steps", "mix"]


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("mode", ["torque", "velocity"])
def test_excitation_shape_bounds_and_mixing(kind: str, mode: str) -> None:
    p = ExcitationParams(kind=kind, mode=mode)
    exc = make_excitation(p, np.random.default_rng(0))
    c_max, d_max = p.amplitudes()
    assert exc.targets.shape == (PAPER_N_STEPS, 2) and exc.dt_s == 0.05
    c = exc.targets.mean(axis=1)
    d = (exc.targets[:, 1] - exc.targets[:, 0]) / 2.0
    assert np.all(np.abs(c) <= c_max + 1e-12) and np.all(np.abs(d) <= d_max + 1e-12)
    # Persistently exciting: forward and turning both vary and are not collinear.
    cov = np.cov(np.stack([c, d]))
    assert np.linalg.eigvalsh(cov).min() > 1e-3 * c_max * d_max


def test_excitation_seeded() -> None:
    p = ExcitationParams(kind="mix")
    a = make_excitation(p, np.random.default_rng(4)).targets
    b = make_excitation(p, np.random.default_rng(4)).targets
    c = make_excitation(p, np.random.default_rng(5)).targets
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_ou_statistics() -> None:
    x = ornstein_uhlenbeck(200_000, 0.05, 1.0, 0.5, np.random.default_rng(0))
    assert np.std(x) == pytest.approx(0.5, rel=0.05)
    lag = int(round(1.0 / 0.05))  # one correlation time
    assert np.corrcoef(x[:-lag], x[lag:])[0, 1] == pytest.approx(np.exp(-1.0), abs=0.03)


def test_chirp_sweeps_frequency() -> None:
    x = chirp(4000, 0.01, 0.5, 5.0, 0.0)
    crossings = np.flatnonzero(np.diff(np.signbit(x)))
    first, last = np.diff(crossings[:5]).mean(), np.diff(crossings[-5:]).mean()
    assert first > 5.0 * last


def test_velocity_mode_command_is_speed_error() -> None:
    exc = make_excitation(ExcitationParams(kind="ou", mode="velocity"), np.random.default_rng(1))
    speeds = np.array([1.0, -2.0])
    np.testing.assert_allclose(exc.command(3, speeds), exc.targets[3] - speeds)


def test_excitation_params_forbid_extra() -> None:
    with pytest.raises(ValidationError):
        ExcitationParams(kindd="ou")  # type: ignore[call-arg]


@pytest.mark.parametrize("name", ["room", "warehouse", "wall_test", "empty"])
def test_start_poses_free(name: str) -> None:
    world = make_world(name)
    rng = np.random.default_rng(0)
    for _ in range(50):
        x, y, yaw = sample_start_pose(world, rng, clearance=1.0)
        assert world.is_free(x, y, 1.0)
        assert -np.pi <= yaw <= np.pi


def test_start_pose_impossible_raises() -> None:
    with pytest.raises(SimError, match="no free start pose"):
        sample_start_pose(make_world("room"), np.random.default_rng(0), clearance=50.0)


def test_plan_default_shape_and_prefix_stable() -> None:
    world = make_world("room")
    plan = make_plan(world, seed=3)
    assert len(plan) == PAPER_N_TRAJECTORIES
    assert all(tp.excitation.targets.shape == (PAPER_N_STEPS, 2) for tp in plan)
    short = make_plan(world, seed=3, n_trajectories=4)
    for a, b in zip(plan[:4], short, strict=True):
        assert a.start == b.start
        np.testing.assert_array_equal(a.excitation.targets, b.excitation.targets)


@pytest.mark.parametrize("mode", ["torque", "velocity"])
def test_rollout_records_trajectory(mode: str) -> None:
    robot = make_robot(SimParams(input=InputParams(mode=mode)), world="room", seed=1)
    plan = make_plan(
        robot.world, ExcitationParams(mode=mode, n_steps=20), n_trajectories=1, seed=2
    )[0]
    out = rollout(robot, plan, with_scans=True)
    assert len(out.states) == 21 and out.scans is not None and len(out.scans) == 21
    assert out.commands.shape == (20, 2) and out.applied.shape == (20, 2)
    assert out.poses().shape == (21, 4, 4) and out.twists().shape == (21, 6)
    np.testing.assert_allclose(out.states[0].p[:2], plan.start[:2], atol=1e-3)
    assert out.states[-1].t == pytest.approx(1.0)
    assert np.abs(out.twists()).max() > 0.05  # it moved


@pytest.mark.parametrize("mode", ["torque", "velocity"])
def test_collision_free_plans_stay_clear(mode: str) -> None:
    params = SimParams(input=InputParams(mode=mode))
    robot = make_robot(params, world="room", seed=0)
    exc = ExcitationParams(mode=mode, n_steps=120, forward_bias=0.6, kind="ou")
    plans = collision_free_plans(robot.world, robot.params, exc, n_trajectories=3, seed=1)
    travelled = 0.0
    for plan in plans:
        out = rollout(robot, plan, with_scans=False)
        xy = out.poses()[:, :2, 3]
        travelled += float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum())
        assert robot.world.free_mask(xy, 0.5).all()
        assert np.abs(out.twists()[:, 1]).max() < 0.02  # no contact shoves
    assert travelled > 6.0


def test_free_mask_matches_is_free() -> None:
    world = make_world("warehouse", 3)
    rng = np.random.default_rng(0)
    xy = rng.uniform(-16.0, 16.0, size=(500, 2))
    mask = world.free_mask(xy, 0.4)
    assert mask.any() and not mask.all()
    assert mask.tolist() == [world.is_free(x, y, 0.4) for x, y in xy]
