"""Data sets from recordings: inputs come from what the robot applied, an unknown input is
masked (never zero-filled or held over), and training windows never cross one."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dlfo.geometry import yaw_to_quat
from dlfo.learning.dataset import Recording, build_trajectories
from dlfo.model.data import TrajectorySet
from dlfo.model.fitting import FitParams, make_batch
from dlfo.wire import messages as m

DT = 0.05
STEP = int(DT * 1e9)
N = 12
M_CORR = 4


def _state(stamp: int, x: float) -> m.RobotState:
    return m.RobotState(stamp_ns=stamp, position=np.array([x, 0.0, 0.0]), orientation=yaw_to_quat(0.0),
                        linear_velocity=np.array([0.1, 0.0, 0.0]))


def _recording(*, applied: bool, drop_inputs: tuple[int, ...] = ()) -> Recording:
    rec = Recording()
    t0 = 10**9
    rec.events = [m.TrajectoryEvent(stamp_ns=t0, event="start", index=0, steps=N, dt_s=DT,
                                    initial_state=_state(t0, 0.0)),
                  m.TrajectoryEvent(stamp_ns=t0 + N * STEP, event="end", index=0, steps=N, dt_s=DT)]
    rng = np.random.default_rng(0)
    for k in range(N):
        tk = t0 + k * STEP
        pts = rng.normal(size=(M_CORR, 3)).astype("<f4")
        rec.pairs.append(m.Correspondences(stamp_ns=tk + STEP, src=pts, dst=pts, requested=M_CORR,
                                           scan_stamps_ns=(tk, tk + STEP)))
        if k in drop_inputs:
            continue
        if applied:
            rec.applied.append(m.AppliedInput(stamp_ns=tk, left=1.0 + k, right=2.0 + k, dt_s=DT,
                                              state_after=_state(tk + STEP, 0.005 * (k + 1))))
        else:
            rec.commands.append(m.WheelCommand(stamp_ns=tk, left=1.0 + k, right=2.0 + k))
            rec.truth.append(_state(tk + STEP, 0.005 * (k + 1)))
    return rec


@pytest.mark.parametrize("applied", [True, False])
def test_complete_inputs_are_taken_exactly(applied):
    ts = build_trajectories(_recording(applied=applied), dt=DT, m_corr=M_CORR)
    assert ts.info["input_source"] == ("robot/applied" if applied else "cmd/wheels")
    np.testing.assert_array_equal(ts.u[0, :, 0], 1.0 + np.arange(N))
    assert ts.u_mask.all() and ts.mask.all()
    np.testing.assert_allclose(ts.states[0, 1:, 0], 0.005 * np.arange(1, N + 1))


@pytest.mark.parametrize("applied", [True, False])
def test_a_missing_input_is_masked_not_zero_filled_or_held(applied):
    ts = build_trajectories(_recording(applied=applied, drop_inputs=(4, 5)), dt=DT, m_corr=M_CORR)
    assert ts.info["intervals_missing_input"] == 2
    assert not ts.u_mask[0, 4] and not ts.u_mask[0, 5] and ts.u_mask[0, [3, 6]].all()
    assert not ts.mask[0, 4:6].any() and ts.mask[0, 6].all()  # its pairs are left out too
    assert ts.complete_truth() is None  # no metre figure from a trajectory with unknown inputs
    if applied:  # the truth rides with the applied input: it is missing there as well
        assert np.isnan(ts.states[0, 5:7]).all()


def test_training_windows_never_cross_an_unknown_input():
    D, n, P = 2, 20, 3
    u_mask = np.ones((D, n), bool)
    u_mask[0, 7] = False
    x0 = np.zeros((D, 18), np.float32)
    x0[:, 3:12] = np.eye(3).reshape(9)
    data = TrajectorySet(u=np.zeros((D, n, 2), np.float32), src=np.zeros((D, n, P, 3), np.float32),
                         dst=np.zeros((D, n, P, 3), np.float32), dt=DT, mask=np.ones((D, n, P), bool), x0=x0,
                         states=np.repeat(x0[:, None], n + 1, axis=1), u_mask=u_mask)
    full = make_batch(dataclasses.replace(data, u_mask=None), FitParams(window=5, stride=1, initial_state="true"))
    batch = make_batch(data, FitParams(window=5, stride=1, initial_state="true"))
    # windows of trajectory 0 starting at 3..7 contain interval 7: five windows fewer
    assert full.x0.shape[0] - batch.x0.shape[0] == 5
    roll = make_batch(data, FitParams(scheme="rollout"))
    assert roll.mask[0, :7].all() and not roll.mask[0, 7:].any() and roll.mask[1].all()


@pytest.mark.parametrize("applied", [True, False])
def test_dt_and_input_mode_come_from_the_data(applied):
    rec = _recording(applied=applied)
    rec.applied = [a.model_copy(update={"mode": "velocity"}) for a in rec.applied]
    rec.commands = [c.model_copy(update={"mode": "velocity"}) for c in rec.commands]
    ts = build_trajectories(rec, m_corr=M_CORR)  # no dt given: the start events carry it
    assert ts.dt == DT and ts.input_mode == "velocity"
    assert ts.select(slice(0, 1)).input_mode == "velocity"
    np.testing.assert_array_equal(ts.u[0, :, 0], 1.0 + np.arange(N))
    with pytest.raises(ValueError, match="control interval"):
        build_trajectories(Recording(), m_corr=M_CORR)


def test_training_builds_the_model_for_the_data_input_mode():
    from dlfo.config import DlfoConfig
    from dlfo.learning.train import data_config

    cfg = DlfoConfig()
    assert cfg.sim.input.mode == "torque"
    rec = _recording(applied=True)
    ts = build_trajectories(rec, m_corr=M_CORR)
    assert ts.input_mode == "torque" and data_config(cfg, ts) is cfg
    ts.input_mode = "velocity"
    assert data_config(cfg, ts).sim.input.mode == "velocity"


def test_the_command_registration_attached_is_the_input_when_no_applied_record():
    rec = _recording(applied=False)
    cmds = {c.stamp_ns: c for c in rec.commands}
    rec.pairs = [p.model_copy(update={"command": cmds[p.scan_stamps_ns[0]].as_array() + 10.0})
                 if k % 2 == 0 else p for k, p in enumerate(rec.pairs)]
    ts = build_trajectories(rec, m_corr=M_CORR)
    expected = 1.0 + np.arange(N) + np.where(np.arange(N) % 2 == 0, 10.0, 0.0)
    np.testing.assert_array_equal(ts.u[0, :, 0], expected)  # attached where present, else by stamp
    assert ts.u_mask.all()


def test_interval_command_rule():
    from dlfo.learning.dataset import interval_command

    stamps = np.array([0, STEP, 2 * STEP + STEP // 5], np.int64)
    assert interval_command(stamps, STEP, DT) == 1
    assert interval_command(stamps, 2 * STEP, DT) == 2  # sent within the first quarter
    assert interval_command(stamps, 4 * STEP, DT) is None  # only one held over from earlier
