"""Constant models, the Jackal factories and the references."""

import math

import numpy as np
import pytest
from pydantic import ValidationError

from dlfo.control import models
from dlfo.control.errors import ControlInputError
from dlfo.control.references import (
    CircleReference,
    LemniscateReference,
    PoseGoal,
    WaypointTrajectory,
)
from dlfo.control.so3 import log
from dlfo.physics.terms import HamiltonianModelLike


def test_nominal_jackal_terms():
    m = models.nominal_control_model()
    assert isinstance(m, HamiltonianModelLike) and m.version == "nominal"
    T = m.terms(np.zeros(3), np.eye(3), np.zeros(6))
    assert np.allclose(np.diag(T.M), [16, 16, 16, 0.4, 0.4, 0.4])
    r, w, b = 0.098, 0.31, 0.1
    assert np.allclose(T.g[0], [1 / r, 1 / r]) and np.allclose(T.g[5], [-w / (2 * r), w / (2 * r)])
    assert np.allclose(T.g[1:5], 0)
    assert np.allclose(np.diag(T.D), [2 * b / r**2, 320, 320, 1, 1, 2 * b * (w / 2) ** 2 / r**2])
    assert np.all(T.dV_dp == 0) and np.all(T.dV_dR == 0)
    with pytest.raises(ValueError):
        T.M[0, 0] = 1.0  # read-only


def test_parametrised_and_heavy():
    prm = models.JackalTorqueParams(mass_kg=22, inertia_kgm2=(0.5, 0.5, 0.6),
                                    wheel_damping_nms=0.25)
    m = models.jackal_torque_model(prm)
    assert m.M[0, 0] == 22 and m.M[5, 5] == 0.6 and m.D[0, 0] == pytest.approx(0.5 / 0.098**2)
    assert models.heavy_jackal_model().M[0, 0] == 22
    with pytest.raises(ValidationError):
        models.JackalTorqueParams(mass=3)  # extra field
    with pytest.raises(ValidationError):
        models.JackalTorqueParams(mass_kg=-1)


def test_constant_model_validation():
    M, D, g = np.eye(6), np.zeros((6, 6)), np.zeros((6, 2))
    g[0, 0] = g[5, 1] = 1
    models.ConstantModel(M, D, g)
    with pytest.raises(ControlInputError):
        models.ConstantModel(-M, D, g)
    with pytest.raises(ControlInputError):
        models.ConstantModel(M, D, np.zeros((6, 2)))
    with pytest.raises(ControlInputError):
        models.ConstantModel(M[:3], D, g)
    bad = np.eye(6)
    bad[0, 1] = 1
    with pytest.raises(ControlInputError):
        models.ConstantModel(bad, D, g)


def _check_reference(ref, times):
    """Kinematic consistency: pdot = R v, Rdot = R hat(w), and the twist derivatives."""
    h = 1e-5
    for t in times:
        a, b, c = ref.sample(t - h), ref.sample(t), ref.sample(t + h)
        assert np.allclose((c.p - a.p) / (2 * h), b.R @ b.v, atol=1e-8)
        assert np.allclose(log(a.R.T @ c.R) / (2 * h), b.omega, atol=1e-8)
        assert np.allclose((c.v - a.v) / (2 * h), b.dv, atol=1e-7)
        assert np.allclose((c.omega - a.omega) / (2 * h), b.domega, atol=1e-7)


def test_circle_and_lemniscate_exact():
    circ = CircleReference()
    s = circ.sample(3.0)
    assert np.linalg.norm(s.p[:2]) == pytest.approx(2.0)
    assert s.v[0] == pytest.approx(2 * math.pi * 2 / 20)
    assert s.omega[2] == pytest.approx(2 * math.pi / 20)
    assert np.allclose(circ.sample(20.0).p, circ.sample(0.0).p, atol=1e-12)
    lem = LemniscateReference()
    s = lem.sample(7.3)
    x, y = s.p[:2]
    a = 2.0
    assert a**2 * y**2 == pytest.approx(x**2 * (a**2 - x**2), abs=1e-9)  # Gerono
    assert max(lem.sample(t).v[0] for t in np.linspace(0, 30, 301)) == pytest.approx(
        2 * 2 * math.pi / 30 * math.sqrt(2), rel=1e-6)
    _check_reference(circ, [0.1, 5.0, 13.0])
    _check_reference(lem, [0.1, 4.0, 11.0, 22.2])


def test_waypoint_trajectory_matches_circle():
    circ = CircleReference()
    ts = np.linspace(0, 20, 401)
    S = [circ.sample(t) for t in ts]
    wp = WaypointTrajectory(ts, [s.p[0] for s in S], [s.p[1] for s in S], [s.yaw for s in S])
    for t in (3.3, 10.0, 15.7):
        a, b = wp.sample(t), circ.sample(t)
        assert np.allclose(a.p, b.p, atol=1e-6) and np.allclose(a.R, b.R, atol=1e-6)
        assert np.allclose(a.v, b.v, atol=1e-4) and np.allclose(a.omega, b.omega, atol=1e-4)
        assert np.allclose(a.dv, b.dv, atol=1e-3)
    _check_reference(wp, [2.0, 9.9, 17.0])
    end = wp.sample(25.0)
    assert np.all(end.v == 0) and np.allclose(end.p, S[-1].p, atol=1e-9)
    with pytest.raises(ControlInputError):
        WaypointTrajectory([0, 0], [0, 1], [0, 1], [0, 0])


def test_pose_goal():
    g = PoseGoal(1.0, -2.0, 0.5)
    s = g.sample(123.0)
    assert g.kind == "pose" and np.allclose(s.p, [1, -2, 0]) and s.yaw == 0.5 and np.all(s.v == 0)
    with pytest.raises(ControlInputError):
        PoseGoal(float("nan"))
