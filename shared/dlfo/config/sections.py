"""Configuration sections of the services (see :mod:`dlfo.config` for the root)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from dlfo.control.params import ChangeParams, GuardParams, IdaPbcParams
from dlfo.model.params import FitSettings, ModelOptions
from dlfo.physics.params import JACKAL_LEFT_WHEEL_JOINTS, JACKAL_RIGHT_WHEEL_JOINTS, JACKAL_WHEEL_RADIUS_M
from dlfo.registration.params import CorrespondenceParams, RegistrationParams
from dlfo.sim.params import InputParams, LidarParams, PhysicsParams, RobotParams


class Section(BaseModel):
    """A part of the config tree: unknown keys are refused, assignments are validated."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class SimSection(Section):
    """The simulated robot service (true parameters: see ``dlfo.sim.params``)."""

    #: ``realtime``: one control period per ``1 / speedup`` wall seconds; ``lockstep``:
    #: one control period per received command (deterministic for a seed, as fast as the
    #: controller answers). In lockstep, message stamps are simulation time.
    clock: Literal["realtime", "lockstep"] = "realtime"
    speedup: float = Field(default=1.0, gt=0, le=100)
    #: In lockstep, advance with zero input after this long without a command [s] (0: wait).
    lockstep_timeout_s: float = Field(default=0.0, ge=0)
    world: str = "room"
    world_seed: int = 0
    #: No valid command for this long -> zero input and a diagnostic [s] (simulated time).
    watchdog_s: float = Field(default=0.25, gt=0)
    #: Refuse (do not saturate) commands beyond this multiple of the saturation limit.
    refuse_factor: float = Field(default=3.0, ge=1.0)
    #: Use the nominal robot (16 kg, wheel damping 0.1: the model a nominal controller
    #: assumes) instead of the off-nominal default true robot.
    nominal: bool = False
    start_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    robot: RobotParams = Field(default_factory=RobotParams)
    input: InputParams = Field(default_factory=InputParams)
    physics: PhysicsParams = Field(default_factory=PhysicsParams)
    lidar: LidarParams = Field(default_factory=LidarParams)

    @property
    def control_period_s(self) -> float:
        return self.physics.control_period_s


class CollectSection(Section):
    """Excitation and data collection (``dlfo collect``)."""

    trajectories: int = Field(default=8, ge=1)
    steps: int = Field(default=100, ge=2)
    dt_s: float = Field(default=0.05, gt=0)
    excitation: Literal["ou", "chirp", "steps", "mix"] = "mix"
    #: Drive a real robot: no simulator resets, speed cap, stop on loss of state.
    real_robot: bool = False
    max_speed_mps: float = Field(default=1.5, gt=0)
    #: Stop driving if no state arrives for this long [s].
    state_timeout_s: float = Field(default=0.5, gt=0)
    #: After the last trajectory, keep recording while registration pairs still arrive.
    drain_timeout_s: float = Field(default=120.0, ge=0)
    #: How long to wait for every live service to announce readiness before driving [s].
    ready_timeout_s: float = Field(default=60.0, gt=0)


class PointTimeSection(Section):
    """Per-point time of a PointCloud2, by driver (see :mod:`dlfo.registration.pointcloud2`).

    ``driver: auto`` finds the layout by field name and type (``time`` float32: Velodyne;
    ``t`` uint32: Ouster; ``timestamp`` float64: Hesai or RoboSense; ``timestamp``
    float64/uint64 in ns or ``offset_time`` uint32: Livox); ``none`` ignores per-point
    time. ``field`` / ``unit_s`` / ``relative_to`` override the driver's own convention.
    """

    driver: Literal["auto", "velodyne", "ouster", "hesai", "livox", "robosense", "none"] = "auto"
    #: Field name; empty: the driver's.
    field: str = ""
    #: Seconds per unit of the field (1e-9 for nanoseconds); 0: the driver's.
    unit_s: float = Field(default=0.0, ge=0)
    #: What the field's values count from: ``stamp`` (the header stamp), ``epoch``
    #: (absolute time), ``first_point`` (the sweep's first point, stamp at its end) or
    #: ``driver`` (the driver's own convention).
    relative_to: Literal["driver", "stamp", "epoch", "first_point"] = "driver"


class IngestSection(Section):
    """LiDAR ingest: sources and filtering."""

    source: Literal["bus", "mcap", "folder"] = "bus"
    path: str = ""
    pointcloud2_topic: str = "/points"
    #: Process every cloud instead of only the newest (data collection, lockstep clock).
    lossless: bool = False
    #: Replay speed of file sources (1: recorded timing).
    speed: float = Field(default=1.0, gt=0)
    #: Rate assumed for a folder whose file names carry no timestamps [Hz].
    folder_rate_hz: float = Field(default=10.0, gt=0)
    min_range_m: float = Field(default=0.3, ge=0)
    max_range_m: float = Field(default=30.0, gt=0)
    voxel_m: float = Field(default=0.1, ge=0)
    min_points: int = Field(default=200, ge=1)
    #: Axis-aligned box in the body frame removed as the robot's own body:
    #: (xmin, ymin, zmin, xmax, ymax, zmax) [m].
    self_box: tuple[float, float, float, float, float, float] = (-0.3, -0.25, -0.2, 0.3, 0.25, 0.5)
    #: Sensor -> body translation [m] and roll/pitch/yaw [rad], used when the cloud carries
    #: no extrinsic of its own (real sensors, files).
    extrinsic_xyz: tuple[float, float, float] = (0.0, 0.0, 0.30)
    extrinsic_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    #: How per-point times are read from a PointCloud2 (bridge, ROS 2 bags, MCAP ingest).
    point_time: PointTimeSection = Field(default_factory=lambda: PointTimeSection())


class RegistrationSection(Section):
    """Scan-to-scan registration, correspondences and LiDAR odometry."""

    method: str = "icp"
    #: M, correspondences per scan pair (the paper: 40).
    correspondences: int = Field(default=40, ge=1)
    #: Scans waiting for registration beyond this are dropped (and counted).
    queue_size: int = Field(default=8, ge=1)
    #: Register every scan, however far behind (data collection with a lockstep clock).
    lossless: bool = False
    #: Run phases (``run/phase``) in which registration keeps up instead, even when
    #: ``lossless``: only the newest ``queue_size`` scans wait (a pair then spans the ones
    #: skipped) and each scan is de-skewed with the previous motion only, once. The robot is
    #: tracking there, and what it drives is learned from while it drives (adaptation): a
    #: pair minutes late is of no use.
    keep_up_phases: list[str] = Field(default_factory=lambda: ["adapt"])
    params: RegistrationParams = Field(default_factory=RegistrationParams)
    pairing: CorrespondenceParams = Field(default_factory=CorrespondenceParams)
    #: Motion de-skew of scans whose points carry times (a spinning LiDAR on a moving
    #: robot): each point is moved to the body frame at the scan's stamp with a constant
    #: twist. ``constant_velocity``: the previous pair's motion (KISS-ICP's model);
    #: ``refine``: then again with the motion registered for the scan's own interval, and
    #: registered once more (see :class:`dlfo.registration.pipeline.ScanRegistration`);
    #: ``none``: scans as they are.
    deskew: Literal["refine", "constant_velocity", "none"] = "refine"
    #: A motion older than this is not used to de-skew (after a gap or a restart) [s].
    deskew_max_age_s: float = Field(default=0.5, gt=0)


class AdaptSection(Section):
    """Adaptation: learning from closed-loop driving once the controller reports that the
    robot's dynamics changed (``model/change``).

    From the reported start of the change on, the learner cuts what the robot drives into
    trajectories of ``segment_steps`` intervals (closed-loop tracking, no excitation run
    needed) and trains only on those (a recency window: nothing from before the change),
    warm-started from the model in use, as soon as ``min_train_trajectories`` + ``held_out``
    of them are complete and again with each new one, with ``iterations`` per round. The
    window grows with the driving up to ``adapt.max_trajectories``; the next reported change
    starts it again."""

    enabled: bool = True
    #: Intervals per closed-loop trajectory (3 s at the simulator's 20 Hz).
    segment_steps: int = Field(default=60, ge=10)
    #: Iterations of each adaptation round.
    iterations: int = Field(default=60, ge=1)
    #: Closed-loop trajectories kept (the newest; 72 s of driving at the defaults).
    max_trajectories: int = Field(default=24, ge=2)
    #: Trajectories to train on besides the held-out ones (``learner.held_out``).
    min_train_trajectories: int = Field(default=2, ge=1)


class LearnerSection(FitSettings, Section):
    """The learner (online service and ``dlfo train``). Its fitting fields (``scheme``,
    ``window``, ``stride``, ``initial_state``, ``supervision``, ``residual``, ``penalty``,
    ``penalty_scale_m``, ``g_l1``, ``iterations``, ``lr``, ``memory_budget_mb``, ``device``,
    ``dtype``) are those of :class:`dlfo.model.params.FitSettings`, which documents them
    (``memory_budget_mb``: the memory [MiB] one training pass may take before each
    iteration's gradient is accumulated over chunks); ``model_options`` is a
    :class:`dlfo.model.params.ModelOptions`."""

    #: Iterations of ``dlfo train`` and of the learner's full rounds.
    iterations: int = Field(default=150, ge=1)
    #: torch threads for training; at most ``OMP_NUM_THREADS`` when that is set (a machine
    #: shared with other numerical jobs, where two threads each make torch slower, not faster).
    threads: int = Field(default=2, ge=1)
    #: Nominal model the residuals start from: the simulated robot or the paper's Jackal.
    nominal_robot: Literal["sim", "jackal"] = "sim"
    nominal_damping: Literal["physical", "paper"] = "physical"
    #: Structure of the learned residuals.
    model_options: ModelOptions = Field(default_factory=ModelOptions)
    #: M, correspondences per interval (must match ``registration.correspondences``: a
    #: configuration where they differ is refused).
    correspondences: int = Field(default=40, ge=1)
    #: Trajectories held out for evaluation (the last ones). The online learner publishes
    #: only models evaluated on at least two.
    held_out: int = Field(default=2, ge=1)
    eval_horizon_s: float = Field(default=2.0, gt=0)
    # -- online learner ---------------------------------------------------------------
    #: Train again after this many new intervals with pairs arrived.
    retrain_every_intervals: int = Field(default=200, ge=1)
    #: Trajectories kept in the sliding data window.
    max_trajectories: int = Field(default=64, ge=2)
    #: Iterations of each online training round (warm-started from the last model).
    online_iterations: int = Field(default=60, ge=1)
    #: Minimum data for a round: trajectories to train on (besides the held-out ones) ...
    min_train_trajectories: int = Field(default=3, ge=1)
    #: ... each with at least this fraction of its intervals holding correspondences
    #: (a trajectory whose registration lags is left for a later round).
    min_pair_fraction: float = Field(default=0.8, ge=0, le=1)
    #: Relative improvement a candidate needs over the nominal and the published model.
    gate_margin: float = Field(default=0.0, ge=0, lt=1)
    #: Save each round's data set (``<checkpoint_dir>/datasets/round_NNN.npz``).
    dump_datasets: bool = False
    checkpoint_dir: str = "out/learner"
    # -- training from ROS 2 bags (dlfo train --mcap bag.mcap) -------------------------
    #: PointCloud2 topic; when set, --mcap files are read as ROS 2 bags.
    ros2_cloud_topic: str = ""
    #: Wheel command topic and the field holding (left, right).
    ros2_command_topic: str = "/cmd_wheels"
    ros2_command_field: Literal["data", "effort", "velocity"] = "data"
    #: Learning from closed-loop driving after a change of the robot's dynamics.
    adapt: AdaptSection = Field(default_factory=AdaptSection)


class ReferenceSection(Section):
    """The reference the controller follows until a planner publishes one."""

    kind: Literal["pose", "circle", "lemniscate"] = "pose"
    goal: tuple[float, float, float] = (0.0, 0.0, 0.0)  # (x [m], y [m], yaw [rad])
    radius_m: float = Field(default=2.0, gt=0)
    a_m: float = Field(default=2.0, gt=0)
    period_s: float = Field(default=20.0, gt=0)
    center: tuple[float, float] = (0.0, 0.0)


class ControllerSection(Section):
    """The IDA-PBC controller service."""

    rate_hz: float = Field(default=20.0, gt=0)
    #: ``timer``: tick at ``rate_hz`` on the newest state; ``state``: one tick per received
    #: state (with the lockstep simulator: deterministic closed loop).
    trigger: Literal["timer", "state"] = "timer"
    state_source: Literal["truth", "lidar_odom", "estimator"] = "truth"
    estimator_topic: str = "state/estimate"
    #: ``nominal``; ``latest`` (nominal until the learner pushes weights, then hot-swap);
    #: ``oracle`` (the simulator's true parameters); or a path to a model.safetensors file.
    model: str = "latest"
    #: ``select_model`` on ``controller/command`` may name a model file only under this
    #: folder (a ``.safetensors`` file; the path as given, relative to the working
    #: directory, must resolve inside it, links followed). ``model`` above is not limited.
    model_dir: str = "out"
    #: ``select_model oracle`` (the simulator's true parameters): simulation only; the
    #: robot profile turns it off.
    allow_oracle: bool = True
    #: Refuse pushed models whose architecture fingerprint differs from this (empty: any).
    expected_architecture: str = ""
    max_state_age_s: float = Field(default=0.2, gt=0)
    #: Command the robot from start-up; otherwise wait for ``activate`` on ``controller/command``.
    autostart: bool = True
    law: IdaPbcParams = Field(default_factory=lambda: IdaPbcParams(input_limit=10.0))
    reference: ReferenceSection = Field(default_factory=ReferenceSection)
    #: When a pushed model may take over and when a driving one is reverted
    #: (``dlfo.control.guard.GuardParams``; see the controller's module docstring).
    guard: GuardParams = Field(default_factory=GuardParams)
    #: When the driving model's live prediction error reports a change of the robot's
    #: dynamics on ``model/change`` (``dlfo.control.params.ChangeParams``; runs with the
    #: guard's passes, so not with ``guard.enabled=false``).
    change: ChangeParams = Field(default_factory=ChangeParams)


#: A finite number (no inf, no nan).
Finite = Annotated[float, Field(allow_inf_nan=False)]


class StabilizationSection(Section):
    """Pose stabilisation in the demo's evaluation: the robot is placed at each start at
    rest and the controller brings it to the origin pose (0 m, 0 m, 0 deg)."""

    #: Start poses (x [m], y [m], yaw [deg]), driven and reported in this order.
    starts: list[tuple[Finite, Finite, Finite]] = Field(
        default_factory=lambda: [(-5.0, -5.0, 60.0), (-5.0, 5.0, 45.0), (5.0, -5.0, -120.0), (5.0, -5.0, 120.0),
                                 (6.0, 0.0, 90.0)], min_length=1)
    #: How long each run lasts [s]; the final distance and yaw are taken at its end.
    duration_s: float = Field(default=30.0, gt=0, allow_inf_nan=False)


class TrackedReferenceSection(ReferenceSection):
    """A reference tracked in the demo's evaluation: the controller's reference
    (:class:`ReferenceSection`, built by ``dlfo.config.factories.reference_from_config``),
    a circle (``radius_m``, ``period_s``, ``center``) or a lemniscate (``a_m``,
    ``period_s``, ``center``), and how long it is driven. The robot starts at rest on the
    reference's pose at time 0."""

    kind: Literal["circle", "lemniscate"]
    #: How long the reference is driven [s]; None: two periods.
    duration_s: float | None = Field(default=None, gt=0, allow_inf_nan=False)
    #: The tracking errors count from this time on [s] (the robot joins the reference
    #: first); None: one period.
    settle_s: float | None = Field(default=None, ge=0, allow_inf_nan=False)

    @property
    def effective_duration_s(self) -> float:
        return self.duration_s if self.duration_s is not None else 2.0 * self.period_s

    @property
    def effective_settle_s(self) -> float:
        return self.settle_s if self.settle_s is not None else self.period_s

    @model_validator(mode="after")
    def _settle_before_end(self) -> TrackedReferenceSection:
        if self.effective_settle_s >= self.effective_duration_s:
            raise ValueError(f"settle_s ({self.effective_settle_s:g} s) must be shorter than duration_s "
                             f"({self.effective_duration_s:g} s): no tracking error would count")
        return self


#: Name of a tracked reference: it labels the report's rows, plots and checks.
ExperimentName = Annotated[str, Field(pattern=r"^[A-Za-z0-9_\-]+$")]


class AdaptationScenarioSection(Section):
    """``dlfo demo --scenario payload-change``: the robot tracks one reference without
    stopping while a payload is added and later removed; the learner adapts the model on
    the driving (``learner.adapt``) and the controller swaps it in. Times are simulated
    seconds from the start of the tracking."""

    #: Payload mass [kg] and its centre of mass in the body frame [m].
    payload_mass_kg: float = Field(default=8.0, gt=0)
    payload_offset_m: tuple[float, float, float] = (0.1, 0.0, 0.12)
    #: Tracking before the errors count (the start's transient) [s].
    settle_s: float = Field(default=10.0, ge=0)
    #: Tracking measured before the payload is added (the pre-change RMSE) [s].
    before_s: float = Field(default=20.0, gt=0)
    #: Driving after each change (added, then removed) [s].
    after_s: float = Field(default=75.0, gt=0)
    #: Length of the sliding period whose RMSE decides when tracking has recovered, and of
    #: the "first seconds after the change" figure [s].
    window_s: float = Field(default=10.0, gt=0)
    #: Checks: recovery within this much driving after each change [s] ...
    check_recover_s: float = Field(default=60.0, gt=0)
    #: ... to at most this multiple of the pre-change RMSE (also the recovery's threshold) ...
    check_recovered_over_before_max: float = Field(default=1.5, gt=1)
    #: ... and an adapted RMSE of at most this multiple of the oracle's with the same payload.
    check_adapted_over_oracle_max: float = Field(default=1.5, gt=0)

    @model_validator(mode="after")
    def _fits(self) -> AdaptationScenarioSection:
        if self.window_s > self.before_s or self.window_s >= self.after_s:
            raise ValueError(f"window_s={self.window_s} must fit in before_s={self.before_s} "
                             f"and after_s={self.after_s}")
        return self


class EvaluationSection(Section):
    """What the demo evaluates each model on (``demo.evaluation``): pose stabilisation
    from every start, then tracking of every reference. The defaults are the demo's
    scenario: five starts, 30 s each, a circle (2 m, 20 s) and a lemniscate (2 m, 30 s),
    each driven for two periods, errors over the second."""

    stabilization: StabilizationSection = Field(default_factory=StabilizationSection)
    #: Tracked references by name (``report.json`` ``tracking.<name>``, the check
    #: ``<name>_learned_over_nominal``). A config that sets this mapping replaces the
    #: default references, so each entry needs its ``kind``.
    tracking: dict[ExperimentName, TrackedReferenceSection] = Field(
        default_factory=lambda: {
            "circle": TrackedReferenceSection(kind="circle", radius_m=2.0, period_s=20.0),
            "lemniscate": TrackedReferenceSection(kind="lemniscate", a_m=2.0, period_s=30.0),
        }, min_length=1)
    #: The reference tracked around the payload change of ``--scenario payload-change``
    #: (a name in ``tracking``); empty: ``lemniscate`` when tracked, else the first.
    adaptation_reference: str = ""

    @property
    def adaptation_name(self) -> str:
        if self.adaptation_reference:
            return self.adaptation_reference
        return "lemniscate" if "lemniscate" in self.tracking else next(iter(self.tracking))

    @model_validator(mode="after")
    def _adaptation_tracked(self) -> EvaluationSection:
        if self.adaptation_reference and self.adaptation_reference not in self.tracking:
            raise ValueError(f"adaptation_reference {self.adaptation_reference!r} is not a tracked reference "
                             f"(tracking: {', '.join(self.tracking)})")
        return self


class DemoSection(Section):
    """The end-to-end demo."""

    output_dir: str = "out"
    run_name: str = ""
    #: Models compared in the evaluation (``nominal``, ``learned``, ``oracle``).
    models: list[Literal["nominal", "learned", "oracle"]] = Field(
        default_factory=lambda: ["nominal", "learned", "oracle"])
    #: World of the closed-loop evaluation (the collection uses ``sim.world``).
    evaluation_world: str = "empty"
    #: Longest wait for the learner's model trained on all trajectories [s].
    learn_timeout_s: float = Field(default=300.0, gt=0)
    #: The experiments of the evaluation: stabilisation starts and tracked references.
    evaluation: EvaluationSection = Field(default_factory=EvaluationSection)
    #: The payload-change scenario (``--scenario payload-change``).
    adaptation: AdaptationScenarioSection = Field(default_factory=AdaptationScenarioSection)
    # -- success checks (``dlfo demo`` exits 1 when one fails; recorded in report.json) --
    #: Largest learned/nominal tracking position RMSE ratio, on each reference.
    check_learned_over_nominal_max: float = Field(default=0.25, gt=0)
    #: Largest final distance [m] and |yaw| [deg] of learned-model stabilisation, every start.
    check_stabilization_dist_m: float = Field(default=0.02, gt=0)
    check_stabilization_yaw_deg: float = Field(default=3.0, gt=0)
    #: Largest held-out open-loop position error [m] of the published model (true states).
    check_heldout_pos_err_m: float = Field(default=0.05, gt=0)


#: How much of a stream to keep: ``all``, ``off``, or an integer k (every k-th message).
Every = Literal["all", "off"] | Annotated[int, Field(ge=1)]


class RecordRule(Section):
    """What the recorder keeps of one stream; a field left unset inherits (the order is
    in :class:`dlfo.recording.mcaplog.RecordPolicy`)."""

    #: The bus payload, byte for byte (``dlfo replay``, training, ``Recording.from_mcap``).
    payload: Every | None = None
    #: The channels Foxglove and the MCAP libraries read (JSON mirror, foxglove.* views).
    view: Every | None = None


class PhaseRules(Section):
    """Rules that apply while an experiment is in one phase (``run/phase``)."""

    #: Delivery class (``command``, ``sensor``, ``state``, ``event``, ``artifact``,
    #: ``journal``) -> rule.
    classes: dict[str, RecordRule] = Field(default_factory=dict)
    #: Topic name (``lidar/points``) -> rule; wins over the topic's class.
    topics: dict[str, RecordRule] = Field(default_factory=dict)


#: Built-in rules under the configured ones (a configured field wins over the built-in one):
#: one copy of each sweep per topic, the raw clouds as the payload (training registers
#: them offline), the filtered scan as the Foxglove point cloud.
DEFAULT_RULES: dict[str, RecordRule] = {
    "lidar/points": RecordRule(payload="all", view="off"),
    "lidar/scan": RecordRule(payload="off", view="all"),
}
#: Built-in phase rules: closed-loop evaluations keep no raw sweeps and every 20th scan
#: (one a second at 20 Hz): they are for tracking, not for learning.
DEFAULT_PHASES: dict[str, PhaseRules] = {
    "evaluate": PhaseRules(topics={"lidar/points": RecordRule(payload="off"), "lidar/scan": RecordRule(view=20)}),
}


class RecorderSection(Section):
    """The MCAP recorder (file layout: :mod:`dlfo.recording.mcaplog`)."""

    output: Path = Path("out/recording.mcap")
    #: Key expressions recorded; the default is every dlfo topic of every robot.
    topics: list[str] = Field(default_factory=lambda: ["dlfo/**"])
    #: Close the open chunk and flush the file at least this often [s]: the most data a
    #: SIGKILL can lose.
    flush_period_s: float = Field(default=1.0, gt=0, le=10)
    chunk_size_bytes: int = Field(default=4 << 20, ge=1024)
    compression: Literal["zstd", "lz4", "none"] = "zstd"
    #: Write the readable channels (JSON mirrors, foxglove.* views) at all.
    foxglove_views: bool = True
    #: Downsample clouds in the Foxglove view to at most this many points (0: all).
    foxglove_max_points: int = Field(default=20000, ge=0)
    #: Clock of log times and view stamps: ``sim`` (simulation time, the lockstep
    #: simulator's stamps), ``wall`` (UNIX time), or ``auto``: ``sim`` when
    #: ``sim.clock`` is ``lockstep``.
    time_base: Literal["auto", "sim", "wall"] = "auto"
    #: What to keep of each stream, per delivery class and per topic name, e.g.
    #: ``--set recorder.rules.lidar/points.payload=5`` (every 5th raw sweep). Layered
    #: over :data:`DEFAULT_RULES`; a field set nowhere keeps everything.
    classes: dict[str, RecordRule] = Field(default_factory=dict)
    rules: dict[str, RecordRule] = Field(default_factory=dict)
    #: Rules per experiment phase (announced on ``run/phase``), over the rules above and
    #: layered over :data:`DEFAULT_PHASES`, e.g. ``--set
    #: recorder.phases.evaluate.topics.lidar/points.payload=all`` keeps raw sweeps there.
    phases: dict[str, PhaseRules] = Field(default_factory=dict)


class ViewSection(Section):
    """The live Foxglove view (``dlfo view``): a WebSocket server fed from the bus."""

    host: str = "127.0.0.1"
    port: int = Field(default=8765, ge=0, le=65535)
    #: Send every k-th cloud of each cloud topic, with at most this many points.
    cloud_every: int = Field(default=2, ge=1)
    cloud_max_points: int = Field(default=8000, ge=0)
    #: Raw sweeps (``lidar/points``) as well as the filtered scans.
    raw_clouds: bool = False
    #: Longest actual path kept and sent [poses], one pose per this many states.
    path_poses: int = Field(default=600, ge=2)
    path_every: int = Field(default=4, ge=1)
    #: Clock of the stamps sent (as in ``recorder.time_base``); with ``sim`` the server
    #: also broadcasts simulation time to the app.
    time_base: Literal["auto", "sim", "wall"] = "auto"
    #: Outgoing messages buffered per client; the oldest data is dropped beyond it.
    backlog: int = Field(default=256, ge=16)


Ros2Qos = Literal["sensor_data", "reliable", "transient_local", "system_default"]


class Ros2BridgeSection(Section):
    """The ROS 2 bridge (``dlfo run ros2_bridge``): a ROS 2 robot's topics on the dlfo bus.

    The defaults are a Clearpath Jackal on ROS 2 Jazzy (robot namespace ``/j100_0000``).
    Topic names without a leading ``/`` are taken under ``namespace``.
    """

    namespace: str = "/j100_0000"
    #: ROS_DOMAIN_ID of the robot (None: the environment's, else 0).
    domain_id: int | None = Field(default=None, ge=0, le=232)
    node_name: str = Field(default="dlfo_bridge", pattern=r"^[A-Za-z][A-Za-z0-9_]*$")
    # -- in from ROS 2
    cloud_topic: str = Field(default="sensors/lidar3d_0/points", min_length=1)
    joint_states_topic: str = Field(default="platform/joint_states", min_length=1)
    #: nav_msgs/Odometry published on ``state/odom`` (the controller takes it with
    #: ``controller.state_source=estimator`` and ``controller.estimator_topic=state/odom``).
    odom_topic: str = Field(default="platform/odom/filtered", min_length=1)
    estop_topic: str = Field(default="platform/emergency_stop", min_length=1)
    #: Wheel joints averaged into the left and right wheel speed, matched by name.
    left_joints: list[str] = Field(default_factory=lambda: list(JACKAL_LEFT_WHEEL_JOINTS))
    right_joints: list[str] = Field(default_factory=lambda: list(JACKAL_RIGHT_WHEEL_JOINTS))
    #: Take the LiDAR extrinsic from ``tf_static_topic`` (``base_frame`` -> the cloud's frame)
    #: when it is published and tf2_msgs is installed; otherwise (said at WARN, in the status's
    #: ``extrinsic_source`` and as a ``tf_static_unavailable`` diagnostic)
    #: ``lidar_ingest.extrinsic_xyz/rpy``.
    use_tf_static: bool = True
    #: Clearpath's robot_state_publisher remaps /tf_static to ``tf_static`` under the robot's
    #: namespace (Clearpath's description.launch.py); ``/tf_static`` for a robot without one.
    tf_static_topic: str = Field(default="tf_static", min_length=1)
    #: Clouds for this long without a transform to their frame -> the configured extrinsic
    #: is said to be used (WARN, diagnostic) [s].
    tf_static_wait_s: float = Field(default=3.0, gt=0)
    base_frame: str = "base_link"
    # -- out to ROS 2
    cmd_vel_topic: str = Field(default="cmd_vel", min_length=1)
    #: ``TwistStamped`` (Jazzy) or ``Twist`` (Humble and older).
    cmd_vel_type: Literal["TwistStamped", "Twist"] = "TwistStamped"
    cmd_vel_frame_id: str = "base_link"
    # -- QoS of each stream and the history depth of all
    cloud_qos: Ros2Qos = "sensor_data"
    #: Take clouds serialized (an rclpy ``raw`` subscription) and read the CDR directly, the
    #: points without a copy through rclpy's ``array.array``; false: rclpy's message objects.
    cloud_raw: bool = True
    #: Allocations below this many MiB come from malloc's heap, and up to this much freed
    #: heap is kept (glibc ``mallopt``; at most 32): each cloud's buffers are then reused,
    #: not mapped and faulted in anew. 0: glibc's defaults.
    malloc_keep_mb: float = Field(default=32.0, ge=0.0, le=32.0)
    joint_states_qos: Ros2Qos = "sensor_data"
    odom_qos: Ros2Qos = "sensor_data"
    estop_qos: Ros2Qos = "sensor_data"
    cmd_vel_qos: Ros2Qos = "reliable"
    qos_depth: int = Field(default=10, ge=1)
    # -- the platform's kinematics, as in the robot's diff_drive_controller configuration: it
    # runs a twist (v, w) as the wheel speeds (v -+ w b / 2) / r, with b = wheel_separation_m x
    # wheel_separation_multiplier and r = wheel_radius_m x wheel_radius_multiplier, and the
    # bridge sends the twist whose wheel speeds are dlfo's set-points. Defaults: a Clearpath
    # J100 (Clearpath's j100 control.yaml: wheel_separation 0.37559, wheel_separation_multiplier
    # 1.5, wheel_radius 0.098, left/right_wheel_radius_multiplier 1.0). These are not the
    # model's geometry (sim.robot.wheels): the multiplier stands for the skid of four wheels.
    wheel_separation_m: float = Field(default=0.37559, gt=0)
    wheel_separation_multiplier: float = Field(default=1.5, gt=0)
    wheel_radius_m: float = Field(default=JACKAL_WHEEL_RADIUS_M, gt=0)
    wheel_radius_multiplier: float = Field(default=1.0, gt=0)
    # -- the twist limits (defaults: Clearpath's j100 control.yaml, linear.x and angular.z)
    max_linear_mps: float = Field(default=2.0, gt=0)
    max_angular_radps: float = Field(default=4.0, gt=0)
    max_linear_accel_mps2: float = Field(default=20.0, gt=0)
    max_angular_accel_radps2: float = Field(default=25.0, gt=0)
    max_wheel_speed_radps: float = Field(default=20.0, gt=0)
    #: Refuse (do not saturate) wheel-speed increments beyond this [rad/s].
    refuse_delta_omega_radps: float = Field(default=60.0, gt=0)
    #: Control period the rate limits assume when command stamps do not give one [s].
    control_period_s: float = Field(default=0.05, gt=0)
    #: No dlfo command for this long -> one zero twist and a diagnostic [s] (wall clock);
    #: below the platform's own cmd_vel_timeout (0.5 s in Clearpath's j100 control.yaml).
    watchdog_s: float = Field(default=0.25, gt=0)
    #: Publish clouds lossless on the bus (data collection with a lockstep stand-in).
    lossless: bool = False
    # -- simulation only (the stand-in Jackal; empty on a real robot)
    #: Ground-truth nav_msgs/Odometry: published on ``state/truth`` and as the true state
    #: after each interval in ``robot/applied``.
    truth_topic: str = ""
    #: std_msgs/String topic that ``sim/command`` is forwarded to (JSON).
    sim_command_topic: str = ""

    @property
    def effective_separation_m(self) -> float:
        """The wheel separation the platform runs a twist with [m]."""
        return self.wheel_separation_m * self.wheel_separation_multiplier

    @property
    def effective_radius_m(self) -> float:
        """The wheel radius the platform runs a twist with [m]."""
        return self.wheel_radius_m * self.wheel_radius_multiplier
