"""The hot-swap guard (dlfo.control.guard): the live window's (state, command) pairing,
the takeover comparison, the revert checks and the tracking bound, on closed-loop data of
a port-Hamiltonian plant."""

from __future__ import annotations

import numpy as np
import pytest

from dlfo.control import CircleReference, IdaPbcController, IdaPbcParams
from dlfo.control.guard import GuardParams, LiveWindow, ModelGuard, TrackingMonitor
from dlfo.control.models import (
    ConstantModel,
    JackalTorqueParams,
    heavy_jackal_model,
    jackal_torque_model,
    nominal_control_model,
)
from dlfo.control.plant import PortHamiltonianPlant
from dlfo.control.so3 import rot_z

DT = 0.05


def _negated_gain(model: ConstantModel) -> ConstantModel:
    return ConstantModel(model.M, model.D, -model.g, version="negated-g")


def _drive(guard: ModelGuard, plant_model: ConstantModel, steps: int, controller_model=None,
           start=None, t0: float = 0.0):
    """Track a circle on the plant with IDA-PBC; feed the guard's window as the controller
    does (state, then the command sent for it). Returns the last plant state."""
    ref = CircleReference(radius_m=2.0, period_s=20.0)
    law = IdaPbcController(controller_model or nominal_control_model(),
                           IdaPbcParams(input_limit=10.0))
    plant = PortHamiltonianPlant(plant_model, dt=DT / 10)
    s0 = ref.sample(0.0)
    p, R, z = start if start is not None else (s0.p, s0.R, np.zeros(6))
    plant.reset(p[None], R[None], z[None])
    for k in range(steps):
        t = k * DT
        guard.window.add_state(t0 + t, plant.p[0], plant.R[0], plant.zeta[0])
        u = law.compute(t, plant.p[0], plant.R[0], plant.zeta[0], ref).u
        guard.window.note_command(u)
        plant.step(u[None], 10)
    return plant.p[0].copy(), plant.R[0].copy(), plant.zeta[0].copy()


def _guard(**kw) -> ModelGuard:
    return ModelGuard(GuardParams(dynamics=kw.pop("dynamics", "full"), **kw), DT)


# -- the window ---------------------------------------------------------------------------
def _moving_state(k: int, v: float = 0.5):
    return k * DT, np.array([k * DT * v, 0.0, 0.0]), np.eye(3), np.array([v, 0, 0, 0, 0, 0.0])


def test_window_pairs_each_state_with_the_command_sent_after_it():
    w = LiveWindow(10, DT)
    for k in range(5):
        w.add_state(*_moving_state(k))
        if k < 4:
            w.note_command([k, -k])
    d = w.snapshot()
    assert len(d) == 5 and w.intervals == 4
    np.testing.assert_array_equal(d.u[:4], [[k, -k] for k in range(4)])
    assert np.isnan(d.u[4]).all()  # the newest state's interval is not over yet


def test_window_breaks_chains_at_a_jump_a_gap_and_time_running_backwards():
    w = LiveWindow(20, DT)
    t, p, R, z = _moving_state(0)
    seq = [(t, p, R, z)]
    seq.append((DT, p + [0.025, 0, 0], R, z))              # continuous
    seq.append((2 * DT, p + [2.0, 1.0, 0], R, z))          # teleported
    seq.append((3 * DT, p + [2.025, 1.0, 0], R, z))        # continuous
    seq.append((7 * DT, p + [2.125, 1.0, 0], R, z))        # 4 periods later
    seq.append((8 * DT, p + [2.15, 1.0, 0], R, z))         # continuous
    seq.append((1 * DT, p + [2.175, 1.0, 0], R, z))        # time went back (a restarted clock)
    for s in seq:
        w.add_state(*s)
        w.note_command([1.0, 1.0])
    ok = ~np.isnan(w.snapshot().u[:, 0])
    np.testing.assert_array_equal(ok, [True, False, True, False, True, False, False])
    assert w.jumps == 3


def test_window_holds_a_command_for_one_interval_without_a_new_one():
    w = LiveWindow(10, DT)
    w.add_state(*_moving_state(0))
    w.note_command([1.0, 2.0])
    w.add_state(*_moving_state(1))  # no command for this one: the robot holds [1, 2]
    w.add_state(*_moving_state(2))  # ... but not twice
    w.add_state(*_moving_state(3))
    u = w.snapshot().u
    np.testing.assert_array_equal(u[0], [1.0, 2.0])
    np.testing.assert_array_equal(u[1], [1.0, 2.0])
    assert np.isnan(u[2]).all()


def test_window_keeps_the_driving_through_a_long_stop():
    guard = _guard()
    p, R, _ = _drive(guard, nominal_control_model(), 80)
    before = guard.score(nominal_control_model())
    for k in range(400):  # 20 s standing still: 7 windows of 3 s
        guard.window.add_state(80 * DT + k * DT, p, R, np.zeros(6))
        guard.window.note_command([0.0, 0.0])
    after = guard.score(nominal_control_model())
    # the rollouts over the driving are all still there, and the plant's own model
    # predicts them to rounding, as before the stop
    assert before.error_m is not None and before.rollouts >= guard.params.min_rollouts
    assert after.rollouts == before.rollouts and after.moving >= guard.params.min_moving_samples
    assert after.error_m is not None and after.error_m < 1e-6


# -- takeover -----------------------------------------------------------------------------
def test_takeover_accepts_an_equal_model_and_refuses_wrong_ones():
    guard = _guard()
    _drive(guard, nominal_control_model(), 100)
    nominal = nominal_control_model()
    same = ConstantModel(nominal.M, nominal.D, nominal.g, version="copy")
    v = guard.compare(same, nominal)
    assert v.decision == "accept" and v.error_m < 1e-9
    assert v.error_m == pytest.approx(v.other_error_m)
    v = guard.compare(_negated_gain(nominal), nominal)
    assert v.decision == "refuse" and v.error_m > 0.05, v.detail
    # five times the mass predicts steady circling as well as the true mass; the start
    # from rest tells them apart
    five = jackal_torque_model(JackalTorqueParams(mass_kg=80.0, inertia_kgm2=2.0),
                               version="mass x5")
    assert guard.compare(five, nominal).decision == "accept"
    guard = _guard()
    _drive(guard, nominal_control_model(), 50)
    assert guard.compare(five, nominal).decision == "refuse"
    # and the other way round: the true model replaces a wrong one in use
    assert guard.compare(nominal, _negated_gain(nominal)).decision == "accept"


def test_takeover_waits_for_motion_and_for_enough_rollouts():
    guard = _guard()
    nominal = nominal_control_model()
    for k in range(100):  # at rest: nothing to compare
        guard.window.add_state(k * DT, np.zeros(3), np.eye(3), np.zeros(6))
        guard.window.note_command([0.0, 0.0])
    assert guard.compare(_negated_gain(nominal), nominal).decision == "wait"
    _drive(guard, nominal, 15, t0=10.0)  # 0.75 s: not yet 8 rollouts of 0.5 s
    assert guard.compare(_negated_gain(nominal), nominal).decision == "wait"
    _drive(guard, nominal, 60, t0=20.0)
    assert guard.compare(_negated_gain(nominal), nominal).decision == "refuse"


def test_planar_scores_put_the_true_model_first_for_every_model_kind():
    import torch

    from dlfo.model import HamiltonianAdapter, PortHamiltonianSE3, make_nominal

    guard = _guard(dynamics="planar")
    heavy = heavy_jackal_model()
    _drive(guard, heavy, 100)  # the robot is the heavy one; the controller uses the nominal model
    # (the plant slips sideways a little on its lateral damping: the no-slip prediction of
    # its own terms is off by millimetres)
    learned_nominal = HamiltonianAdapter(
        PortHamiltonianSE3(make_nominal(), dtype=torch.float64), "v1")
    scores = {name: guard.score(model).error_m for name, model in
              {"truth": heavy, "nominal": nominal_control_model(), "learned": learned_nominal,
               "negated": _negated_gain(nominal_control_model())}.items()}
    assert scores["truth"] < 1e-2 < scores["nominal"] < scores["negated"], scores
    assert scores["learned"] == pytest.approx(scores["nominal"], rel=1e-5)
    assert guard.compare(heavy, nominal_control_model()).decision == "accept"
    assert guard.compare(nominal_control_model(), heavy).decision == "refuse"


def test_the_simulators_true_model_is_scored_too():
    from dlfo.sim.params import nominal_sim_params
    from dlfo.sim.truth import TrueDiffDriveModel

    truth = TrueDiffDriveModel(nominal_sim_params())
    guard = _guard(dynamics="planar")
    _drive(guard, nominal_control_model(), 100)
    assert guard.score(truth).error_m < guard.score(_negated_gain(nominal_control_model())).error_m


# -- reverting ----------------------------------------------------------------------------
def test_check_reverts_only_a_model_that_its_fallback_beats():
    guard = _guard()
    nominal = nominal_control_model()
    _drive(guard, nominal, 100)
    bad = _negated_gain(nominal)
    v = guard.check(bad, nominal)
    assert v.decision == "revert" and "fallback" in v.detail
    assert guard.check(bad, _negated_gain(nominal)).decision == "keep"  # nothing better to go to
    assert guard.check(nominal, bad).decision == "keep"


def test_early_check_reverts_a_sign_inverted_gain_after_two_intervals():
    guard = _guard(dynamics="planar")
    nominal = nominal_control_model()
    bad = _negated_gain(nominal)
    _drive(guard, nominal, 2, controller_model=bad)
    assert guard.check(bad, nominal).decision == "wait"
    assert guard.check(bad, nominal, early=True).decision == "wait"  # one interval only
    guard = _guard(dynamics="planar")
    _drive(guard, nominal, 3, controller_model=bad)
    v = guard.check(bad, nominal, early=True)
    assert v.decision == "revert", v.detail
    guard = _guard(dynamics="planar")
    _drive(guard, nominal, 3)
    assert guard.check(nominal, bad, early=True).decision == "keep"


def test_tracking_monitor_measures_growth_above_the_best_error():
    mon = TrackingMonitor(0.2)
    assert not any(mon.exceeded(e) for e in (3.0, 2.0, 1.0, 0.5, 0.6, 0.65))  # approaching a goal
    assert mon.exceeded(0.71)
    mon.reset()
    assert not mon.exceeded(0.71) and not mon.exceeded(float("nan"))


def test_guard_settings_are_part_of_the_controller_config():
    from dlfo.config import load_config

    cfg = load_config(None, ["controller.guard.window_s=2.0",
                             "controller.guard.max_tracking_error_m=0.1"])
    g = cfg.controller.guard
    assert (g.window_s, g.max_tracking_error_m, g.enabled, g.dynamics) == (2.0, 0.1, True, "planar")
    guard = ModelGuard(g, DT)
    assert guard.horizon == 10 and guard.window.capacity == 41
    with pytest.raises(ValueError):
        load_config(None, ["controller.guard.no_such_key=1"])


def test_check_cost_is_small():
    import time

    guard = _guard(dynamics="planar")
    _drive(guard, nominal_control_model(), 100)
    model = nominal_control_model()
    guard.check(model, model)
    t0 = time.perf_counter()
    for _ in range(20):
        guard.check(model, model)
    assert (time.perf_counter() - t0) / 20 < 0.02  # ~1 ms on a desktop core


def test_rollout_start_shapes():
    guard = _guard()
    start = (np.array([1.0, 0, 0]), rot_z(0.3), np.zeros(6))
    _drive(guard, nominal_control_model(), 61, start=start)
    d = guard.window.snapshot()
    starts = guard.rollout_starts(d)
    assert starts[-1] == len(d) - 1 - guard.horizon and np.all(np.diff(starts) == 2)
