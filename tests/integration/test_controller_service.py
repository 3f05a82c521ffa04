"""The controller in closed loop with the simulated robot over the bus (lockstep clock):
pose stabilisation from the five reference starts, circle and lemniscate tracking, model
hot-swap, refusal of corrupted pushes, and safety on stale state."""

from __future__ import annotations

import hashlib
import queue
import subprocess
import time

import numpy as np
import pytest

from dlfo.control.references import CircleReference, LemniscateReference
from dlfo.geometry import quat_to_matrix, yaw_of_matrix
from dlfo.runtime.bus import Bus
from dlfo.wire import messages as m
from dlfo.wire import topics
from tests.conftest import dlfo_argv, set_args, stop_process, wait_for

# one worker runs the module, so that its tests share one launched loop (make test: --dist loadgroup)
pytestmark = [pytest.mark.integration, pytest.mark.slow, pytest.mark.xdist_group("controller_service")]

STARTS = [(-5, -5, 60), (-5, 5, 45), (5, -5, -120), (5, -5, 120), (6, 0, 90)]
DT = 0.05


def _procs(bus_sets, *controller_sets):
    sim = subprocess.Popen(
        dlfo_argv("run", "sim_robot",
                  *set_args(bus_sets + ["sim.clock=lockstep", "sim.nominal=true", "sim.world=empty"])),
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    ctl = subprocess.Popen(
        dlfo_argv("run", "controller", *set_args(bus_sets + ["controller.trigger=state", *controller_sets])),
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    return sim, ctl


class Experiment:
    def __init__(self, bus):
        self.states: queue.Queue = queue.Queue()
        self.cmds: list = []
        self.status: list = []
        self.diags: list = []
        bus.subscribe(topics.STATE_TRUTH, self.states.put)
        bus.subscribe(topics.CMD_WHEELS, self.cmds.append)
        bus.subscribe(topics.CONTROLLER_STATUS, self.status.append)
        bus.subscribe(topics.DIAGNOSTICS, self.diags.append)
        self.sim = bus.publisher(topics.SIM_COMMAND)
        self.ref = bus.publisher(topics.REFERENCE)

    def wait_running(self, timeout_s: float = 30.0):
        """The closed loop runs: a state arrives (a loop left paused by an earlier test
        publishes one when reset)."""
        if not self.states.empty():
            return
        try:
            wait_for(lambda: not self.states.empty(), 3.0, what="closed loop running")
        except TimeoutError:
            self.sim.put(m.SimCommand(action="reset", pose=(0.0, 0.0, 0.0)))
            wait_for(lambda: not self.states.empty(), timeout_s, what="closed loop running")

    def run(self, start, reference: m.ReferenceTrajectory, steps: int):
        """Pause, place the robot, set the reference, resume; return the next `steps` states."""
        self.sim.put(m.SimCommand(action="pause"))
        self.sim.put(m.SimCommand(action="reset", pose=start))
        time.sleep(0.3)
        self.ref.put(reference)
        time.sleep(0.3)
        while not self.states.empty():
            self.states.get_nowait()
        self.sim.put(m.SimCommand(action="resume"))
        out = []
        while len(out) < steps:
            s = self.states.get(timeout=15)
            out.append(s)
        return out


@pytest.fixture(scope="module")
def nominal_loop(module_bus_sets):
    """One lockstep simulator and nominal-model controller for the tests that only drive
    references and observe (each places the robot itself); yields the bus config."""
    from dlfo.config import load_config

    sim, ctl = _procs(module_bus_sets, "controller.model=nominal")
    try:
        yield load_config(None, module_bus_sets)
    finally:
        stop_process(ctl)
        stop_process(sim)


def _xy_yaw(states):
    xy = np.array([s.position[:2] for s in states])
    yaw = np.array([yaw_of_matrix(quat_to_matrix(s.orientation)) for s in states])
    return xy, yaw


@pytest.mark.timeout(240)
def test_pose_stabilisation_from_the_five_reference_starts(nominal_loop):
    results = []
    with Bus(nominal_loop.bus, "experiment") as bus:
        ex = Experiment(bus)
        ex.wait_running()
        goal = m.ReferenceTrajectory(kind="pose", samples=[[0.0, 0.0, 0.0, 0.0]])
        for x, y, yaw in STARTS:
            states = ex.run((x, y, np.deg2rad(yaw)), goal, steps=int(30 / DT))
            xy, yaws = _xy_yaw(states)
            dist = np.linalg.norm(xy, axis=1)
            near = np.argmax(dist < 0.5)
            rebound = float(np.max(dist[near:] - np.minimum.accumulate(dist[near:])))
            results.append((dist[-1], abs(np.rad2deg(yaws[-1])), rebound))
    for (x, y, yaw), (d, e_yaw, rebound) in zip(STARTS, results, strict=False):
        assert d < 0.01, f"start {(x, y, yaw)}: {d * 100:.2f} cm from the goal after 30 s"
        assert e_yaw < 2.0, f"start {(x, y, yaw)}: {e_yaw:.2f} deg yaw error"
        assert rebound < 0.05, f"start {(x, y, yaw)}: rebound {rebound:.3f} m"


@pytest.mark.timeout(240)
@pytest.mark.parametrize("kind", ["circle", "lemniscate"])
def test_tracking_rmse_after_the_first_period(nominal_loop, kind):
    if kind == "circle":
        ref_obj, params, period = (CircleReference(radius_m=2.0, period_s=20.0),
                                   {"radius_m": 2.0, "period_s": 20.0}, 20.0)
    else:
        ref_obj, params, period = LemniscateReference(a_m=2.0, period_s=30.0), {"a_m": 2.0, "period_s": 30.0}, 30.0
    s0 = ref_obj.sample(0.0)
    start = (float(s0.p[0]), float(s0.p[1]), float(s0.yaw))
    with Bus(nominal_loop.bus, "experiment") as bus:
        ex = Experiment(bus)
        ex.wait_running()
        msg = m.ReferenceTrajectory(kind=kind, samples=np.zeros((0, 4)), params=params)
        states = ex.run(start, msg, steps=int(2 * period / DT))
    t0 = states[0].stamp_ns
    errs = []
    for s in states:
        t = (s.stamp_ns - t0) / 1e9
        if t >= period:
            errs.append(np.linalg.norm(s.position[:2] - ref_obj.sample(t).p[:2]))
    rmse = float(np.sqrt(np.mean(np.square(errs))))
    assert rmse < 0.03, f"{kind}: position RMSE {rmse * 100:.2f} cm after the first period"


def _weights_message(version, tamper=None):
    from dlfo.model import PortHamiltonianSE3, fingerprint, make_nominal, save_weights

    model = PortHamiltonianSE3(make_nominal())
    blob = save_weights(model)
    sha = hashlib.sha256(blob).hexdigest()
    arch = fingerprint(model)
    if tamper == "bytes":
        blob = blob[:-16] + b"\x00" * 16
    if tamper == "garbage":
        blob = b"not safetensors at all" * 10
        sha = hashlib.sha256(blob).hexdigest()
    return m.ModelWeights(version=version, sha256=sha, architecture=arch,
                          blob=np.frombuffer(blob, np.uint8))


@pytest.mark.timeout(180)
def test_weights_push_swaps_without_a_missed_tick_and_corrupt_pushes_are_refused(bus_cfg, bus_sets):
    sim, ctl = _procs(bus_sets, "controller.model=latest")
    try:
        with Bus(bus_cfg.bus, "learner") as bus:
            ex = Experiment(bus)
            weights = bus.publisher(topics.MODEL_WEIGHTS)
            wait_for(lambda: not ex.states.empty(), 30, what="closed loop running")
            ex.run((-3.0, 2.0, 0.5), m.ReferenceTrajectory(kind="pose", samples=[[0, 0, 0, 0]]), steps=40)
            weights.put(_weights_message(1, tamper="bytes"))
            weights.put(_weights_message(2, tamper="garbage"))
            wait_for(lambda: sum(d.code == "model_refused" for d in ex.diags) >= 1, 20, what="refusal")
            weights.put(_weights_message(5))
            wait_for(lambda: any(s.model_version == "v5" for s in ex.status), 90, what="swap to v5")
            n = len(ex.cmds)
            wait_for(lambda: len(ex.cmds) > n + 40, 30, what="commands after the swap")
            weights.put(_weights_message(4))  # older than the one in use
            wait_for(lambda: any("not newer" in d.detail for d in ex.diags), 20, what="older refused")
            cmds = list(ex.cmds)
    finally:
        stop_process(ctl)
        stop_process(sim)
    versions = [c.model_version for c in cmds]
    i = versions.index("v5")
    # controller.model=latest starts on the nominal model and drives on it until the push,
    # then on the push only (the tampered, garbage and older pushes never drive)
    assert set(versions[:i]) == {"nominal"} and set(versions[i:]) == {"v5"}, sorted(set(versions))
    # one command per simulator step across the swap: commands the controller sent one
    # after the other (consecutive sequence numbers) are one step apart, none missing
    window = cmds[i - 20 : i + 20]
    stamps = np.array([c.stamp_ns for c in window]) / 1e9
    seqs = np.array([c.seq for c in window])
    gaps, consecutive = np.diff(stamps), np.diff(seqs) == 1
    assert np.all(np.abs(gaps[consecutive & (gaps > 0)] - DT) < 1e-6), (gaps, np.diff(seqs))
    # this observer may lose one on the way (the command class drops rather than queues), not more
    assert np.sum(consecutive & (gaps > 0)) >= 37, (gaps, np.diff(seqs))
    # the pushed model equals the nominal one, so the command stream is smooth across it
    u = np.array([[c.left, c.right] for c in cmds[i - 5 : i + 5]])
    assert np.max(np.abs(np.diff(u, axis=0))) < 2.0
    codes = [d.detail for d in ex.diags if d.code == "model_refused"]
    # the refusal names the push and why: a digest that does not match (v1), or bytes that
    # are no checkpoint (v2); one refusal per interval goes out, so either may be the one seen
    assert any(("weights v1" in c and "sha256" in c) or ("weights v2" in c and "checkpoint" in c) for c in codes), codes
