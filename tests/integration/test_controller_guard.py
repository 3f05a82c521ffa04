"""The controller's guarded hot-swap in closed loop with the simulated robot over the bus
(lockstep clock, nominal robot, circle tracking): a good push is taken, a finite, stable but
sign-inverted model is refused before it commands, and one taken while the controller was
inactive is reverted at activation; the robot stays on the reference throughout."""

from __future__ import annotations

import hashlib
import subprocess
import threading
import time

import numpy as np
import pytest

from dlfo.control.references import CircleReference
from dlfo.runtime.bus import Bus
from dlfo.wire import messages as m
from dlfo.wire import topics
from tests.conftest import dlfo_argv, set_args, stop_process, wait_for

pytestmark = [pytest.mark.integration, pytest.mark.slow]

RADIUS_M, PERIOD_S = 2.0, 20.0
#: The robot must stay this close to the reference [m].
MAX_TRACKING_ERROR_M = 0.30
#: A wrong model must be refused or reverted this soon after it arrives / is activated [s]
#: (the check itself, loading the model and 26 short rollouts, takes a few hundred ms on an
#: idle 2-core host; 1.36 s was seen under a full test run on a busy one). That it never
#: commands the robot is asserted apart, whatever the time.
MAX_REACTION_S = 3.0


def _procs(bus_sets, model: str = "latest"):
    sim = subprocess.Popen(
        dlfo_argv("run", "sim_robot",
                  *set_args(bus_sets + ["sim.clock=lockstep", "sim.nominal=true", "sim.world=empty"])),
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    ctl = subprocess.Popen(
        dlfo_argv("run", "controller", *set_args(bus_sets + ["controller.trigger=state", f"controller.model={model}"])),
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    return sim, ctl


def _weights(version: int, negate_gain: bool = False) -> m.ModelWeights:
    """The untrained learned model (``dlfo.config.factories.build_model`` of the default config: equal
    to the nominal), published as the learner does; ``negate_gain`` flips the input gain
    g -> -g through its residual parameters: finite weights, the same damping, stable
    rollouts and finite terms, so only the guard can stop it."""
    import torch

    from dlfo.config import load_config
    from dlfo.config.factories import build_model
    from dlfo.model import check_stability, fingerprint, save_weights

    model = build_model(load_config(None, []))
    if negate_gain:
        with torch.no_grad():  # g = g_bar + raw * (row scale) on rows v_x, w_z
            model.gain_term.raw.copy_(-2.0 * torch.sign(model.gain_term.nominal[[0, 5]]).reshape(-1))
        assert torch.allclose(model.gain(), -model.gain_term.nominal)
    assert check_stability(model, 0.05).ok
    blob = save_weights(model)
    return m.ModelWeights(version=version, sha256=hashlib.sha256(blob).hexdigest(), architecture=fingerprint(model),
                          metrics={"heldout_obs_loss": 0.0}, blob=np.frombuffer(blob, np.uint8))


class Watch:
    """Everything the test looks at, stamped with the wall clock on arrival."""

    def __init__(self, bus: Bus):
        self.lock = threading.Lock()
        self.states: list[m.RobotState] = []
        self.cmds: list[m.WheelCommand] = []
        self.status: list[m.ControllerStatus] = []
        self.diags: list[tuple[float, m.Diagnostic]] = []
        self.info: dict = {}
        bus.subscribe(topics.STATE_TRUTH, self._add(self.states))
        bus.subscribe(topics.CMD_WHEELS, self._add(self.cmds))
        bus.subscribe(topics.CONTROLLER_STATUS, self._add(self.status))
        bus.subscribe(topics.DIAGNOSTICS, lambda d: self.diags.append((time.monotonic(), d)))
        bus.subscribe(topics.status_topic("controller"), lambda s: self.info.update(s.info))
        self.sim = bus.publisher(topics.SIM_COMMAND)
        self.ref = bus.publisher(topics.REFERENCE)
        self.ctl = bus.publisher(topics.CONTROLLER_COMMAND)
        self.weights = bus.publisher(topics.MODEL_WEIGHTS)

    def _add(self, into: list):
        def cb(msg):
            with self.lock:
                into.append(msg)
        return cb

    def diag(self, code: str, version: int):
        for t, d in self.diags:
            if d.code == code and d.source == "controller" and f"v{version}" in d.detail:
                return t, d
        return None

    def restart_on_the_circle(self, before_resume=lambda: None) -> int:
        """Pause, put the robot on the circle's start, (re)set the reference, resume;
        returns the index of the first state of the new run."""
        start = CircleReference(radius_m=RADIUS_M, period_s=PERIOD_S).sample(0.0)
        self.sim.put(m.SimCommand(action="pause"))
        self.sim.put(m.SimCommand(action="reset", pose=(float(start.p[0]), float(start.p[1]), float(start.yaw))))
        time.sleep(0.3)
        before_resume()
        self.ref.put(m.ReferenceTrajectory(kind="circle", samples=np.zeros((0, 4)),
                                           params={"radius_m": RADIUS_M, "period_s": PERIOD_S}))
        time.sleep(0.3)
        with self.lock:
            first = len(self.states)
        self.sim.put(m.SimCommand(action="resume"))
        return first

    def wait_states(self, first: int, n: int) -> None:
        wait_for(lambda: len(self.states) >= first + n, 60, what=f"{n} states")

    def tracking_errors(self, first: int, last: int) -> np.ndarray:
        """Distance to the circle of states[first:last] (the reference starts at states[first])."""
        ref = CircleReference(radius_m=RADIUS_M, period_s=PERIOD_S)
        with self.lock:
            run = self.states[first:last]
        t0 = run[0].stamp_ns
        return np.array([np.linalg.norm(s.position[:2] - ref.sample((s.stamp_ns - t0) / 1e9).p[:2]) for s in run])


@pytest.mark.exclusive  # the guard's reaction time is bounded
@pytest.mark.timeout(240)
def test_guard_takes_a_good_model_refuses_a_wrong_one_and_reverts_one_taken_while_idle(bus_cfg, bus_sets):
    good, wrong, wrong_idle = _weights(1), _weights(2, negate_gain=True), _weights(3, negate_gain=True)
    sim, ctl = _procs(bus_sets)
    try:
        with Bus(bus_cfg.bus, "learner") as bus:
            w = Watch(bus)
            wait_for(lambda: w.states and w.cmds, 30, what="closed loop running")
            time.sleep(0.5)

            # -- tracking on the nominal model; a good push is taken by the guard
            first = w.restart_on_the_circle()
            w.wait_states(first, 80)
            w.weights.put(good)
            wait_for(lambda: any(s.model_version == "v1" for s in w.status), 30, what="the good model in use")
            assert w.diag("model_refused", 1) is None and w.diag("model_reverted", 1) is None

            # -- a sign-inverted model pushed while driving: refused, never commands
            with w.lock:
                n = len(w.states)
            t_push = time.monotonic()
            w.weights.put(wrong)
            hit = wait_for(lambda: w.diag("model_refused", 2), 20, what="refusal of v2")
            refused_after_s = hit[0] - t_push
            assert "weights v2 not taken" in hit[1].detail and "v1 kept" in hit[1].detail, hit[1].detail
            w.wait_states(n, 100)
            with w.lock:
                last = len(w.states)
            errors_1 = w.tracking_errors(first, last)

            # -- a wrong model pushed while the controller is inactive is taken at once ...
            w.ctl.put(m.ControllerCommand(action="deactivate"))
            time.sleep(0.3)

            def push_while_inactive():
                w.weights.put(wrong_idle)
                wait_for(lambda: w.info.get("model_accepted") == "v3", 20, what="v3 taken while inactive")

            t_activate: list[float] = []

            def activate():
                push_while_inactive()
                t_activate.append(time.monotonic())
                w.ctl.put(m.ControllerCommand(action="activate"))

            # ... and judged on the driving so far when the controller is activated again
            second = w.restart_on_the_circle(before_resume=activate)
            hit = wait_for(lambda: w.diag("model_reverted", 3), 20, what="revert of v3")
            reverted_after_s = hit[0] - t_activate[0]
            assert hit[1].detail.startswith("model v3 reverted to v1"), hit[1].detail
            w.wait_states(second, 200)
            with w.lock:
                last2 = len(w.states)
                cmds = list(w.cmds)
                status = list(w.status)
            errors_2 = w.tracking_errors(second, last2)
            wait_for(lambda: w.info.get("reverted_from") == "v3", 5, what="reverted_from in the status")
            info = dict(w.info)
    finally:
        stop_process(ctl)
        stop_process(sim)

    versions = {c.model_version for c in cmds}
    assert "v2" not in versions and "v3" not in versions, versions  # neither ever commanded
    assert versions <= {"nominal", "v1"}
    assert status[-1].model_version == "v1"
    assert info["model_version"] == "v1" and info["model_refused"] == "v3"
    assert refused_after_s < MAX_REACTION_S, f"refusal took {refused_after_s:.2f} s"
    assert reverted_after_s < MAX_REACTION_S, f"revert took {reverted_after_s:.2f} s"
    assert errors_1.max() < MAX_TRACKING_ERROR_M, f"{errors_1.max():.3f} m off the circle before the idle push"
    assert errors_2.max() < MAX_TRACKING_ERROR_M, f"{errors_2.max():.3f} m off the circle after activation"
    print(f"refused after {refused_after_s * 1e3:.0f} ms, reverted {reverted_after_s * 1e3:.0f} ms after "
          f"activation; max tracking error {errors_1.max() * 100:.1f} cm / {errors_2.max() * 100:.1f} cm")
