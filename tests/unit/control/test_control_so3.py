"""SO(3) maps against exact answers."""

import math

import numpy as np
import pytest

from dlfo.control import so3
from dlfo.control.errors import ControlInputError


def _rz(a):
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1.0]])


def _rx(a):
    return np.array([[1.0, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])


def test_hat_vee_cross():
    rng = np.random.default_rng(1)
    w, x = rng.normal(size=(2, 3))
    assert np.allclose(so3.hat(w) @ x, np.cross(w, x), atol=1e-15)
    assert np.allclose(so3.vee(so3.hat(w)), w, atol=0)
    assert np.allclose(so3.hat(w), -so3.hat(w).T)
    a, b = rng.normal(size=(2, 5, 4, 3))
    assert np.allclose(so3.cross(a, b), np.cross(a, b), atol=1e-14)


@pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-7, 1e-4, 0.3, math.pi / 2, 2.5,
                                   math.pi - 1e-3, math.pi - 1e-7, math.pi - 1e-12])
def test_exp_log_exact_about_z_and_x(angle):
    assert np.allclose(so3.exp(np.array([0, 0, angle])), _rz(angle), atol=1e-15)
    assert np.allclose(so3.exp(np.array([angle, 0, 0])), _rx(angle), atol=1e-15)
    w = so3.log(_rz(angle))
    assert np.allclose(w, [0, 0, angle], atol=2e-15, rtol=1e-12)
    w = so3.log(_rx(-angle))
    assert np.allclose(w, [-angle, 0, 0], atol=2e-15, rtol=1e-12)


def test_log_at_pi_tie_break_and_axis():
    assert np.allclose(so3.log(_rz(math.pi)), [0, 0, math.pi], atol=1e-15)
    assert np.allclose(so3.log(_rz(-math.pi)), [0, 0, math.pi], atol=1e-15)
    axis = np.array([1.0, -2.0, 0.5]) / np.linalg.norm([1.0, -2.0, 0.5])
    R = so3.exp(math.pi * axis)
    w = so3.log(R)
    assert abs(np.linalg.norm(w) - math.pi) < 1e-12
    assert np.allclose(np.abs(w / math.pi), np.abs(axis), atol=1e-7)
    assert np.allclose(so3.exp(w), R, atol=1e-12)
    # Just below pi the sign of the axis is still recovered.
    w = so3.log(so3.exp((math.pi - 1e-9) * axis))
    assert np.allclose(w, (math.pi - 1e-9) * axis, atol=1e-8)


def test_exp_log_roundtrip_random():
    rng = np.random.default_rng(2)
    for _ in range(300):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        w = axis * rng.uniform(0, math.pi - 1e-6)
        R = so3.exp(w)
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-14)
        assert abs(np.linalg.det(R) - 1.0) < 1e-14
        assert np.allclose(so3.log(R), w, atol=1e-9)


def test_project_and_yaw():
    rng = np.random.default_rng(3)
    R = so3.exp(rng.normal(size=3))
    Rn = so3.project_to_so3(R + 1e-4 * rng.normal(size=(3, 3)))
    assert np.allclose(Rn.T @ Rn, np.eye(3), atol=1e-14) and np.linalg.det(Rn) > 0
    assert np.allclose(so3.project_to_so3(np.stack([R, R])), np.stack([R, R]), atol=1e-13)
    assert so3.yaw_of(_rz(2.0)) == pytest.approx(2.0, abs=1e-15)
    assert so3.wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)


def test_bad_shapes_raise():
    with pytest.raises(ControlInputError):
        so3.log(np.eye(2))
    with pytest.raises(ControlInputError):
        so3.exp(np.zeros(4))
