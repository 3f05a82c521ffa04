"""A payload change keeps the robot where it stands and makes it heavier."""

import numpy as np

from dlfo.sim import SimParams, SimRobot
from dlfo.sim.robot import rebuild_with_payload


def test_payload_rebuild_keeps_the_pose_and_slows_the_robot():
    params = SimParams()
    robot = SimRobot(params, world="empty", seed=0)
    st = robot.reset(1.0, 2.0, 0.5)
    for _ in range(5):
        st = robot.step(np.array([1.0, 1.0]))
    loaded, p2, st2 = rebuild_with_payload(robot, params, 8.0, (0.1, 0.0, 0.12), seed=0)
    try:
        assert p2.robot.payload is not None and p2.robot.payload.mass_kg == 8.0
        np.testing.assert_allclose(st2.p[:2], st.p[:2], atol=2e-3)
        assert abs(st2.yaw - st.yaw) < 1e-3 and np.allclose(st2.twist, 0.0, atol=1e-6)
        bare = SimRobot(params, world="empty", seed=0)
        a, b = bare.reset(0.0, 0.0, 0.0), loaded.reset(0.0, 0.0, 0.0)
        for _ in range(10):
            a, b = bare.step(np.array([1.0, 1.0])), loaded.step(np.array([1.0, 1.0]))
        bare.close()
        assert b.twist[0] < a.twist[0]  # the same torque accelerates 8 kg more less
    finally:
        loaded.close()
