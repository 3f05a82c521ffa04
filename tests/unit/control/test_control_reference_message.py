"""A published ``reference/trajectory`` is built as the configured reference is
(:func:`dlfo.config.factories.reference_from_message`), with the config's defaults."""

from __future__ import annotations

import numpy as np
import pytest

from dlfo.config.factories import reference_from_config, reference_from_message
from dlfo.config.sections import ReferenceSection
from dlfo.control.references import CircleReference, LemniscateReference, PoseGoal, WaypointTrajectory
from dlfo.wire import messages as m


def msg(kind: str, samples=None, **params) -> m.ReferenceTrajectory:
    return m.ReferenceTrajectory(kind=kind, samples=np.zeros((0, 4)) if samples is None else samples,
                                 params=params)


@pytest.mark.parametrize("kind", ["circle", "lemniscate"])
def test_missing_params_take_the_configured_defaults(kind):
    ref = reference_from_message(msg(kind))
    configured = reference_from_config(ReferenceSection(kind=kind))
    assert type(ref) is type(configured) is (CircleReference if kind == "circle" else LemniscateReference)
    assert ref.period_s == configured.period_s == ReferenceSection().period_s
    for t in (0.0, 3.7, 11.0):
        assert np.allclose(ref.sample(t).p, configured.sample(t).p)


def test_params_and_centre_are_taken():
    ref = reference_from_message(msg("lemniscate", a_m=1.5, period_s=40.0, cx=1.0, cy=-2.0))
    assert ref.a_m == 1.5 and ref.period_s == 40.0 and np.allclose(ref.center, [1.0, -2.0])


def test_pose_and_waypoints():
    pose = reference_from_message(msg("pose", [[0.0, 1.0, 2.0, 0.5]]))
    goal = pose.sample(0.0)
    assert isinstance(pose, PoseGoal) and np.allclose(goal.p, [1.0, 2.0, 0.0]) and goal.yaw == 0.5
    way = reference_from_message(msg("waypoints", [[0.0, 0.0, 0.0, 0.0], [1.0, 1.0, 0.0, 0.0]]))
    assert isinstance(way, WaypointTrajectory)


@pytest.mark.parametrize("bad, says", [
    (msg("circle", radius_m=-1.0), "circle reference: radius_m"),
    (msg("lemniscate", period_s=0.0), "lemniscate reference: period_s"),
    (msg("pose", [[0.0, 1.0, 2.0, 0.0]] * 2), "exactly one sample"),
    (msg("waypoints", [[1.0, 0, 0, 0], [1.0, 1, 0, 0]]), "increasing times"),
])
def test_a_bad_reference_is_a_clear_value_error(bad, says):
    with pytest.raises(ValueError, match=says):
        reference_from_message(bad)
