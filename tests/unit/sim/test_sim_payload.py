"""A payload change in motion: the state carries over and only the dynamics change."""

import mujoco
import numpy as np
import pytest

from dlfo.sim import InvalidCommandError, SimParams
from tests.unit.sim.conftest import make_robot

U = np.array([1.0, 1.0])  # wheel torques [N m]


def _driving(n: int = 10):
    robot = make_robot(world="empty")
    robot.reset(1.0, 2.0, 0.5)
    for _ in range(n):
        st = robot.step(U)
    return robot, st


def test_a_payload_change_in_motion_keeps_every_joint_position_and_velocity():
    robot, st = _driving()
    try:
        qpos, qvel, t = robot.data.qpos.copy(), robot.data.qvel.copy(), robot.time
        bare_mass, lidar = robot.total_mass_kg, robot.lidar_enabled
        st2 = robot.set_payload(8.0, (0.1, 0.0, 0.12))
        assert np.array_equal(robot.data.qpos, qpos) and np.array_equal(robot.data.qvel, qvel)
        assert robot.time == t and robot.lidar_enabled == lidar and robot.world.name == "empty"
        assert st.twist[0] > 0.2  # it was driving
        np.testing.assert_allclose(st2.twist, st.twist, rtol=0, atol=1e-12)
        np.testing.assert_allclose(st2.p, st.p, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(st2.wheel_speeds, st.wheel_speeds)
        assert robot.total_mass_kg == pytest.approx(bare_mass + 8.0, abs=1e-9)
        assert robot.params.robot.payload is not None and robot.params.robot.payload.mass_kg == 8.0
        st3 = robot.step(U)  # one step of the new dynamics: still driving, no jump
        assert abs(st3.twist[0] - st.twist[0]) < 0.05
    finally:
        robot.close()


def test_the_same_torques_accelerate_the_loaded_robot_less():
    bare, st_a = _driving()
    loaded, st_b = _driving()
    try:
        assert np.array_equal(st_a.twist, st_b.twist)
        loaded.set_payload(8.0, (0.1, 0.0, 0.12))
        a, b = st_a, st_b
        for _ in range(5):
            a, b = bare.step(U), loaded.step(U)
        dv_bare, dv_loaded = a.twist[0] - st_a.twist[0], b.twist[0] - st_b.twist[0]
        assert 0.0 < dv_loaded < 0.9 * dv_bare
    finally:
        bare.close()
        loaded.close()


def test_removing_the_payload_in_motion_restores_the_original_robot():
    bare, _ = _driving()
    robot, _ = _driving()
    try:
        mass0, body_mass0 = robot.total_mass_kg, robot.model.body_mass.copy()
        robot.set_payload(8.0, (0.1, 0.0, 0.12))
        st = robot.set_payload(0.0)
        assert robot.params.robot.payload is None
        assert robot.total_mass_kg == mass0 and np.array_equal(robot.model.body_mass, body_mass0)
        assert st.twist[0] > 0.2
        for _ in range(5):
            a, b = bare.step(U), robot.step(U)
        np.testing.assert_array_equal(b.p, a.p)  # the same model from the same state
        np.testing.assert_array_equal(b.twist, a.twist)
    finally:
        bare.close()
        robot.close()


@pytest.mark.parametrize(
    ("mass", "offset"), [(-1.0, (0.0, 0.0, 0.0)), (float("nan"), (0.0, 0.0, 0.0)), (3.0, (np.inf, 0.0, 0.0))]
)
def test_an_invalid_payload_is_refused_and_the_robot_is_unchanged(mass, offset):
    robot, st = _driving(3)
    try:
        with pytest.raises(InvalidCommandError, match="payload"):
            robot.set_payload(mass, offset)
        assert robot.params.robot.payload is None and np.array_equal(robot.state().twist, st.twist)
    finally:
        robot.close()


def test_a_payload_change_keeps_a_sweep_in_progress_and_the_world():
    params = SimParams()
    params = params.model_copy(update={"lidar": params.lidar.model_copy(update={"motion_skew": True})})
    robot = make_robot(params, world="warehouse")
    try:
        robot.reset(*robot.world.default_start)
        robot.step(U)
        robot.pop_sweeps()
        model_before = robot.model
        robot.set_payload(5.0, (0.0, 0.0, 0.1))
        assert robot.model is not model_before and robot.world.name == "warehouse"
        robot.step(U)
        sweeps = robot.pop_sweeps()
        assert len(sweeps) == 1 and np.isfinite(sweeps[0].points).any()
        assert mujoco.mj_name2id(robot.model, mujoco.mjtObj.mjOBJ_BODY, "world") == 0
    finally:
        robot.close()
