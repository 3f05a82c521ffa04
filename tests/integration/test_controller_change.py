"""The controller reports a change of the robot's dynamics over the bus: the simulated robot
(lockstep clock, nominal parameters, no LiDAR) tracks a lemniscate under the controller
pinned to the nominal model, then gets a 16 kg payload (twice its mass); the controller
publishes ``model/change``. No learner. A lemniscate, not a circle: its speed varies, and a
mass shows in the prediction error only under acceleration (on a steady circle the wheel
damping alone sets the motion)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from dlfo.runtime.bus import Bus
from dlfo.wire import messages as m
from dlfo.wire import topics
from tests.conftest import stop_process, wait_for
from tests.integration.test_controller_guard import PERIOD_S, _procs

pytestmark = [pytest.mark.integration, pytest.mark.slow]

PAYLOAD_KG = 16.0
#: Seconds of tracking (robot time) before the payload, and the most the report may take after.
BEFORE_S, REPORT_WITHIN_S = 15.0, 15.0


def _start_lemniscate(bus: Bus, states: list[m.RobotState]) -> tuple[float, object]:
    """Wait for the closed loop, switch the LiDAR off, send the lemniscate and track it for
    ``BEFORE_S`` of robot time; returns (its start [s], the simulator's command publisher)."""
    sim_cmd, ref = bus.publisher(topics.SIM_COMMAND), bus.publisher(topics.REFERENCE)
    wait_for(lambda: states, 30, what="closed loop running")
    sim_cmd.put(m.SimCommand(action="set_lidar", lidar=False))
    ref.put(m.ReferenceTrajectory(kind="lemniscate", samples=np.zeros((0, 4)),
                                  params={"a_m": 2.0, "period_s": PERIOD_S}))
    t0 = states[-1].stamp_ns / 1e9
    wait_for(lambda: states[-1].stamp_ns / 1e9 - t0 >= BEFORE_S, 60, what="tracking before the change")
    return t0, sim_cmd


@pytest.mark.timeout(120)
def test_a_payload_is_reported_on_model_change(bus_cfg, bus_sets):
    sim, ctl = _procs(bus_sets + ["controller.change.min_error_m=0.001"], model="nominal")
    try:
        with Bus(bus_cfg.bus, "operator") as bus:
            lock = threading.Lock()
            states: list[m.RobotState] = []
            changes: list[m.DynamicsChange] = []
            diags: list[m.Diagnostic] = []
            bus.subscribe(topics.STATE_TRUTH, lambda s: (lock.acquire(), states.append(s), lock.release()))
            bus.subscribe(topics.MODEL_CHANGE, changes.append)
            bus.subscribe(topics.DIAGNOSTICS, diags.append)
            info: list[tuple[float, dict]] = []
            bus.subscribe(topics.status_topic("controller"),
                          lambda s: info.append((states[-1].stamp_ns / 1e9 if states else 0.0, dict(s.info))))
            _, sim_cmd = _start_lemniscate(bus, states)
            assert not changes, changes
            t_payload = states[-1].stamp_ns / 1e9
            sim_cmd.put(m.SimCommand(action="set_payload", payload_mass_kg=PAYLOAD_KG))
            wait_for(lambda: changes or states[-1].stamp_ns / 1e9 - t_payload > REPORT_WITHIN_S, 60,
                     what="a report after the payload")
            errors = [(round(t - t_payload, 1), i.get("guard_error_m")) for t, i in info]
            assert changes, f"no model/change within {REPORT_WITHIN_S} s of the payload; guard errors {errors}"
            c = changes[0]
            assert c.model_version == "nominal" and c.source == "prediction" and c.error_m > c.baseline_m
            assert c.since_ns / 1e9 >= t_payload - 1.0 and c.stamp_ns / 1e9 - t_payload <= REPORT_WITHIN_S
            assert any(d.code == "dynamics_changed" and d.source == "controller" for d in diags)
    finally:
        stop_process(ctl)
        stop_process(sim)


#: A 1 s push: about 40 % of the robot's weight, sideways (world y) while it tracks.
PUSH_N, PUSH_S, QUIET_S = (0.0, 60.0), 1.0, 20.0


@pytest.mark.timeout(120)
def test_a_one_second_push_is_no_change(bus_cfg, bus_sets):
    """The same detector settings that report the payload above see a 1 s push knock the
    robot off its path and recover: no ``model/change`` (nothing for the learner to adapt to)."""
    sim, ctl = _procs(bus_sets + ["controller.change.min_error_m=0.001"], model="nominal")
    try:
        with Bus(bus_cfg.bus, "operator") as bus:
            states: list[m.RobotState] = []
            changes: list[m.DynamicsChange] = []
            bus.subscribe(topics.STATE_TRUTH, states.append)
            bus.subscribe(topics.MODEL_CHANGE, changes.append)
            guard: list[tuple[float, float]] = []  # (t [s], the guard's prediction error [m])
            bus.subscribe(topics.status_topic("controller"), lambda s: guard.append(
                (states[-1].stamp_ns / 1e9 if states else 0.0, float(s.info.get("guard_error_m") or 0.0))))
            tracking: list[tuple[float, float]] = []  # (t [s], the controller's position error [m])
            bus.subscribe(topics.CONTROLLER_STATUS, lambda c: tracking.append((c.stamp_ns / 1e9, c.position_error_m)))
            t0, sim_cmd = _start_lemniscate(bus, states)
            t_push = states[-1].stamp_ns / 1e9
            sim_cmd.put(m.SimCommand(action="push", push_force_n=PUSH_N, push_duration_s=PUSH_S))
            wait_for(lambda: states[-1].stamp_ns / 1e9 - t_push >= QUIET_S, 60, what="tracking after the push")
    finally:
        stop_process(ctl)
        stop_process(sim)
    before = [e for t, e in tracking if t0 + 5.0 <= t < t_push]
    after = [e for t, e in tracking if t_push <= t < t_push + 3.0]
    # the push knocked the robot well off its path ...
    assert max(after) > 3 * max(before) and max(after) > 0.02, (max(before), max(after))
    # ... the guard's prediction error saw it ...
    g_before = [g for t, g in guard if t0 + 5.0 <= t < t_push]
    g_after = [g for t, g in guard if t >= t_push]  # the status comes every 0.2 s of wall time
    assert g_before and g_after, (len(g_before), len(g_after))
    assert max(g_after) > 2 * max(np.median(g_before), 1e-4), (g_before, g_after)
    # ... and it is not taken for a change of the robot's dynamics
    assert changes == [], changes
