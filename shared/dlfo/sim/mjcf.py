"""MJCF (MuJoCo XML) of the simulated Jackal inside a world.

The robot is one free-floating base body (chassis box, two frictionless ball casters, the
LiDAR housing, a ``lidar`` site at the sensor origin) with two hinge-jointed wheel bodies.
The base body frame is the axle centre (see :mod:`dlfo.sim.params`). All robot geoms are in
geom group :data:`ROBOT_GEOM_GROUP` so the LiDAR can exclude them by group (``bodyexclude``
would only drop one body, not the wheels).
"""

from __future__ import annotations

import mujoco
import numpy as np

from dlfo.geometry import rpy_to_matrix
from dlfo.sim.params import SimParams, base_parts, combine_parts
from dlfo.sim.world import WorldSpec

#: Geom group of every robot geom.
ROBOT_GEOM_GROUP = 3
#: Names used in the MJCF and looked up by the simulator.
BASE_BODY = "base"
LIDAR_SITE = "lidar"
WHEEL_JOINTS = ("wheel_left", "wheel_right")
WHEEL_ACTUATORS = ("motor_left", "motor_right")


def _f(values: object) -> str:
    """Format a scalar or a sequence of floats for an MJCF attribute."""
    arr = np.atleast_1d(np.asarray(values, dtype=np.float64))
    return " ".join(f"{v:.9g}" for v in arr)


def _base_inertial(params: SimParams) -> str:
    """``<inertial>`` of the base body: chassis + LiDAR + payload lumped together."""
    mass, com, inertia = combine_parts(base_parts(params.robot, params.lidar))
    full = (
        inertia[0, 0],
        inertia[1, 1],
        inertia[2, 2],
        inertia[0, 1],
        inertia[0, 2],
        inertia[1, 2],
    )
    return f'<inertial pos="{_f(com)}" mass="{mass:.9g}" fullinertia="{_f(full)}"/>'


def _wheel_body(params: SimParams, side: int) -> str:
    """One wheel body; ``side`` +1 left (y > 0), -1 right."""
    w = params.robot.wheels
    joint = WHEEL_JOINTS[0] if side > 0 else WHEEL_JOINTS[1]
    return (
        f'<body name="{joint}" pos="0 {side * w.track_m / 2.0:.9g} 0">'
        f'<joint name="{joint}" type="hinge" axis="0 1 0" damping="{w.damping:.9g}" '
        f'frictionloss="{w.frictionloss_nm:.9g}" armature="{w.armature_kgm2:.9g}"/>'
        f'<geom name="{joint}_rim" type="cylinder" size="{w.radius_m:.9g} {w.width_m / 2.0:.9g}" '
        f'euler="1.5707963267948966 0 0" mass="{w.mass_kg:.9g}" contype="0" conaffinity="0" '
        f'group="{ROBOT_GEOM_GROUP}" rgba="0.15 0.15 0.15 1"/>'
        f'<geom name="{joint}_tyre" type="ellipsoid" size="{w.radius_m:.9g} {w.width_m / 2.0:.9g} '
        f'{w.radius_m:.9g}" mass="0" friction="{_f(w.friction)}" condim="3" '
        f'solref="{_f(w.solref)}" '
        f'group="{ROBOT_GEOM_GROUP}" rgba="0.15 0.15 0.15 0"/>'
        "</body>"
    )


def _base_geoms(params: SimParams) -> str:
    """Chassis box, casters and LiDAR housing (the base body's geoms; massless, see inertial)."""
    ch, cs, li = params.robot.chassis, params.robot.casters, params.lidar
    r = params.robot.wheels.radius_m
    half = np.asarray(ch.size_m) / 2.0
    lines = [
        f'<geom name="chassis" type="box" size="{_f(half)}" pos="{_f(ch.centre_m)}" '
        f'group="{ROBOT_GEOM_GROUP}" rgba="0.9 0.75 0.1 1"/>'
    ]
    z_caster = -r + cs.radius_m + cs.ground_gap_m
    for i, x in enumerate(cs.x_m):
        lines.append(
            f'<geom name="caster_{i}" type="sphere" size="{cs.radius_m:.9g}" '
            f'pos="{x:.9g} 0 {z_caster:.9g}" condim="1" friction="0 0 0" priority="1" '
            f'group="{ROBOT_GEOM_GROUP}" rgba="0.3 0.3 0.3 1"/>'
        )
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, rpy_to_matrix(*li.rpy_rad).reshape(-1))
    lines.append(
        f'<geom name="lidar_housing" type="cylinder" size="{li.housing_radius_m:.9g} '
        f'{li.housing_height_m / 2.0:.9g}" pos="{_f(li.translation_m)}" quat="{_f(quat)}" '
        f'group="{ROBOT_GEOM_GROUP}" rgba="0.1 0.1 0.1 1"/>'
    )
    lines.append(f'<site name="{LIDAR_SITE}" pos="{_f(li.translation_m)}" quat="{_f(quat)}"/>')
    return "\n".join(lines)


def build_mjcf(params: SimParams, world: WorldSpec) -> str:
    """Complete MJCF of the robot standing at the origin of ``world``.

    Args:
        params: true robot and simulation parameters.
        world: static world geometry.

    Returns:
        An XML string for ``mujoco.MjModel.from_xml_string``.
    """
    ph, inp = params.physics, params.input
    lim = inp.torque_limit_nm
    actuators = "\n".join(
        f'<motor name="{a}" joint="{j}" gear="1" ctrlrange="{-lim:.9g} {lim:.9g}"/>'
        for a, j in zip(WHEEL_ACTUATORS, WHEEL_JOINTS, strict=True)
    )
    return f"""<mujoco model="jackal_{world.name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{ph.timestep_s:.9g}" integrator="{ph.integrator}" cone="{ph.cone}"
          impratio="{ph.impratio:.9g}" gravity="0 0 {-ph.gravity_m_s2:.9g}"/>
  <worldbody>
    <light pos="0 0 8" dir="0 0 -1" directional="true"/>
{world.geoms_xml}
    <body name="{BASE_BODY}" pos="0 0 {params.robot.wheels.radius_m:.9g}">
      <freejoint name="base_free"/>
      {_base_inertial(params)}
{_base_geoms(params)}
      {_wheel_body(params, +1)}
      {_wheel_body(params, -1)}
    </body>
  </worldbody>
  <actuator>
{actuators}
  </actuator>
</mujoco>
"""
