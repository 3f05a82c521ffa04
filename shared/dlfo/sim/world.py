"""Static worlds for the simulated robot, as MJCF ``<worldbody>`` fragments.

Each world is a :class:`WorldSpec`: the MJCF geoms (all static, geom group
:data:`WORLD_GEOM_GROUP`), the rectangle the robot may be placed in, and 2-D circular
footprints of the obstacles, used to sample start poses away from them. Worlds stay under
about 100 primitive geoms because ``mj_multiRay`` culls geom by geom: ray-casting time grows
roughly linearly with the geom count (32x1024 rays: 42 geoms 7.9 ms, 118 geoms 14.8 ms).

Registry: :data:`WORLDS` maps a name to a builder ``(seed) -> WorldSpec``; :func:`make_world`
looks it up and raises :class:`~dlfo.sim.errors.UnknownWorldError` for unknown names.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from dlfo.sim.errors import UnknownWorldError

#: Geom group of every static world geom (the LiDAR sees it, the robot's own group is excluded).
WORLD_GEOM_GROUP = 0
#: Wall thickness [m] and height [m] of the room-like worlds.
WALL_THICKNESS_M = 0.2
WALL_HEIGHT_M = 2.5
#: Distance from the origin to the wall face of the "wall_test" world, along world +x [m].
WALL_TEST_FACE_X_M = 5.0
#: Robot clearance radius used when placing obstacles around the default start [m].
START_CLEAR_RADIUS_M = 2.0
#: Colour of obstacles (rgba) so that a viewer shows something sensible.
_RGBA_WALL = "0.7 0.7 0.75 1"
_RGBA_BOX = "0.8 0.55 0.3 1"
_RGBA_CYL = "0.3 0.5 0.8 1"


@dataclass(frozen=True)
class Footprint:
    """Circular 2-D footprint of an obstacle in the world frame (x, y, radius) [m]."""

    x: float
    y: float
    radius: float


@dataclass(frozen=True)
class WorldSpec:
    """One static world.

    Attributes:
        name: registry name.
        seed: seed the obstacle layout was drawn with (ignored by fixed worlds).
        geoms_xml: MJCF elements to place inside ``<worldbody>`` (floor included).
        bounds: free rectangle (x_min, x_max, y_min, y_max) inside the walls [m].
        obstacles: footprints of the obstacles inside ``bounds``.
        default_start: (x [m], y [m], yaw [rad]) guaranteed free of obstacles.
        n_geoms: number of geoms in ``geoms_xml``.
    """

    name: str
    seed: int
    geoms_xml: str
    bounds: tuple[float, float, float, float]
    obstacles: tuple[Footprint, ...]
    default_start: tuple[float, float, float]
    n_geoms: int

    def free_mask(self, xy: np.ndarray, clearance: float) -> np.ndarray:
        """(M,) bool: which of the (M, 2) points [m] have a free disc of radius ``clearance``."""
        pts = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        x0, x1, y0, y1 = self.bounds
        ok = (pts[:, 0] >= x0 + clearance) & (pts[:, 0] <= x1 - clearance)
        ok &= (pts[:, 1] >= y0 + clearance) & (pts[:, 1] <= y1 - clearance)
        if self.obstacles:
            obs = np.array([(o.x, o.y, o.radius) for o in self.obstacles])  # (K, 3)
            gap = np.linalg.norm(pts[:, None, :] - obs[None, :, :2], axis=-1) - obs[None, :, 2]
            ok &= np.all(gap >= clearance, axis=1)
        return ok

    def is_free(self, x: float, y: float, clearance: float) -> bool:
        """True when a disc of radius ``clearance`` [m] at (x, y) is in bounds, off obstacles."""
        x0, x1, y0, y1 = self.bounds
        if not (x0 + clearance <= x <= x1 - clearance and y0 + clearance <= y <= y1 - clearance):
            return False
        return all(np.hypot(x - o.x, y - o.y) >= o.radius + clearance for o in self.obstacles)


class _GeomWriter:
    """Accumulates MJCF geom elements, numbering their names."""

    def __init__(self) -> None:
        self.lines: list[str] = []

    def add(
        self,
        kind: str,
        size: tuple[float, ...],
        pos: tuple[float, float, float],
        *,
        yaw: float = 0.0,
        rgba: str = _RGBA_BOX,
    ) -> None:
        name = f"world_{kind}_{len(self.lines)}"
        s = " ".join(f"{v:.6g}" for v in size)
        p = " ".join(f"{v:.6g}" for v in pos)
        self.lines.append(
            f'<geom name="{name}" type="{kind}" size="{s}" pos="{p}" euler="0 0 {yaw:.6g}" '
            f'group="{WORLD_GEOM_GROUP}" rgba="{rgba}"/>'
        )

    def floor(self) -> None:
        self.lines.append(
            f'<geom name="world_floor" type="plane" size="0 0 1" group="{WORLD_GEOM_GROUP}" '
            'rgba="0.5 0.5 0.5 1" friction="1 0.005 0.0001"/>'
        )

    def walls(self, half_x: float, half_y: float) -> None:
        """Four walls whose inner faces are at x = +-half_x and y = +-half_y."""
        t, h = WALL_THICKNESS_M / 2.0, WALL_HEIGHT_M / 2.0
        for sx in (-1.0, 1.0):
            self.add("box", (t, half_y + 2 * t, h), (sx * (half_x + t), 0.0, h), rgba=_RGBA_WALL)
        for sy in (-1.0, 1.0):
            self.add("box", (half_x, t, h), (0.0, sy * (half_y + t), h), rgba=_RGBA_WALL)

    def xml(self) -> str:
        return "\n".join(self.lines)


def _place(
    rng: np.random.Generator,
    bounds: tuple[float, float, float, float],
    radius: float,
    placed: list[Footprint],
    *,
    max_tries: int = 200,
) -> Footprint | None:
    """Rejection-sample an obstacle centre clear of others and of the start area."""
    x0, x1, y0, y1 = bounds
    for _ in range(max_tries):
        x = float(rng.uniform(x0 + radius, x1 - radius))
        y = float(rng.uniform(y0 + radius, y1 - radius))
        if np.hypot(x, y) < START_CLEAR_RADIUS_M + radius:
            continue
        if all(np.hypot(x - o.x, y - o.y) >= o.radius + radius + 0.5 for o in placed):
            return Footprint(x, y, radius)
    return None


def room_world(
    seed: int = 0, *, half_size_m: float = 10.0, n_boxes: int = 14, n_cylinders: int = 10
) -> WorldSpec:
    """A 20 x 20 m room: four walls, ``n_boxes`` randomly yawed boxes, ``n_cylinders`` cylinders."""
    rng = np.random.default_rng(seed)
    g = _GeomWriter()
    g.floor()
    g.walls(half_size_m, half_size_m)
    bounds = (-half_size_m, half_size_m, -half_size_m, half_size_m)
    placed: list[Footprint] = []
    for _ in range(n_boxes):
        half = (
            float(rng.uniform(0.2, 0.8)),
            float(rng.uniform(0.2, 0.8)),
            float(rng.uniform(0.3, 1.0)),
        )
        fp = _place(rng, bounds, float(np.hypot(half[0], half[1])), placed)
        if fp is not None:
            placed.append(fp)
            g.add("box", half, (fp.x, fp.y, half[2]), yaw=float(rng.uniform(-np.pi, np.pi)))
    for _ in range(n_cylinders):
        radius, half_h = float(rng.uniform(0.1, 0.4)), float(rng.uniform(0.4, 1.2))
        fp = _place(rng, bounds, radius, placed)
        if fp is not None:
            placed.append(fp)
            g.add("cylinder", (radius, half_h), (fp.x, fp.y, half_h), rgba=_RGBA_CYL)
    return WorldSpec("room", seed, g.xml(), bounds, tuple(placed), (0.0, 0.0, 0.0), len(g.lines))


def warehouse_world(seed: int = 0) -> WorldSpec:
    """A 30 x 20 m warehouse: rows of shelving, a grid of pillars, seeded pallets."""
    rng = np.random.default_rng(seed)
    half_x, half_y = 15.0, 10.0
    g = _GeomWriter()
    g.floor()
    g.walls(half_x, half_y)
    bounds = (-half_x, half_x, -half_y, half_y)
    placed: list[Footprint] = []
    shelf_half = (4.0, 0.5, 1.25)
    for sx in (-9.0, 9.0):
        for y in (-6.0, 0.0, 6.0):
            g.add("box", shelf_half, (sx, y, shelf_half[2]), rgba=_RGBA_WALL)
            # Shelves are long: cover each with a row of discs for pose sampling.
            for dx in np.linspace(-shelf_half[0], shelf_half[0], 9):
                placed.append(Footprint(sx + float(dx), y, 0.75))
    for px in (-4.0, 4.0):
        for py in (-6.0, 6.0):
            g.add("cylinder", (0.25, 2.5), (px, py, 2.5), rgba=_RGBA_CYL)
            placed.append(Footprint(px, py, 0.25))
    for _ in range(10):
        half = (0.6, 0.5, float(rng.uniform(0.1, 0.8)))
        fp = _place(rng, bounds, float(np.hypot(half[0], half[1])), placed)
        if fp is not None:
            placed.append(fp)
            g.add("box", half, (fp.x, fp.y, half[2]), yaw=float(rng.choice([0.0, np.pi / 2])))
    return WorldSpec(
        "warehouse", seed, g.xml(), bounds, tuple(placed), (0.0, 0.0, 0.0), len(g.lines)
    )


def wall_test_world(seed: int = 0) -> WorldSpec:
    """A floor and one wall whose face is the plane x = :data:`WALL_TEST_FACE_X_M` (LiDAR tests)."""
    g = _GeomWriter()
    g.floor()
    t = WALL_THICKNESS_M / 2.0
    g.add("box", (t, 50.0, 5.0), (WALL_TEST_FACE_X_M + t, 0.0, 5.0), rgba=_RGBA_WALL)
    bounds = (-WALL_TEST_FACE_X_M, WALL_TEST_FACE_X_M, -WALL_TEST_FACE_X_M, WALL_TEST_FACE_X_M)
    return WorldSpec("wall_test", seed, g.xml(), bounds, (), (0.0, 0.0, 0.0), len(g.lines))


def empty_world(seed: int = 0) -> WorldSpec:
    """An infinite floor only (dynamics tests: nothing to bump into)."""
    g = _GeomWriter()
    g.floor()
    half = 1.0e3
    return WorldSpec(
        "empty", seed, g.xml(), (-half, half, -half, half), (), (0.0, 0.0, 0.0), len(g.lines)
    )


def arena_world(seed: int = 0, *, half_size_m: float = 7.0, clear_radius_m: float = 3.5,
                n_boxes: int = 10, n_cylinders: int = 8) -> WorldSpec:
    """A 14 x 14 m room whose obstacles all stand more than ``clear_radius_m`` from the
    origin: references around the origin (a 2 m lemniscate or circle) are driven with the
    LiDAR seeing structure all the way (closed-loop learning, adaptation), without collisions."""
    rng = np.random.default_rng(seed)
    g = _GeomWriter()
    g.floor()
    g.walls(half_size_m, half_size_m)
    bounds = (-half_size_m, half_size_m, -half_size_m, half_size_m)
    placed: list[Footprint] = [Footprint(0.0, 0.0, clear_radius_m - 0.5)]  # keeps the centre free
    for k in range(n_boxes + n_cylinders):
        box = k < n_boxes
        half = (float(rng.uniform(0.2, 0.6)), float(rng.uniform(0.2, 0.6)), float(rng.uniform(0.4, 1.2)))
        radius = float(np.hypot(half[0], half[1])) if box else float(rng.uniform(0.1, 0.4))
        fp = _place(rng, bounds, radius, placed)
        if fp is None:
            continue
        placed.append(fp)
        if box:
            g.add("box", half, (fp.x, fp.y, half[2]), yaw=float(rng.uniform(-np.pi, np.pi)))
        else:
            g.add("cylinder", (radius, half[2]), (fp.x, fp.y, half[2]), rgba=_RGBA_CYL)
    return WorldSpec("arena", seed, g.xml(), bounds, tuple(placed[1:]), (0.0, 0.0, 0.0), len(g.lines))


#: World registry: name -> builder(seed).
WORLDS: dict[str, Callable[[int], WorldSpec]] = {
    "room": room_world,
    "warehouse": warehouse_world,
    "wall_test": wall_test_world,
    "empty": empty_world,
    "arena": arena_world,
}


def make_world(name: str, seed: int = 0) -> WorldSpec:
    """Build the world ``name`` with obstacle layout ``seed``."""
    try:
        builder = WORLDS[name]
    except KeyError:
        raise UnknownWorldError(f"unknown world {name!r}; known: {sorted(WORLDS)}") from None
    return builder(seed)
