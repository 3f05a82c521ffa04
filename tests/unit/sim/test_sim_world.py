"""Worlds: compile, geom budget and groups, seeded layouts, free-space queries."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from dlfo.sim.errors import UnknownWorldError
from dlfo.sim.mjcf import ROBOT_GEOM_GROUP, build_mjcf
from dlfo.sim.params import SimParams
from dlfo.sim.world import WORLD_GEOM_GROUP, WORLDS, make_world

#: Keep ray casting cheap: mj_multiRay cost grows with the geom count.
MAX_WORLD_GEOMS = 100


@pytest.mark.parametrize("name", sorted(WORLDS))
def test_world_compiles_with_groups(name: str) -> None:
    world = make_world(name)
    m = mujoco.MjModel.from_xml_string(build_mjcf(SimParams(), world))
    assert world.n_geoms < MAX_WORLD_GEOMS
    world_geoms = m.geom_bodyid == 0
    assert int(world_geoms.sum()) == world.n_geoms
    assert np.all(m.geom_group[world_geoms] == WORLD_GEOM_GROUP)
    assert np.all(m.geom_group[~world_geoms] == ROBOT_GEOM_GROUP)
    assert world.is_free(*world.default_start[:2], clearance=1.0)


def test_room_has_walls_boxes_cylinders() -> None:
    m = mujoco.MjModel.from_xml_string(build_mjcf(SimParams(), make_world("room")))
    types = m.geom_type[m.geom_bodyid == 0]
    assert int((types == mujoco.mjtGeom.mjGEOM_BOX).sum()) == 4 + 14
    assert int((types == mujoco.mjtGeom.mjGEOM_CYLINDER).sum()) == 10


def test_seed_changes_layout_deterministically() -> None:
    a, b, c = make_world("room", 1), make_world("room", 1), make_world("room", 2)
    assert a.geoms_xml == b.geoms_xml
    assert a.geoms_xml != c.geoms_xml


def test_unknown_world_raises() -> None:
    with pytest.raises(UnknownWorldError, match="known"):
        make_world("moon")


def test_is_free_respects_walls_and_obstacles() -> None:
    world = make_world("room", 0)
    ob = world.obstacles[0]
    assert not world.is_free(ob.x, ob.y, 0.1)
    assert not world.is_free(9.9, 0.0, 0.5)  # wall at x = 10
    assert not world.is_free(11.0, 0.0, 0.1)  # outside


def test_the_arena_keeps_its_centre_free_for_the_references_and_has_structure_around():
    from dlfo.sim.world import arena_world

    for seed in range(5):
        w = arena_world(seed)
        assert len(w.obstacles) >= 10  # the LiDAR sees more than the walls
        edges = [np.hypot(o.x, o.y) - o.radius for o in w.obstacles]
        assert min(edges) >= 3.5, (seed, min(edges))
        # a 2 m lemniscate and circle (with the robot's 0.3 m half-width) stay inside
        t = np.linspace(0, 2 * np.pi, 400)
        lem = np.stack([2.0 * np.sin(t), 2.0 * np.sin(t) * np.cos(t)], 1)
        assert np.hypot(lem[:, 0], lem[:, 1]).max() + 0.3 < min(edges)
