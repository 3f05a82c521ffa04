"""The payload-change scenario (``dlfo demo --scenario payload-change``): adaptation while tracking.

After the demo's evaluation, the robot tracks one reference (``demo.evaluation``'s
adaptation reference, the lemniscate by default) on the newest learned model
(``controller.model=latest``) in the ``arena`` world, with the LiDAR on, and never stops:

1. ``settle_s`` of tracking, then ``before_s`` measured (the pre-change RMSE);
2. a payload is added (``demo.adaptation.payload_*``, the simulator's ``set_payload``, in
   motion); the controller's guard sees its model's prediction error rise and reports a
   change (``model/change``); the learner trains on the closed-loop driving since it
   (``learner.adapt``) and pushes models; the controller judges and swaps them in;
3. after ``after_s`` the payload is removed, and the same happens again for ``after_s``.

Then the nominal and the oracle (the true robot with the payload) track the same reference
with the payload on (pinned, ``settle_s`` + ``before_s``); without it the evaluation's own
figures stand. Per change :class:`~dlfo.apps.report.AdaptationPhase` gives the RMSE before,
over the first ``window_s`` after, the driving until the RMSE over a sliding ``window_s`` is
back within ``check_recovered_over_before_max`` of the pre-change RMSE, the adapted RMSE
(the last ``window_s`` before the next change), when the change was reported, and each push
and swap. Times are simulated seconds from the start of the tracking.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from dlfo.apps.report import AdaptationPhase, AdaptationResult, DemoReport
from dlfo.config import DlfoConfig
from dlfo.runtime.bus import Bus
from dlfo.wire import messages as m
from dlfo.wire import topics

#: The world of the scenario: the LiDAR sees structure all along the references.
ADAPTATION_WORLD = "arena"


def position_errors(states: list[m.RobotState], ref_obj: Any) -> tuple[np.ndarray, np.ndarray]:
    """(t [s] from the first state, position error [m] against ``ref_obj`` at t), (K,) each."""
    t = (np.array([s.stamp_ns for s in states], np.int64) - states[0].stamp_ns) / 1e9
    xy = np.array([s.position[:2] for s in states])
    ref_xy = np.array([ref_obj.sample(float(ti)).p[:2] for ti in t])
    return t, np.linalg.norm(xy - ref_xy, axis=1)


def rmse(t: np.ndarray, err: np.ndarray, t0: float, t1: float) -> float:
    """RMS of ``err`` over ``t0 <= t < t1`` [s]; NaN when no sample falls there."""
    sel = (t >= t0) & (t < t1)
    return float(np.sqrt(np.mean(err[sel] ** 2))) if sel.any() else float("nan")


def recovery_s(t: np.ndarray, err: np.ndarray, t_change: float, t_end: float, window_s: float,
               threshold_m: float) -> float | None:
    """Driving after ``t_change`` [s] until the RMSE over the preceding ``window_s`` is at most
    ``threshold_m`` (the end of the first such window), before ``t_end``; None if never.
    The windows' RMSE of :func:`rmse` (``tk - window_s <= t < tk``), from running sums."""
    ends = t[(t >= t_change + window_s) & (t <= t_end)]
    if ends.size == 0:
        return None
    sq = np.concatenate(([0.0], np.cumsum(err**2)))
    lo, hi = np.searchsorted(t, ends - window_s, "left"), np.searchsorted(t, ends, "left")
    n = hi - lo
    ok = (n > 0) & (np.sqrt((sq[hi] - sq[lo]) / np.maximum(n, 1)) <= threshold_m)
    return float(ends[np.argmax(ok)] - t_change) if ok.any() else None


def run_rmse_m(states: list[m.RobotState], ref_obj: Any, settle_s: float, measure_s: float) -> float:
    """Position RMSE [m] of one run against ``ref_obj`` over ``settle_s <= t < settle_s + measure_s``."""
    t, err = position_errors(states, ref_obj)
    return rmse(t, err, settle_s, settle_s + measure_s)


def payload_change(ex: Any, cfg: DlfoConfig, bus: Bus, stop: threading.Event, say: Any,
                   report: DemoReport, plan: Any, clouds: bool = False) -> AdaptationResult:
    """Run the scenario (see the module docstring) on the demo's :class:`~dlfo.apps.demo.Experiment`
    ``ex`` with the evaluation's ``plan`` (:func:`dlfo.apps.demo.plan_evaluation`);
    ``report``: the evaluation's, whose nominal and oracle figures stand for the robot
    without the payload."""
    sc = cfg.demo.adaptation
    name = plan.adaptation
    tp = plan.tracking[name]
    dt = cfg.sim.physics.control_period_s
    changes: list[tuple[int, m.DynamicsChange]] = []
    t0_ns: list[int] = []
    bus.subscribe(topics.MODEL_CHANGE, lambda c: changes.append((c.stamp_ns, c)))
    t_add = sc.settle_s + sc.before_s
    t_remove = t_add + sc.after_s
    t_end = t_remove + sc.after_s
    k_add, k_remove, steps = (int(round(x / dt)) for x in (t_add, t_remove, t_end))
    marks: dict[str, int] = {}  # change -> how many pushes had arrived by then
    swaps: list[tuple[float, str]] = []
    add = m.SimCommand(action="set_payload", payload_mass_kg=sc.payload_mass_kg, payload_offset_m=sc.payload_offset_m)
    remove = m.SimCommand(action="set_payload", payload_mass_kg=0.0)

    def on_state(k: int, s: m.RobotState) -> None:
        if k == 0:
            t0_ns.append(s.stamp_ns)
        version = ex.ctl_status[-1].model_version if ex.ctl_status else ""
        if not swaps or swaps[-1][1] != version:
            swaps.append(((s.stamp_ns - t0_ns[0]) / 1e9, version))
        if k == k_add:
            ex.sim.put(ex.stamped(add.model_copy()))
            marks["payload added"] = len(ex.weights)
            say(f"adaptation: payload of {sc.payload_mass_kg:g} kg added at {t_add:.0f} s, tracking on")
        elif k == k_remove:
            ex.sim.put(ex.stamped(remove.model_copy()))
            marks["payload removed"] = len(ex.weights)
            say(f"adaptation: payload removed at {t_remove:.0f} s, tracking on")
        if stop.is_set():
            raise InterruptedError("stopped")

    ex.phase("adapt", name)
    ex.sim.put(ex.stamped(m.SimCommand(action="set_world", world=ADAPTATION_WORLD)))
    ex.sim.put(ex.stamped(m.SimCommand(action="set_lidar", lidar=True)))
    time.sleep(0.5)
    say(f"adaptation: tracking the {name} for {t_end:.0f} s of driving; the payload changes twice")
    states, _ = ex.episode(tp.start, tp.message, steps, "latest", on_state=on_state)
    t, err = position_errors(states, tp.ref)
    pushes_all = [w.version for w in ex.weights]

    # the nominal and the oracle with the payload on, pinned, on the same reference
    ex.phase("evaluate", "adaptation baselines")
    ex.sim.put(ex.stamped(add.model_copy()))
    pinned: dict[str, float] = {}
    n_pinned = int(round((sc.settle_s + sc.before_s) / dt))
    for label, select in (("nominal", m.ControllerCommand(action="select_model", model="nominal")),
                          ("oracle", m.ControllerCommand(action="select_model", model="oracle",
                                                         payload_mass_kg=sc.payload_mass_kg,
                                                         payload_offset_m=sc.payload_offset_m))):
        if label not in cfg.demo.models:
            continue
        run, _ = ex.episode(tp.start, tp.message, n_pinned, label, select=select)
        pinned[label] = run_rmse_m(run, tp.ref, sc.settle_s, sc.before_s)
    ex.sim.put(ex.stamped(remove.model_copy()))
    ex.sim.put(ex.stamped(m.SimCommand(action="set_world", world=cfg.demo.evaluation_world)))
    ex.sim.put(ex.stamped(m.SimCommand(action="set_lidar", lidar=clouds)))
    without = (report.tracking or {}).get(name, {})

    phases = []
    bounds = [("payload added", t_add, t_remove), ("payload removed", t_remove, t_end)]
    for change, tc, t_next in bounds:
        before = rmse(t, err, tc - sc.before_s, tc)
        reported = [(stamp - t0_ns[0]) / 1e9 - tc for stamp, c in changes
                    if (stamp - t0_ns[0]) / 1e9 >= tc and (stamp - t0_ns[0]) / 1e9 < t_next]
        with_payload = change == "payload added"
        base = pinned if with_payload else {k: v.rmse_pos_m for k, v in without.items()}
        n0 = marks.get(change, len(pushes_all))
        n1 = marks.get("payload removed", len(pushes_all)) if with_payload else len(pushes_all)
        phases.append(AdaptationPhase(
            change=change, t_change_s=tc, rmse_before_m=before,
            rmse_first_window_m=rmse(t, err, tc, tc + sc.window_s),
            recover_s=recovery_s(t, err, tc, t_next, sc.window_s, sc.check_recovered_over_before_max * before),
            rmse_adapted_m=rmse(t, err, t_next - sc.window_s, t_next),
            detected_s=reported[0] if reported else None, pushes=pushes_all[n0:n1],
            swaps=[[ts, v] for ts, v in swaps if tc <= ts < t_next],
            nominal_m=base.get("nominal"), oracle_m=base.get("oracle")))
    return AdaptationResult(reference=name, phases=phases,
                            series={"t": t[::4].round(3).tolist(), "err_m": err[::4].round(6).tolist()})

