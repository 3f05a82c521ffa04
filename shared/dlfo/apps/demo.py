"""``dlfo demo``: the whole pipeline in simulation, as separate processes, end to end.

1. ``launch``: a Zenoh router and every service as its own process under the launcher:
   sim_robot (off-nominal true robot, lockstep clock), lidar_ingest, registration,
   learner, controller (inactive until the evaluation) and the recorder;
2. ``collect``: D persistently exciting trajectories are driven over the bus while the
   learner trains on the correspondences as they arrive and pushes models; the
   controller verifies and takes each push live (reported by model version);
3. ``learn``: once registration has caught up, the demo waits for the learner's model
   trained on all trajectories;
4. ``evaluate``: with the same gains, pose stabilisation from each start and tracking of
   each reference of ``demo.evaluation`` (by default five starts, a circle and a
   lemniscate; see :func:`plan_evaluation`), each with the nominal, the learned and
   (where the simulator knows it) the true-parameter model;
5. ``report``: ``out/<run>/report.json`` (every metric, the config, versions, seeds, the
   identifiable quantities M^-1 g and M^-1 D of the learned, nominal and true model, the
   checks), ``report.md`` with plots, and ``run.mcap`` (see below).

The recording: the demo announces each phase on ``run/phase`` (``collect``, ``learn``,
``evaluate``, ``report``; the payload-change scenario collects and evaluates again) and
the recorder keeps what its rules for the phase say (``recorder.phases``): by default
everything while collecting and, during
the evaluation on an open floor, no raw sweeps and every 20th filtered scan
(``--record-clouds`` keeps them all). Everything the demo publishes (references,
experiment commands, phases) is stamped in simulation time, the clock of the whole run.

The checks (limits in the ``demo`` section, see :func:`evaluate_checks`): the learned
model's tracking RMSE at most ``check_learned_over_nominal_max`` of the nominal's on every
reference, learned-model stabilisation within ``check_stabilization_dist_m`` and
``check_stabilization_yaw_deg`` from every start, the published model's held-out 2 s
open-loop error (metres, from true states) at most ``check_heldout_pos_err_m``, and no
phase stopped with an error. ``dlfo demo`` exits 0 when all pass, 1 otherwise.

``--scenario payload-change`` adds a payload to the robot after the first evaluation and
shows tracking before the change, right after it, and once the learner's new model is in
use.
"""

from __future__ import annotations

import argparse
import logging
import platform
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from dlfo.apps import REPO_ROOT
from dlfo.apps.collect import Collector, make_plans
from dlfo.apps.report import (
    AdaptationResult,
    Check,
    CheckResults,
    CollectResult,
    DemoReport,
    HeldoutError,
    LearningResult,
    ModelInfo,
    StabilisationResult,
    StabilisationRun,
    TimingSegment,
    TrackingResult,
    as_report,
)
from dlfo.config import DlfoConfig, dump_config, validate_tree
from dlfo.config.presets import apply_overlay, preset_overlay
from dlfo.config.sections import DemoSection, EvaluationSection, TrackedReferenceSection
from dlfo.geometry import quat_to_matrix, yaw_of_matrix
from dlfo.learning import metrics as metric_names
from dlfo.runtime.bus import Bus
from dlfo.runtime.launcher import Launcher, Profile, RouterSpec, load_profile
from dlfo.runtime.netutil import free_port, wait_endpoint
from dlfo.runtime.service import install_stop_handlers, setup_logging
from dlfo.wire import messages as m
from dlfo.wire import topics

log = logging.getLogger("dlfo.apps.demo")

#: Waits of the hand-over when the controller did not acknowledge it [s].
HANDOVER_FALLBACK_S = 0.4
#: A reset state within this of the requested position is the robot placed [m] (the
#: robot settles on its wheels first).
PLACED_TOL_M = 0.05
#: The default evaluation's stabilisation starts (x [m], y [m], yaw [deg]), as
#: ``demo.evaluation.stabilization.starts`` holds them unless configured.
STARTS_DEG = list(EvaluationSection().stabilization.starts)
#: The default evaluation's tracked references, by name (``demo.evaluation.tracking``).
REFERENCE_NAMES = list(EvaluationSection().tracking)
SERVICES = ["recorder", "sim_robot", "lidar_ingest", "registration", "learner", "controller"]
#: ``--robot ros2``: the stand-in Jackal (a ROS 2 node, not on the bus) behind the ROS 2 bridge.
ROS2_SERVICES = [s if s != "sim_robot" else "ros2_bridge" for s in SERVICES]


class DemoError(RuntimeError):
    """A phase of the demo could not complete."""


def demo_config(cfg: DlfoConfig, args: argparse.Namespace, endpoint: str, run_dir: Path) -> DlfoConfig:
    """The demo's effective config: the user's, with the settings the demo needs."""
    tree = cfg.model_dump(mode="json")
    tree["bus"]["connect"] = [endpoint]
    # the services' status (the learner's rounds, the simulator's stage times) 4 times a second
    tree["bus"]["status_period_s"] = min(tree["bus"]["status_period_s"], 0.25)
    tree["sim"]["clock"] = "lockstep"
    tree["lidar_ingest"]["lossless"] = True
    tree["registration"]["lossless"] = True
    tree["controller"].update(trigger="state", model="latest", autostart=False, model_dir=str(run_dir))
    tree["learner"]["checkpoint_dir"] = str(run_dir / "learner")
    # One core for the learner, one for the rest; training rounds slow the lockstep loop,
    # which is not a loss of state.
    tree["learner"]["threads"] = 1
    tree["collect"]["state_timeout_s"] = max(tree["collect"]["state_timeout_s"], 10.0)
    if getattr(args, "record_clouds", False):
        evaluate = tree["recorder"]["phases"].setdefault("evaluate", {"classes": {}, "topics": {}})
        evaluate["topics"].update({"lidar/points": {"payload": "all"}, "lidar/scan": {"view": "all"}})
    if getattr(args, "scenario", "default") == "payload-change":
        # The sliding window forgets the robot as it was once the new data fill it.
        tree["learner"]["max_trajectories"] = tree["collect"]["trajectories"]
    if getattr(args, "paper", False):
        apply_overlay(tree, preset_overlay("paper"))
    if getattr(args, "robot", "sim") == "ros2":
        from dlfo_services.ros2_bridge.standin import demo_tree

        demo_tree(tree)
    return validate_tree(tree)


def _run_dir(cfg: DlfoConfig) -> Path:
    name = cfg.demo.run_name or datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    path = Path(cfg.demo.output_dir) / name
    path.mkdir(parents=True, exist_ok=True)
    return path


#: The demo's services (``deploy/profiles/demo.yaml``).
DEMO_PROFILE = REPO_ROOT / "deploy" / "profiles" / "demo.yaml"


def _profile(run_dir: Path, endpoint: str, robot: str = "sim") -> Profile:
    """The demo profile with this run's router endpoint and recording; with ``robot="ros2"``
    the ROS 2 bridge and the stand-in Jackal replace the simulated robot."""
    profile = load_profile(DEMO_PROFILE)
    specs = [s for s in profile.services if robot == "sim" or s.service != "sim_robot"]
    for spec in specs:
        if spec.service == "recorder":
            spec.set.append(f"recorder.output={run_dir / 'run.mcap'}")
    if robot == "ros2":  # the stand-in reads the run's effective config, written before the launch
        from dlfo_services.ros2_bridge.standin import demo_services

        specs += demo_services(str(run_dir / "config.yaml"))
    return profile.model_copy(update={"router": RouterSpec(listen=[endpoint]), "services": specs})


def _wait_router(endpoint: str, timeout_s: float) -> None:
    if not wait_endpoint(endpoint, timeout_s):
        raise DemoError("the router did not come up")


class Experiment:
    """The demo's own bus client: drives collection and evaluation episodes."""

    def __init__(self, bus: Bus, cfg: DlfoConfig, services: list[str] = SERVICES) -> None:
        self.bus, self.cfg = bus, cfg
        self.statuses: dict[str, m.ServiceStatus] = {}  # the newest status of each service
        self.states: queue.Queue[m.RobotState] = queue.Queue()
        self.sim_ns = 0  # newest simulation stamp seen: the clock of everything the demo sends
        self.weights: list[m.ModelWeights] = []
        self.ctl_status: list[m.ControllerStatus] = []
        self.pairs = 0
        self.episode_versions: list[str] = []
        for name in services:
            bus.subscribe(topics.status_topic(name), self._on_service_status)
        bus.subscribe(topics.STATE_TRUTH, self._on_state)
        self.weights_t = 0.0  # when the newest model arrived [s, monotonic]
        bus.subscribe(topics.MODEL_WEIGHTS, self._on_weights)
        bus.subscribe(topics.CONTROLLER_STATUS, self._on_status)
        bus.subscribe(topics.REGISTRATION_PAIRS, self._on_pair)
        self.sim = bus.publisher(topics.SIM_COMMAND)
        self.ref = bus.publisher(topics.REFERENCE)
        self.ctl = bus.publisher(topics.CONTROLLER_COMMAND)
        self.phase_pub = bus.publisher(topics.RUN_PHASE)
        self.last_pair_t = 0.0

    def _on_weights(self, w: m.ModelWeights) -> None:
        self.weights.append(w)
        self.weights_t = time.monotonic()

    def _on_state(self, s: m.RobotState) -> None:
        self.sim_ns = max(self.sim_ns, s.stamp_ns)
        self.states.put(s)

    def stamped(self, msg: Any) -> Any:
        """``msg`` stamped on the simulator's clock (the run's one time base)."""
        msg.stamp_ns = self.sim_ns
        return msg

    def phase(self, name: str, detail: str = "") -> None:
        """Announce an experiment phase (the recorder applies its rules for it)."""
        self.phase_pub.put(self.stamped(m.RunPhase(phase=name, detail=detail)))

    def _on_status(self, s: m.ControllerStatus) -> None:
        if len(self.ctl_status) > 5000:
            del self.ctl_status[:2500]
        self.ctl_status.append(s)
        self.episode_versions.append(s.model_version)

    def _on_service_status(self, s: m.ServiceStatus) -> None:
        self.statuses[s.service] = s

    @property
    def learner(self) -> m.ServiceStatus | None:
        return self.statuses.get("learner")

    def _on_pair(self, _p: m.Correspondences) -> None:
        self.pairs += 1
        self.last_pair_t = time.monotonic()

    def drain(self) -> None:
        while not self.states.empty():
            self.states.get_nowait()

    def episode(self, start: tuple[float, float, float], reference: m.ReferenceTrajectory, steps: int,
                model: str, on_state: Callable[[int, m.RobotState], None] | None = None,
                select: m.ControllerCommand | None = None) -> tuple[list[m.RobotState], str]:
        """Place the robot, select the model, run the controller for ``steps`` states
        (``on_state(k, state)`` called with each as it arrives; ``select``: the model
        selection to send instead of a plain ``select_model`` of ``model``).

        The hand-over is acknowledged, not slept on: the simulator's state at ``start``
        shows the reset done, and the controller's answer to that state after
        ``activate`` shows the model and reference in use; the simulator resumes then.
        """
        st = self.stamped
        self.ctl.put(st(m.ControllerCommand(action="deactivate")))
        self.ctl.put(st(select.model_copy() if select is not None else m.ControllerCommand(action="select_model",
                                                                                           model=model)))
        self.ref.put(st(reference.model_copy()))
        self.sim.put(st(m.SimCommand(action="pause")))
        placed = self._placed(start)
        self.ctl.put(st(m.ControllerCommand(action="activate")))
        if not self._answered(placed, reference.kind):
            # no answer with this reference (the controller was busy, e.g. verifying a
            # pushed model, and its activation tick found the state too old): hand the
            # reference over again and give it time
            self.ctl.put(st(m.ControllerCommand(action="deactivate")))
            self.ref.put(st(reference.model_copy()))
            time.sleep(HANDOVER_FALLBACK_S)
            self.ctl.put(st(m.ControllerCommand(action="activate")))
            time.sleep(HANDOVER_FALLBACK_S)
        self.drain()
        self.episode_versions = []
        self.sim.put(st(m.SimCommand(action="resume")))
        # the placed state is the first: the controller's reference starts at its answer to it
        out = [placed]
        if on_state is not None:
            on_state(0, placed)
        while len(out) < steps:
            try:
                state = self.states.get(timeout=20)
            except queue.Empty:
                raise DemoError("the closed loop stopped (no state for 20 s)") from None
            if state.stamp_ns <= placed.stamp_ns:
                # the placed state once more (the simulator sends its current state again when
                # a command reaches it while it waits), or one from before it
                continue
            out.append(state)
            if on_state is not None:
                on_state(len(out) - 1, out[-1])
        self.ctl.put(self.stamped(m.ControllerCommand(action="deactivate")))
        # the episode's time counts from where the controller's reference did: the placed
        # state it answered on activation, or (a hand-over that missed it) the next one
        t0 = next((c.reference_t0_ns for c in reversed(self.ctl_status[-steps:])
                   if c.reference_t0_ns >= placed.stamp_ns), placed.stamp_ns)
        out = [s for s in out if s.stamp_ns >= t0]
        versions = list(self.episode_versions)
        return out, (max(set(versions), key=versions.count) if versions else "")

    def _placed(self, start: tuple[float, float, float], timeout_s: float = 20.0) -> m.RobotState:
        """Reset the paused simulator to ``start`` (x [m], y [m], yaw [rad]) and return the
        state it publishes there (at rest at ``start``: a state of the last episode still in
        flight is moving, or elsewhere)."""
        self.drain()
        self.sim.put(self.stamped(m.SimCommand(action="reset", pose=start)))
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                s = self.states.get(timeout=max(deadline - time.monotonic(), 0.01))
            except queue.Empty:
                break
            at_rest = np.linalg.norm(s.linear_velocity) < 1e-3 and np.linalg.norm(s.angular_velocity) < 1e-3
            if at_rest and np.hypot(s.position[0] - start[0], s.position[1] - start[1]) < PLACED_TOL_M:
                return s
        raise DemoError(f"the simulator did not report the robot at {start} within {timeout_s:.0f} s")

    def _answered(self, placed: m.RobotState, kind: str, timeout_s: float = 2.0) -> bool:
        """Whether the controller answered ``placed`` (its tick on activation) following a
        reference of ``kind``: the reference was in before it started (consecutive
        episodes of the demo alternate kinds, or repeat the same pose goal). False after
        ``timeout_s``, also when that tick found the state older than
        ``controller.max_state_age_s`` (a stop, no status)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if any(c.stamp_ns == placed.stamp_ns and c.reference_kind == kind for c in self.ctl_status[-4:]):
                return True
            time.sleep(0.002)
        return False


def _xy_yaw(states: list[m.RobotState]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = np.array([s.stamp_ns for s in states]) / 1e9
    xy = np.array([s.position[:2] for s in states])
    yaw = np.array([yaw_of_matrix(quat_to_matrix(s.orientation)) for s in states])
    return t - t[0], xy, yaw


def stabilization_metrics(states: list[m.RobotState], start: tuple[float, float, float],
                          model_version: str) -> StabilisationRun:
    """One stabilisation run from ``start`` (x [m], y [m], yaw [deg]) to the origin."""
    t, xy, yaw = _xy_yaw(states)
    dist = np.linalg.norm(xy, axis=1)

    def first_below(r: float) -> float | None:
        idx = np.nonzero(dist < r)[0]
        return float(t[idx[0]]) if idx.size else None

    return StabilisationRun(start=list(start), final_dist_m=float(dist[-1]), final_yaw_deg=float(np.degrees(yaw[-1])),
                            time_to_5cm_s=first_below(0.05), time_to_2cm_s=first_below(0.02),
                            model_version=model_version)


def tracking_metrics(states: list[m.RobotState], ref_obj: Any, settle_s: float, model_version: str) -> TrackingResult:
    """Tracking errors of ``states`` against ``ref_obj`` from ``settle_s`` [s] on (by
    default the reference's first period)."""
    t, xy, yaw = _xy_yaw(states)
    keep = t >= settle_s
    ref = [ref_obj.sample(float(ti)) for ti in t]
    ref_xy = np.array([r.p[:2] for r in ref])
    ref_yaw = np.array([r.yaw for r in ref])
    e_pos = np.linalg.norm(xy - ref_xy, axis=1)
    e_yaw = np.angle(np.exp(1j * (yaw - ref_yaw)))
    return TrackingResult(rmse_pos_m=float(np.sqrt(np.mean(e_pos[keep] ** 2))),
                          rmse_yaw_rad=float(np.sqrt(np.mean(e_yaw[keep] ** 2))),
                          path=xy[::4].tolist(), ref_path=ref_xy[::4].tolist(), model_version=model_version)


def _path_samples(ref_obj: Any, period: float, step_s: float = 0.25) -> np.ndarray:
    """(K, 4) rows (t, x, y, yaw) of one period: the path Foxglove draws from the recording."""
    rows = []
    for t in np.arange(0.0, period + 1e-9, step_s):
        s = ref_obj.sample(float(t))
        rows.append([t, s.p[0], s.p[1], s.yaw])
    return np.asarray(rows)


#: The goal of every stabilisation run: the origin pose.
POSE_GOAL = m.ReferenceTrajectory(kind="pose", samples=[[0.0, 0.0, 0.0, 0.0]])


@dataclass(frozen=True)
class StabilisationPlan:
    """One stabilisation run: placed at ``start_deg`` (x [m], y [m], yaw [deg]), driven to
    the origin for ``steps`` control periods."""

    start_deg: tuple[float, float, float]
    steps: int

    @property
    def start(self) -> tuple[float, float, float]:
        """The start as the simulator takes it (x [m], y [m], yaw [rad])."""
        x, y, yaw = self.start_deg
        return (x, y, float(np.radians(yaw)))


@dataclass(frozen=True)
class TrackingPlan:
    """One tracking run: the reference ``ref`` (sent as ``message``), from its pose at
    time 0 (``start``: x [m], y [m], yaw [rad]) for ``steps`` control periods, errors
    counted after ``settle_s`` [s]."""

    name: str
    ref: Any
    message: m.ReferenceTrajectory
    start: tuple[float, float, float]
    steps: int
    settle_s: float


@dataclass(frozen=True)
class EvaluationPlan:
    """The experiments of the evaluation (``demo.evaluation``), run with each model."""

    stabilization: list[StabilisationPlan]
    tracking: dict[str, TrackingPlan]
    adaptation: str
    """The name of the reference tracked around a payload change."""


def _reference_message(rc: TrackedReferenceSection, ref: Any) -> m.ReferenceTrajectory:
    """``rc`` as the controller takes it on ``reference/trajectory`` (its parameters, and
    one period of samples, the path Foxglove draws)."""
    params = {"radius_m": rc.radius_m} if rc.kind == "circle" else {"a_m": rc.a_m}
    params["period_s"] = rc.period_s
    if tuple(rc.center) != (0.0, 0.0):  # the controller's default centre is the origin
        params.update(cx=float(rc.center[0]), cy=float(rc.center[1]))
    return m.ReferenceTrajectory(kind=rc.kind, samples=_path_samples(ref, rc.period_s), params=params)


def plan_evaluation(cfg: DlfoConfig) -> EvaluationPlan:
    """The evaluation's experiments from ``demo.evaluation``: each stabilisation start and
    each tracked reference (built by ``reference_from_config``, as the controller builds
    its own), with their lengths in control periods of ``sim.physics``."""
    from dlfo.config.factories import reference_from_config

    ev = cfg.demo.evaluation
    dt = cfg.sim.physics.control_period_s
    stab = [StabilisationPlan(start_deg=tuple(start), steps=int(ev.stabilization.duration_s / dt))
            for start in ev.stabilization.starts]
    tracking = {}
    for name, rc in ev.tracking.items():
        ref = reference_from_config(rc)
        s0 = ref.sample(0.0)
        tracking[name] = TrackingPlan(name=name, ref=ref, message=_reference_message(rc, ref),
                                      start=(float(s0.p[0]), float(s0.p[1]), float(s0.yaw)),
                                      steps=int(rc.effective_duration_s / dt), settle_s=rc.effective_settle_s)
    return EvaluationPlan(stabilization=stab, tracking=tracking, adaptation=ev.adaptation_name)


def needs_clouds(cfg: DlfoConfig, args: argparse.Namespace) -> bool:
    """Whether the evaluation needs LiDAR clouds: when they are recorded
    (``--record-clouds``) or the controller reads a state estimated from them."""
    return bool(getattr(args, "record_clouds", False)) or cfg.controller.state_source != "truth"


class Timeline:
    """Where the run's time goes: at each :meth:`mark`, the wall time, every process's CPU
    time and the simulator's stage times since the previous mark (``report.json``
    ``timing``, see :class:`dlfo.apps.report.TimingSegment`)."""

    def __init__(self, launcher: Launcher) -> None:
        import psutil

        self.launcher = launcher
        self.ex: Experiment | None = None
        self.segments: list[TimingSegment] = []
        self._me = psutil.Process()
        self._lock = threading.Lock()
        self._last = (time.monotonic(), self._cpu(), {})

    def _cpu(self) -> dict[str, float]:
        t = self._me.cpu_times()
        return {"demo": t.user + t.system, **self.launcher.cpu_seconds()}

    def mark(self, name: str) -> None:
        """End the current stretch at event ``name`` (any thread)."""
        sim = self.ex.statuses.get("sim_robot") if self.ex is not None else None
        stage = dict((sim.info.get("stage_s") if sim is not None else None) or {})
        with self._lock:
            now, cpu = time.monotonic(), self._cpu()
            t0, cpu0, stage0 = self._last
            self.segments.append(TimingSegment(
                name=name, wall_s=round(now - t0, 3),
                cpu_s={k: round(v - cpu0.get(k, 0.0), 3) for k, v in cpu.items()},
                sim_s={k: round(float(v) - float(stage0.get(k, 0.0)), 3) for k, v in stage.items()}))
            self._last = (now, cpu, stage or stage0)


class EvaluationThread(threading.Thread):
    """:func:`evaluate_models` in the background (the demo's other thread waits for the
    learner meanwhile); :meth:`join` re-raises what stopped it."""

    def __init__(self, ex: Experiment, cfg: DlfoConfig, models: dict[str, str], stop: threading.Event,
                 report: DemoReport, progress: Any, done: Any) -> None:
        super().__init__(name="evaluate", daemon=True)
        self.args = (ex, cfg, models, stop, report, progress)
        self.done, self.error = done, None

    def run(self) -> None:
        try:
            if self.args[2]:
                evaluate_models(*self.args)
                self.done()
        except BaseException as exc:  # noqa: BLE001 - handed to the joining thread
            self.error = exc

    def finish(self) -> None:
        """Wait for the evaluation; raises what stopped it."""
        self.join()
        if self.error is not None:
            raise self.error


def evaluate_models(ex: Experiment, cfg: DlfoConfig, models: dict[str, str], stop: threading.Event,
                    report: DemoReport, progress: Any) -> None:
    """Stabilisation from every start and tracking of every reference with each model.

    Fills ``report.stabilization`` and ``report.tracking`` as each model finishes, so a
    run that stops part-way still reports what it measured.
    """
    plan = plan_evaluation(cfg)
    if report.stabilization is None:
        report.stabilization = {}
    if report.tracking is None:
        report.tracking = {}
    for label, model in models.items():
        runs = []
        for run in plan.stabilization:
            if stop.is_set():
                return
            states, version = ex.episode(run.start, POSE_GOAL, run.steps, model)
            runs.append(stabilization_metrics(states, run.start_deg, version))
            progress(f"stabilisation {label} from {run.start_deg}: {runs[-1].final_dist_m * 100:.1f} cm")
        report.stabilization[label] = StabilisationResult(runs=runs)
        for name, tp in plan.tracking.items():
            if stop.is_set():
                return
            states, version = ex.episode(tp.start, tp.message, tp.steps, model)
            res = tracking_metrics(states, tp.ref, tp.settle_s, version)
            report.tracking.setdefault(name, {})[label] = res
            progress(f"{name} {label}: RMSE {res.rmse_pos_m * 100:.1f} cm")


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in ("dlfo", "eclipse-zenoh", "torch", "mujoco", "open3d", "mcap", "numpy", "pydantic"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "?"
    return out


#: How long the learn phase waits for a round on every trajectory once one on nearly all
#: of them is in [s].
FINAL_ROUND_GRACE_S = 60.0


def _wait_final_model(ex: Experiment, n_traj: int, n_pairs: int, timeout_s: float,
                      stop: threading.Event) -> m.ModelWeights | None:
    """The newest pushed model once the learner has finished a round on all trajectories."""
    deadline = time.monotonic() + timeout_s
    first_seen = None
    while time.monotonic() < deadline and not stop.is_set():
        info = ex.learner.info if ex.learner is not None else {}
        # the round saw every trajectory and nearly every pair (some of its trajectories may
        # have been left out by the learner's minimum-data rule), and it is over: its push,
        # if it made one, is the newest model here
        if info.get("last_round_seen_trajectories", 0) >= n_traj and info.get("last_round_seen_pairs", 0) >= n_pairs \
                and info.get("last_round_full") and not info.get("training", True) and ex.weights \
                and ex.weights[-1].version >= int(info.get("model_version", 0)):
            first_seen = time.monotonic() if first_seen is None else first_seen
            # a trajectory left out because its last pairs were still arriving (registration
            # behind on a busy machine) gets the next round, which the learner starts once
            # they are in; one left out with no pair arriving since (its registration failed
            # too often) or for too long is given up on
            no_new_pairs = ex.last_pair_t < ex.weights_t - 5.0
            if not info.get("last_round_left_out") or no_new_pairs \
                    or time.monotonic() - first_seen > FINAL_ROUND_GRACE_S:
                return ex.weights[-1]
        time.sleep(0.05)
    return ex.weights[-1] if ex.weights else None


def run_demo(cfg: DlfoConfig, args: argparse.Namespace) -> int:
    setup_logging("demo", level="WARNING")
    stop = threading.Event()
    install_stop_handlers(stop)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run_dir = _run_dir(cfg)
    cfg = demo_config(cfg, args, endpoint, run_dir)
    (run_dir / "config.yaml").write_text(dump_config(cfg))
    report = DemoReport(config=cfg.model_dump(mode="json"), seed=cfg.seed, versions=_versions(),
                        run_dir=str(run_dir), scenario=args.scenario)
    t_start = time.monotonic()

    def say(text: str) -> None:
        print(f"[demo {time.monotonic() - t_start:6.1f} s] {text}", flush=True)

    robot = getattr(args, "robot", "sim")
    services = ROS2_SERVICES if robot == "ros2" else SERVICES
    report.robot_interface = _robot_interface(cfg, robot)
    launcher = Launcher(_profile(run_dir, endpoint, robot), cfg, out=open(run_dir / "services.log", "w"))
    timeline = Timeline(launcher)
    thread = threading.Thread(target=launcher.run, name="launcher", daemon=True)
    t0 = time.monotonic()
    thread.start()
    try:
        _wait_router(endpoint, 30)
        with Bus(cfg.bus, "demo") as bus:
            ex = Experiment(bus, cfg, services)
            timeline.ex = ex
            from dlfo.runtime.introspect import wait_ready

            try:  # ready, not just alive: every subscription declared, models loaded
                wait_ready(bus, services, timeout_s=120)
            except TimeoutError as exc:
                raise DemoError(str(exc)) from None
            report.wall_s.launch = time.monotonic() - t0
            timeline.mark("launch")
            ex.phase("collect")
            say(f"phase 1/5 launch: {', '.join(services)} ready (logs: {run_dir / 'services.log'})")

            t0 = time.monotonic()
            collector = Collector(bus, cfg)
            plans = make_plans(cfg)
            time.sleep(0.5)
            steps = 0
            for i, plan in enumerate(plans):
                if stop.is_set():
                    raise DemoError("interrupted")
                steps += collector.drive(i, plan)
                say(f"phase 2/5 collect: trajectory {i + 1}/{len(plans)}, {ex.pairs} pairs, "
                    f"models pushed {len(ex.weights)} (latest v{ex.weights[-1].version if ex.weights else 0})")
            collector.stop_robot()
            report.wall_s.collect = time.monotonic() - t0
            report.collect = CollectResult(trajectories=len(plans), steps=steps)

            timeline.mark("collect")

            t0 = time.monotonic()
            # one pair per LiDAR revolution: per interval at most, fewer with a slower LiDAR
            per_step = min(1.0, cfg.sim.physics.control_period_s * cfg.sim.lidar.rate_hz)
            # registration has caught up: every pair a trajectory can give (the first two
            # sweeps after a reset give none) is in, or none has come for 2 s
            all_pairs = int(steps * per_step) - 2 * len(plans)
            while ex.last_pair_t and ex.pairs < all_pairs and time.monotonic() - ex.last_pair_t < 2.0 \
                    and not stop.is_set():
                time.sleep(0.05)
            ex.phase("learn")
            timeline.mark("catch_up")
            say(f"phase 3/5 learn: registration done ({ex.pairs} pairs); waiting for the final model")

            # Evaluate on an open floor: the references cross where the collection world
            # has obstacles, and the controller uses the true state, not the LiDAR (no
            # clouds are cast unless they are recorded or the controller reads them).
            t_eval = time.monotonic()
            ex.phase("evaluate", cfg.demo.evaluation_world)
            ex.sim.put(ex.stamped(m.SimCommand(action="set_world", world=cfg.demo.evaluation_world)))
            if not needs_clouds(cfg, args):
                ex.sim.put(ex.stamped(m.SimCommand(action="set_lidar", lidar=False)))
            model_path = run_dir / "model.safetensors"
            choices = {"nominal": "nominal", "learned": str(model_path), "oracle": "oracle"}
            models = {k: choices[k] for k in cfg.demo.models}
            progress = lambda text: say("phase 4/5 evaluate: " + text)  # noqa: E731
            # The models that need no learned one are driven while the learner trains.
            early = EvaluationThread(ex, cfg, {k: v for k, v in models.items() if k != "learned"}, stop, report,
                                     progress, lambda: timeline.mark("evaluate_without_learned"))
            early.start()
            expected_pairs = int(0.9 * steps * per_step)
            final = _wait_final_model(ex, len(plans), expected_pairs, cfg.demo.learn_timeout_s, stop)
            if final is None:
                early.finish()
                raise DemoError("the learner published no model")
            report.wall_s.learn = time.monotonic() - t0
            timeline.mark("final_model")
            report.model = ModelInfo(version=final.version, sha256=final.sha256, architecture=final.architecture,
                                     metrics=final.metrics, pushes=[w.version for w in ex.weights])
            learned_err, nominal_err = heldout_metres(final.metrics)
            obs_loss = final.metrics.get(metric_names.HELDOUT_OBS_LOSS)
            report.learning = LearningResult(
                heldout_pos_err_2s_m=HeldoutError(nominal=nominal_err, learned=learned_err), heldout_obs_loss=obs_loss)
            if learned_err is not None:
                nominal_text = f"{100 * nominal_err:.1f} cm" if nominal_err is not None else "-"
                say(f"phase 3/5 learn: model v{final.version}, held-out 2 s error {100 * learned_err:.1f} cm "
                    f"vs nominal {nominal_text}")
            else:
                loss_text = f"; held-out observation loss {obs_loss:.4g}" if obs_loss is not None else ""
                say(f"phase 3/5 learn: model v{final.version}, no held-out error in metres{loss_text}")
            model_path.write_bytes(final.blob.tobytes())
            early.finish()
            if "learned" in models:
                evaluate_models(ex, cfg, {"learned": models["learned"]}, stop, report, progress)
                timeline.mark("evaluate_learned")
            report.wall_s.evaluate = time.monotonic() - t_eval
            if args.scenario == "payload-change":
                from dlfo.apps.adapt import payload_change

                report.adaptation = payload_change(ex, cfg, bus, stop, say, report, plan_evaluation(cfg),
                                                   needs_clouds(cfg, args))
                timeline.mark("adaptation")
            ex.phase("report")
    except DemoError as exc:
        say(f"stopped: {exc}")
        report.error = str(exc)
    except Exception as exc:  # noqa: BLE001 - still write the report, then fail
        log.exception("the demo failed")
        say(f"stopped: {type(exc).__name__}: {exc}")
        report.error = f"{type(exc).__name__}: {exc}"
    finally:
        launcher.stop.set()
        thread.join(20)
    if stop.is_set() and not report.error:
        report.error = "interrupted"
    try:
        from dlfo.apps.bench_record import recording_figures

        report.recording = recording_figures(run_dir / "run.mcap", cfg.sim.physics.control_period_s)
    except Exception as exc:  # noqa: BLE001 - a missing or damaged file is reported, not fatal
        report.recording = {"error": f"{type(exc).__name__}: {exc}"}
    try:
        report.identifiable = identifiable(cfg, run_dir / "model.safetensors")
    except Exception as exc:  # noqa: BLE001 - the other numbers still count
        log.exception("identifiable quantities failed")
        report.identifiable = {"error": f"{type(exc).__name__}: {exc}"}
    report.wall_s.total = time.monotonic() - t_start
    timeline.mark("report")
    report.timing = timeline.segments
    checks(report)
    from dlfo.apps.report import write_report

    write_report(run_dir, report)
    print_table(report)
    rec = report.recording or {}
    size = f" ({rec['mcap_mb']:.0f} MB, {rec['driving_min']:.1f} min of driving)" if "mcap_mb" in rec else ""
    say(f"done: {run_dir}/report.md, report.json, run.mcap{size}")
    if not report.passed:
        say("FAILED checks: " + ", ".join(report.failed_checks or []))
    return 0 if report.passed else 1


#: Check limits (``demo`` section keys) and their defaults, used where a report has no config.
CHECK_LIMITS = {k: DemoSection.model_fields[k].default for k in (
    "check_learned_over_nominal_max", "check_stabilization_dist_m", "check_stabilization_yaw_deg",
    "check_heldout_pos_err_m")}
NO_HELDOUT_METRES = "no held-out error in metres: the held-out trajectories had no complete true states"


def _number(value: Any) -> float | None:
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else None


def heldout_metres(metrics: dict[str, Any]) -> tuple[float | None, float | None]:
    """(learned, nominal) held-out 2 s open-loop position error [m] of a pushed model, or
    None where the learner had no metre figure (no complete true states): its
    ``heldout_pos_err_m`` and ``heldout_pos_err_nominal_m`` (:mod:`dlfo.learning.metrics`).
    """
    return (_number(metrics.get(metric_names.HELDOUT_POS_ERR_M)),
            _number(metrics.get(metric_names.HELDOUT_POS_ERR_NOMINAL_M)))


def scenario_of(report: DemoReport) -> tuple[list[str], int]:
    """The names of the tracked references and the number of stabilisation starts of the
    run that wrote ``report`` (its ``config.demo.evaluation``; the defaults where the
    report has none)."""
    ev = (((report.config or {}).get("demo") or {}).get("evaluation")) or {}
    names = list(ev.get("tracking") or REFERENCE_NAMES)
    starts = (ev.get("stabilization") or {}).get("starts") or STARTS_DEG
    return names, len(starts)


def _check(value: float | str | None, limit: float | None, passed: bool | None, reason: str | None = None) -> Check:
    return Check(value=value, limit=limit, passed=passed, reason=reason)


def evaluate_checks(report: DemoReport | dict) -> CheckResults:
    """The demo's success criteria from a report alone (a pure function); a ``report.json``
    dict is read as a :class:`DemoReport`.

    Returns the checks by name (``value``, ``limit``, ``passed``, ``reason``), the names of
    the failed ones and whether all passed. ``passed`` of one check is None when it does
    not apply (``demo.models`` leaves out a model it needs); a check whose data is missing
    fails. Limits come from the report's ``config.demo`` (defaults: :data:`CHECK_LIMITS`).
    """
    report = as_report(report)
    demo_cfg = (report.config or {}).get("demo") or {}
    names, n_starts = scenario_of(report)
    lim = {k: float(demo_cfg.get(k, v)) for k, v in CHECK_LIMITS.items()}
    models = demo_cfg.get("models", ["nominal", "learned", "oracle"])
    out: dict[str, Check] = {}
    error = report.error
    out["completed"] = _check(error or None, None, not error, f"the demo stopped: {error}" if error else None)

    tr = report.tracking or {}
    ratio_lim = lim["check_learned_over_nominal_max"]
    for kind in names:
        name = f"{kind}_learned_over_nominal"
        if not {"nominal", "learned"} <= set(models):
            out[name] = _check(None, ratio_lim, None, "not evaluated: demo.models needs nominal and learned")
            continue
        rows = tr.get(kind) or {}
        learned = _number(rows["learned"].rmse_pos_m) if "learned" in rows else None
        nominal = _number(rows["nominal"].rmse_pos_m) if "nominal" in rows else None
        if learned is None or nominal is None:
            missing = [k for k, v in (("learned", learned), ("nominal", nominal)) if v is None]
            out[name] = _check(None, ratio_lim, False, f"no {' and '.join(missing)} {kind} tracking in the report")
            continue
        ratio = learned / max(nominal, 1e-9)
        ok = bool(ratio <= ratio_lim)
        out[name] = _check(ratio, ratio_lim, ok, None if ok else
                           f"learned {100 * learned:.2f} cm is {ratio:.2f} of nominal {100 * nominal:.2f} cm")

    stab = (report.stabilization or {}).get("learned")
    runs = stab.runs if stab is not None else []
    for name, key, limit, unit in (
            ("stabilization_learned_dist_m", "final_dist_m", lim["check_stabilization_dist_m"], "m"),
            ("stabilization_learned_yaw_deg", "final_yaw_deg", lim["check_stabilization_yaw_deg"], "deg")):
        if "learned" not in models:
            out[name] = _check(None, limit, None, "not evaluated: demo.models has no learned model")
            continue
        vals = [abs(v) for v in (_number(getattr(r, key)) for r in runs) if v is not None]
        if len(vals) < n_starts:
            out[name] = _check(max(vals, default=None), limit, False,
                               f"{len(vals)} of {n_starts} learned stabilisation runs in the report")
            continue
        worst = max(vals) if all(np.isfinite(vals)) else float("nan")
        ok = bool(worst <= limit)
        out[name] = _check(worst, limit, ok, None if ok else f"worst of {len(vals)} starts {worst:.4g} {unit}")

    limit = lim["check_heldout_pos_err_m"]
    model = report.model
    if not model:
        out["heldout_pos_err_m"] = _check(None, limit, False, "no published model")
    else:
        learned, _ = heldout_metres(model.metrics)
        if learned is None:
            out["heldout_pos_err_m"] = _check(None, limit, False, NO_HELDOUT_METRES)
        else:
            ok = bool(learned <= limit)
            out["heldout_pos_err_m"] = _check(learned, limit, ok, None if ok else f"{100 * learned:.2f} cm")
    if report.adaptation is not None:
        out.update(adaptation_checks(report.adaptation, demo_cfg.get("adaptation") or {}))
    failed = [k for k, c in out.items() if c.passed is False]
    return CheckResults(checks=out, failed_checks=failed, passed=not failed)


def adaptation_checks(ad: AdaptationResult, section: dict) -> dict[str, Check]:
    """The payload-change scenario's checks, per change (``added``, ``removed``): tracking
    recovered within ``check_recover_s`` of driving (to ``check_recovered_over_before_max``
    of the pre-change RMSE), and the adapted RMSE at most ``check_adapted_over_oracle_max``
    of the oracle's in the same state."""
    from dlfo.config.sections import AdaptationScenarioSection

    lim = AdaptationScenarioSection.model_validate(section)
    out: dict[str, Check] = {}
    for ph in ad.phases:
        key = ph.change.split()[-1]  # added / removed
        name = f"adapt_{key}_recover_s"
        if ph.recover_s is None:
            out[name] = _check(None, lim.check_recover_s, False,
                               f"tracking never came back within {lim.check_recovered_over_before_max:g}x of "
                               f"{100 * ph.rmse_before_m:.2f} cm")
        else:
            ok = bool(ph.recover_s <= lim.check_recover_s)
            out[name] = _check(ph.recover_s, lim.check_recover_s, ok, None if ok else f"{ph.recover_s:.1f} s")
        name = f"adapt_{key}_over_oracle"
        oracle = _number(ph.oracle_m)
        if oracle is None:
            out[name] = _check(None, lim.check_adapted_over_oracle_max, None, "no oracle run in this state")
            continue
        ratio = ph.rmse_adapted_m / max(oracle, 1e-9)
        ok = bool(ratio <= lim.check_adapted_over_oracle_max)
        why = f"adapted {100 * ph.rmse_adapted_m:.2f} cm is {ratio:.2f} of the oracle's {100 * oracle:.2f} cm"
        out[name] = _check(ratio, lim.check_adapted_over_oracle_max, ok, None if ok else why)
    return out


def checks(report: DemoReport) -> None:
    """Record :func:`evaluate_checks` in the report (never tuned to the run)."""
    report.record_checks(evaluate_checks(report))


def identifiable(cfg: DlfoConfig, model_path: Path) -> dict[str, Any]:
    """M^-1 g and diag(M^-1 D) of the learned model (when saved), the nominal model and the
    simulated true robot, with relative errors to the truth (see ``dlfo.model.identify``)."""
    from dlfo.config.factories import build_model, sim_params
    from dlfo.model import load_weights
    from dlfo.model.identify import compare, model_quantities, planar_quantities
    from dlfo.sim.truth import TrueDiffDriveModel

    models: dict[str, dict[str, float]] = {}
    if model_path.exists():
        models["learned"] = model_quantities(load_weights(model_path.read_bytes()))
    models["nominal"] = model_quantities(build_model(cfg))
    true = TrueDiffDriveModel(sim_params(cfg))
    out = compare(models, planar_quantities(true.M, true.D, true.g))
    out["evaluated_at"] = "at rest (zero twist), identity pose"
    out["true_robot"] = f"simulated ({true.version}), as configured at launch"
    return out


def _cells(values: list[Any], scale: float = 100.0) -> str:
    return " ".join(f"{scale * v:10.2f}" if isinstance(v, (int, float)) else f"{'-':>10s}" for v in values)


def _robot_interface(cfg: DlfoConfig, robot: str) -> dict[str, Any]:
    """Which robot interface the run used (``report.json`` ``robot_interface``)."""
    if robot == "ros2":
        from dlfo_services.ros2_bridge.standin import interface_report

        return interface_report(cfg)
    return {"robot": "sim", "interface": "sim_robot (dlfo bus)", "input_mode": cfg.sim.input.mode}


def print_table(report: DemoReport | dict) -> None:
    """The demo's summary table on stdout: tracking, stabilisation, held-out error, checks."""
    report = as_report(report)
    print()
    ri = report.robot_interface or {}
    if ri:
        where = f" {ri['namespace']} over {ri['rmw']}" if ri.get("robot") == "ros2" else ""
        print(f"robot interface: {ri.get('interface')}{where} ({ri.get('input_mode')} input)")
    print(f"{'metric':44s} {'nominal':>10s} {'learned':>10s} {'oracle':>10s}")
    for kind in scenario_of(report)[0]:
        row = (report.tracking or {}).get(kind, {})
        vals = [row[k].rmse_pos_m if k in row else None for k in ("nominal", "learned", "oracle")]
        print(f"{kind + ' position RMSE [cm]':44s} " + _cells(vals))
    st = report.stabilization or {}
    for key, name, scale in (("final_dist_m", "stabilisation worst final distance [cm]", 100.0),
                             ("final_yaw_deg", "stabilisation worst final |yaw| [deg]", 1.0)):
        vals = [max((abs(getattr(r, key)) for r in (st[k].runs if k in st else [])), default=None)
                for k in ("nominal", "learned", "oracle")]
        print(f"{name:44s} " + _cells(vals, scale))
    lr = report.learning.heldout_pos_err_2s_m if report.learning else HeldoutError(nominal=None, learned=None)
    print(f"{'held-out 2 s open-loop error [cm]':44s} " + _cells([lr.nominal, lr.learned, None]))
    ident = report.identifiable or {}
    if "nominal" in ident:
        from dlfo.model.identify import QUANTITIES

        print()
        print(f"{'identifiable (at rest, identity pose)':44s} {'nominal':>10s} {'learned':>10s} {'true':>10s}")
        for q in QUANTITIES:
            print(f"{q:44s} " + _cells([ident.get(k, {}).get(q) for k in ("nominal", "learned", "true")], 1.0))
    print()
    for name, c in report.checks.items():
        state = {True: "pass", False: "FAIL", None: "n/a"}[c.passed]
        value = c.value
        text = f"{value:.4g}" if isinstance(value, float) else ("-" if value is None else str(value))
        limit = f" (limit {c.limit:.4g})" if c.limit is not None else ""
        why = f": {c.reason}" if c.reason and c.passed is not True else ""
        print(f"check {name:36s} {state:4s} {text}{limit}{why}")
    if report.passed is not None:
        failed = ", ".join(report.failed_checks or [])
        print("checks: " + ("all passed" if report.passed else f"FAILED {failed}"))
    print("wall time [s]: " + ", ".join(f"{k} {v:.0f}" for k, v in report.wall_s.model_dump().items()))
