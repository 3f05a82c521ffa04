"""Differential-drive kinematics (dlfo.physics.params): exact values on a Jackal's r, b."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dlfo.physics.params import (
    JACKAL_LEFT_WHEEL_JOINTS,
    JACKAL_RIGHT_WHEEL_JOINTS,
    JACKAL_TRACK_M,
    JACKAL_WHEEL_RADIUS_M,
    DiffDriveGeometry,
    twist_of_wheels,
    wheels_of_twist,
)

R, B = JACKAL_WHEEL_RADIUS_M, JACKAL_TRACK_M


def test_straight_line_turns_both_wheels_alike():
    left, right = wheels_of_twist(0.98, 0.0, R, B)
    assert left == pytest.approx(10.0, rel=1e-12) and right == pytest.approx(10.0, rel=1e-12)
    assert twist_of_wheels(10.0, 10.0, R, B) == pytest.approx((0.98, 0.0), abs=1e-12)


def test_pure_rotation_turns_the_wheels_opposite_at_omega_b_over_2r():
    """Turning on the spot at 1 rad/s: each contact point runs a circle of radius b / 2,
    so the wheels turn at -+ b / (2 r) = -+ 0.31 / 0.196 rad/s; left backwards (yaw left)."""
    left, right = wheels_of_twist(0.0, 1.0, R, B)
    assert right == pytest.approx(B / (2 * R), rel=1e-12) and left == pytest.approx(-right, rel=1e-12)
    v, w = twist_of_wheels(-1.0, 1.0, R, B)
    assert v == 0.0 and w == pytest.approx(2 * R / B, rel=1e-12)


def test_one_wheel_still_pivots_about_it():
    """Left wheel still: the base pivots about the left contact point, v = omega b / 2."""
    v, w = twist_of_wheels(0.0, 5.0, R, B)
    assert v == pytest.approx(w * B / 2, rel=1e-12) and w == pytest.approx(5.0 * R / B, rel=1e-12)


def test_round_trip_both_ways():
    rng = np.random.default_rng(4)
    for v, w, r, b in zip(rng.normal(size=20), rng.normal(size=20) * 3,
                          rng.uniform(0.05, 0.2, 20), rng.uniform(0.2, 0.6, 20), strict=True):
        assert twist_of_wheels(*wheels_of_twist(v, w, r, b), r, b) == pytest.approx((v, w), abs=1e-12)
        assert wheels_of_twist(*twist_of_wheels(v, w, r, b), r, b) == pytest.approx((v, w), abs=1e-12)


def test_geometry_uses_the_same_kinematics():
    g = DiffDriveGeometry()
    assert g.body_to_wheel(0.5, -0.7) == wheels_of_twist(0.5, -0.7, R, B)
    assert g.wheel_to_body(3.0, 4.5) == twist_of_wheels(3.0, 4.5, R, B)
    assert math.isclose(g.wheel_to_body(*g.body_to_wheel(0.3, 0.2))[1], 0.2, rel_tol=1e-12)


def test_jackal_wheel_joints_are_the_clearpath_names():
    assert JACKAL_LEFT_WHEEL_JOINTS == ("front_left_wheel_joint", "rear_left_wheel_joint")
    assert JACKAL_RIGHT_WHEEL_JOINTS == ("front_right_wheel_joint", "rear_right_wheel_joint")
