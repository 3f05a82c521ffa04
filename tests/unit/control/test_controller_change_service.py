"""The controller service reports a change of the robot's dynamics, in process: the stand-in
bus and plant of ``test_controller_guard_service`` (one tick per state, 20 Hz), the robot's
plant replaced mid-run by a heavier one while the controller tracks a 2 m circle on the
nominal model."""

from __future__ import annotations

import numpy as np

from dlfo.control.models import heavy_jackal_model
from dlfo.control.plant import PortHamiltonianPlant
from dlfo.wire import messages as m
from dlfo.wire import topics
from tests.unit.control.test_controller_guard_service import DT, Loop, weights

CHANGE_AT_S = 15.0


def _payload(loop: Loop) -> None:
    """The robot becomes the heavy Jackal (22 kg, 1.5x inertia, 2.5x wheel damping) as it drives."""
    old = loop.plant
    loop.plant = PortHamiltonianPlant(heavy_jackal_model(), dt=DT / 10)
    loop.plant.reset(old.p.copy(), old.R.copy(), old.zeta.copy())


def changes(loop: Loop) -> list[m.DynamicsChange]:
    return loop.bus.out.get(topics.MODEL_CHANGE.name, [])


def test_a_heavier_robot_is_reported_once_on_model_change():
    loop = Loop("controller.model=nominal")
    loop.run(int(CHANGE_AT_S / DT))
    assert not changes(loop) and loop.bus.info["dynamics_changes"] == 0
    _payload(loop)
    loop.run(int(20.0 / DT))
    (msg,) = changes(loop)
    since_s, at_s = msg.since_ns / 1e9, msg.stamp_ns / 1e9
    assert CHANGE_AT_S <= since_s <= CHANGE_AT_S + loop.ctl.cc.change.window_s
    assert at_s - CHANGE_AT_S <= 10.0
    assert msg.model_version == "nominal" and msg.source == "prediction"
    assert msg.error_m > loop.ctl.cc.change.rise_factor * msg.baseline_m and msg.baseline_m > 0
    (code, key, detail), = loop.codes("dynamics_changed")
    assert key == topics.MODEL_CHANGE.name and "nominal" in detail and "baseline" in detail
    assert loop.bus.info["dynamics_changes"] == 1 and loop.bus.info["dynamics_change_since_ns"] == msg.since_ns
    assert loop.ctl.version == "nominal"  # a model not pushed is only watched, never reverted


def test_no_change_is_reported_while_the_dynamics_stay_the_same():
    loop = Loop("controller.model=nominal")
    loop.run(int(40.0 / DT))
    assert not changes(loop) and not loop.codes("dynamics_changed")
    assert loop.ctl.swap.change.phase == "watching" and loop.bus.info["guard_error_m"] < 0.005


def test_a_model_taking_over_rearms_the_detector():
    loop = Loop()
    loop.run(int(CHANGE_AT_S / DT))
    assert loop.ctl.swap.change.phase == "watching"
    loop.send(topics.MODEL_WEIGHTS, weights(1))
    loop.run(2)
    assert loop.ctl.version == "v1" and loop.ctl.swap.change.phase == "baseline"
    loop.run(int(10.0 / DT))
    assert loop.ctl.swap.change.phase == "watching" and not changes(loop)
    _payload(loop)
    loop.run(int(20.0 / DT))
    assert [c.model_version for c in changes(loop)] == ["v1"] and not loop.codes("model_reverted")


def test_disabled_detection_reports_nothing():
    loop = Loop("controller.model=nominal", "controller.change.enabled=false")
    loop.run(int(CHANGE_AT_S / DT))
    _payload(loop)
    loop.run(int(20.0 / DT))
    assert not changes(loop) and loop.ctl.swap.change is None
    assert np.isfinite(loop.errors).all()
