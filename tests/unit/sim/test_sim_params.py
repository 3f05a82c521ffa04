"""Parameter models: validation, true-vs-nominal defaults, mass properties vs MuJoCo."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from pydantic import ValidationError

from dlfo.physics.params import JACKAL_MASS_KG, JACKAL_TRACK_M, JACKAL_WHEEL_RADIUS_M
from dlfo.sim.mjcf import BASE_BODY, build_mjcf
from dlfo.sim.params import (
    ChassisParams,
    LidarParams,
    PayloadParams,
    PhysicsParams,
    RobotParams,
    SimParams,
    mass_properties,
    nominal_sim_params,
)
from dlfo.sim.world import make_world


def compiled_mass_properties(params: SimParams) -> tuple[float, np.ndarray]:
    """Total mass and (3, 3) inertia about the base origin, from the compiled MuJoCo model."""
    m = mujoco.MjModel.from_xml_string(build_mjcf(params, make_world("empty")))
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    base = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, BASE_BODY)
    origin, r_wb = d.xpos[base], d.xmat[base].reshape(3, 3)
    total, inertia = 0.0, np.zeros((3, 3))
    for b in range(1, m.nbody):
        rot = r_wb.T @ d.ximat[b].reshape(3, 3)
        i_com = rot @ np.diag(m.body_inertia[b]) @ rot.T
        off = r_wb.T @ (d.xipos[b] - origin)
        mass = float(m.body_mass[b])
        inertia += i_com + mass * (off @ off * np.eye(3) - np.outer(off, off))
        total += mass
    return total, inertia


def test_defaults_differ_from_nominal() -> None:
    true, nominal = SimParams(), nominal_sim_params()
    assert mass_properties(true)[0] == pytest.approx(22.0)
    assert mass_properties(nominal)[0] == pytest.approx(JACKAL_MASS_KG)
    assert true.robot.wheels.damping == pytest.approx(0.25)
    assert nominal.robot.wheels.damping == pytest.approx(0.1)
    assert true.robot.wheels.radius_m == JACKAL_WHEEL_RADIUS_M
    assert true.robot.wheels.track_m == JACKAL_TRACK_M


@pytest.mark.parametrize(
    "params",
    [
        SimParams(),
        nominal_sim_params(),
        SimParams(
            robot=RobotParams(payload=PayloadParams(mass_kg=4.0, offset_m=(0.12, -0.03, 0.15))),
            lidar=LidarParams(translation_m=(0.1, 0.05, 0.3)),
        ),
    ],
)
def test_mass_properties_match_compiled_model(params: SimParams) -> None:
    mass, _, inertia = mass_properties(params)
    m_mj, i_mj = compiled_mass_properties(params)
    assert m_mj == pytest.approx(mass, rel=1e-9)
    np.testing.assert_allclose(i_mj, inertia, atol=1e-7)


def test_nominal_inertia_is_isotropic() -> None:
    _, i_mj = compiled_mass_properties(nominal_sim_params())
    np.testing.assert_allclose(i_mj, 0.4 * np.eye(3), atol=1e-7)


def test_payload_raises_mass() -> None:
    p = SimParams(robot=RobotParams(payload=PayloadParams(mass_kg=5.0)))
    assert compiled_mass_properties(p)[0] == pytest.approx(27.0)


def test_extra_fields_forbidden() -> None:
    with pytest.raises(ValidationError):
        SimParams(robot=RobotParams(chassis=ChassisParams(mas_kg=3.0)))  # type: ignore[call-arg]
    with pytest.raises(ValidationError):
        SimParams(unknown=1)  # type: ignore[call-arg]


def test_control_period_must_be_whole_steps() -> None:
    assert PhysicsParams().n_substeps == 25
    with pytest.raises(ValidationError):
        PhysicsParams(timestep_s=0.003, control_period_s=0.05)


def test_chassis_must_fit_between_wheels() -> None:
    with pytest.raises(ValidationError):
        RobotParams(chassis=ChassisParams(size_m=(0.4, 0.30, 0.1)))


def test_lidar_ranges_validated() -> None:
    with pytest.raises(ValidationError):
        LidarParams(min_range_m=5.0, max_range_m=1.0)
    with pytest.raises(ValidationError):
        LidarParams(dropout_prob=1.5)
