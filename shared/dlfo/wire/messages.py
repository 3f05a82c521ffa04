"""Message models: one pydantic model per topic family.

Every message carries a :class:`Header`-like set of fields: ``stamp_ns`` (source time in
nanoseconds since the UNIX epoch, or simulation time for simulated sources, see
``clock``), ``seq`` (per-publisher sequence number) and ``robot_id``.

Frames: ``world`` (fixed, z up), ``body`` (x forward, y left, z up, origin at the axle
centre), ``lidar`` (the sensor frame; ``extrinsic`` maps it into ``body``), ``odom``
(LiDAR odometry's fixed frame, the body frame at its first scan).
Units: SI (m, s, rad, N m). Quaternions are (w, x, y, z).

Array fields are numpy arrays of fixed little-endian dtype (see :mod:`dlfo.wire.arrays`);
an absent array is an empty one, never ``None``.
"""

from __future__ import annotations

import time
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, FiniteFloat, model_validator

from dlfo.wire.arrays import Array

SCHEMA_VERSION = 1


class Message(BaseModel):
    """Base of every message on the bus."""

    model_config = ConfigDict(extra="forbid", arbitrary_types_allowed=True, frozen=False)

    #: Bumped when a message's fields change incompatibly.
    schema_version: ClassVar[int] = SCHEMA_VERSION

    stamp_ns: int = Field(default_factory=time.time_ns, ge=0, description="source stamp [ns]")
    seq: int = Field(default=0, ge=0, description="per-publisher sequence number")
    robot_id: str = Field(default="jackal0", min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_\-]+$")

    @classmethod
    def type_name(cls) -> str:
        return cls.__name__


def _eye4() -> np.ndarray:
    return np.eye(4)


def _empty(cols: int, dtype: str = "<f4") -> Any:
    return lambda: np.zeros((0, cols), dtype=dtype)


def _check_point_times(points: np.ndarray, times: np.ndarray) -> None:
    """Per-point times: one per point, or none at all (an instantaneous sweep)."""
    n, k = points.shape[0], times.shape[0]
    if k not in (0, n):
        raise ValueError(f"time_offset_s has {k} values for {n} points")


class PointCloud(Message):
    """A raw LiDAR sweep in the sensor frame (``lidar/points``).

    ``stamp_ns`` is the instant of the sweep's last point (a driver's own stamp convention
    is turned into this one where the cloud enters dlfo); ``time_offset_s[i]`` is point
    i's firing instant minus ``stamp_ns`` [s], so <= 0 and empty for an instantaneous
    sweep. Each point is in the sensor frame of its own firing instant (not de-skewed).
    """

    frame_id: str = "lidar"
    #: (N, 3) [m], sensor frame; NaN rows (no return) are allowed, as in organised clouds.
    points: Array("<f4", (None, 3), allow_nonfinite=True)
    intensity: Array("<f4", (None,)) = Field(default_factory=lambda: np.zeros(0, "<f4"))
    #: (N,) or (0,) per-point time [s] relative to ``stamp_ns``.
    time_offset_s: Array("<f4", (None,)) = Field(default_factory=lambda: np.zeros(0, "<f4"))
    extrinsic: Array("<f8", (4, 4)) = Field(default_factory=_eye4)  # sensor -> body
    scan_index: int = Field(default=0, ge=0)

    @model_validator(mode="after")
    def _check_time(self) -> PointCloud:
        _check_point_times(self.points, self.time_offset_s)
        return self


class Scan(Message):
    """A filtered, downsampled scan in the body frame (``lidar/scan``).

    For a sweep with per-point times, ``time_offset_s[i]`` is point i's time from
    ``stamp_ns`` [s] (a voxel's mean) and the point is in the body frame of that instant:
    registration de-skews it. Empty: an instantaneous scan.
    """

    frame_id: str = "body"
    points: Array("<f4", (None, 3))  # (N, 3) [m], body frame
    normals: Array("<f4", (None, 3)) = Field(default_factory=_empty(3))  # (N, 3) or (0, 3)
    time_offset_s: Array("<f4", (None,)) = Field(default_factory=lambda: np.zeros(0, "<f4"))
    source_seq: int = Field(default=0, ge=0)
    source_stamp_ns: int = Field(default=0, ge=0)

    @model_validator(mode="after")
    def _check_time(self) -> Scan:
        _check_point_times(self.points, self.time_offset_s)
        return self


class Correspondences(Message):
    """Point correspondences between two consecutive scans (``registration/pairs``).

    ``src[m]`` is a point of scan n and ``dst[m]`` its match in scan n+1, both in their own
    body frames; ``transform`` maps body(n+1) coordinates into body(n). ``count`` may be
    below the requested M when too few inliers exist; the learner masks the rest.
    """

    src: Array("<f4", (None, 3))  # (M, 3) [m], body frame of scan n
    dst: Array("<f4", (None, 3))  # (M, 3) [m], body frame of scan n+1
    dst_normals: Array("<f4", (None, 3)) = Field(default_factory=_empty(3))  # (M, 3) unit
    requested: int = Field(default=0, ge=0)
    transform: Array("<f8", (4, 4)) = Field(default_factory=_eye4)
    fitness: float = Field(default=0.0, ge=0.0)
    inlier_rmse_m: float = Field(default=0.0, ge=0.0)
    quality: Literal["good", "few_inliers", "poor"] = "good"
    method: str = ""
    scan_stamps_ns: tuple[int, int] = (0, 0)
    scan_seqs: tuple[int, int] = (0, 0)
    command: Array("<f8", (None,)) = Field(default_factory=lambda: np.zeros(0))  # active u
    command_seq: int = Field(default=0, ge=0)

    @property
    def count(self) -> int:
        return int(self.src.shape[0])

    @classmethod
    def from_pair(cls, pair: Any, *, method: str, scan_seqs: tuple[int, int] = (0, 0),
                  command: WheelCommand | None = None) -> Correspondences:
        """The message of a registered pair that has correspondences
        (a :class:`dlfo.registration.pipeline.ScanPair`, not imported here: the messages load
        no numerical stack), as the registration service and offline registration publish
        it; ``command``: the input active over the interval."""
        corr, result = pair.correspondences, pair.result
        if corr is None:
            raise ValueError("a pair without correspondences has no registration/pairs message")
        return cls(
            stamp_ns=pair.stamps_ns[1], src=corr.src, dst=corr.dst, dst_normals=corr.dst_normals,
            requested=corr.requested, transform=result.T_n_next, fitness=result.fitness,
            inlier_rmse_m=result.inlier_rmse_m, quality=str(corr.quality), method=result.method or method,
            scan_stamps_ns=pair.stamps_ns, scan_seqs=scan_seqs,
            command=command.as_array() if command is not None else np.zeros(0),
            command_seq=command.seq if command is not None else 0,
        )


class WheelCommand(Message):
    """Wheel input (``cmd/wheels``): torques [N m] or wheel-speed increments [rad/s]."""

    mode: Literal["torque", "velocity"] = "torque"
    left: float = Field(allow_inf_nan=False)
    right: float = Field(allow_inf_nan=False)
    model_version: str = ""
    #: Stop the wheels, whatever they measure now: zero torque, or in velocity mode zero
    #: wheel-speed set-points (not "no increment", which holds the speeds measured). Sent
    #: for a stale state, a control error, a stopping teleop or collector.
    stop: bool = False

    def as_array(self) -> np.ndarray:
        return np.array([self.left, self.right])


class RobotState(Message):
    """A pose and body twist (``state/truth``, ``state/lidar_odom``)."""

    frame_id: Literal["world", "odom"] = "world"
    position: Array("<f8", (3,))  # [m]
    orientation: Array("<f8", (4,))  # (w, x, y, z), body -> frame_id
    linear_velocity: Array("<f8", (3,)) = Field(default_factory=lambda: np.zeros(3))  # body [m/s]
    angular_velocity: Array("<f8", (3,)) = Field(default_factory=lambda: np.zeros(3))  # body [rad/s]
    sim_time_s: float = 0.0


class AppliedInput(Message):
    """The input the robot actually applied over one control interval (``robot/applied``).

    Published by whatever drives the wheels (the simulator, a robot bridge), once per
    interval, on the journal class: a trainer that misses one gets it again. ``stamp_ns``
    is the interval's start t_k (the stamp of the state the input answers); the input is
    held until t_k + ``dt_s``. ``source`` says where it came from: a command received for
    this interval (``command``), the last command held because none arrived (``hold``), or
    zero after the command watchdog tripped (``watchdog``). ``command_seq`` is the applied
    command's sequence number (0 for ``watchdog``). In simulation ``state_after`` is the
    true state at t_k + ``dt_s``.
    """

    mode: Literal["torque", "velocity"] = "torque"
    left: float = Field(allow_inf_nan=False)
    right: float = Field(allow_inf_nan=False)
    dt_s: float = Field(default=0.05, gt=0)
    source: Literal["command", "hold", "watchdog"] = "command"
    command_seq: int = Field(default=0, ge=0)
    model_version: str = ""
    state_after: RobotState | None = None

    def as_array(self) -> np.ndarray:
        return np.array([self.left, self.right])


class WheelOdometry(Message):
    """Measured wheel speeds (``wheels/odom``) [rad/s]."""

    left: float = Field(allow_inf_nan=False)
    right: float = Field(allow_inf_nan=False)


class ModelWeights(Message):
    """A trained model (``model/weights``): safetensors bytes plus provenance.

    Receivers verify ``sha256`` and ``architecture`` before loading. The payload is
    safetensors, which holds tensors only: loading it never executes code.
    """

    version: int = Field(ge=0)
    sha256: str = Field(pattern=r"^[0-9a-f]{64}$")
    architecture: str = Field(min_length=1, max_length=256)
    format: Literal["safetensors"] = "safetensors"
    metrics: dict[str, float] = Field(default_factory=dict)
    data_window_ns: tuple[int, int] = (0, 0)
    options: dict[str, Any] = Field(default_factory=dict)
    blob: Array("|u1", (None,))


class Diagnostic(Message):
    """A problem report (``diagnostics``)."""

    level: Literal["info", "warn", "error"] = "warn"
    source: str
    code: str
    detail: str = ""
    key: str = ""
    count: int = Field(default=1, ge=0)


class ReferenceTrajectory(Message):
    """A reference (``reference/trajectory``): a goal pose or time-stamped waypoints.

    ``samples`` rows are (t [s], x [m], y [m], yaw [rad]) in the world frame; for
    ``kind == "pose"`` one row (t ignored).
    """

    kind: Literal["pose", "circle", "lemniscate", "waypoints"] = "waypoints"
    samples: Array("<f8", (None, 4))
    params: dict[str, float] = Field(default_factory=dict)
    start_time_ns: int = Field(default=0, ge=0)


class ServiceStatus(Message):
    """Periodic self-report of a service (``status/<service>``)."""

    service: str
    state: Literal["starting", "running", "degraded", "stopping"] = "running"
    #: Every subscription and queryable is declared and the service's model or state is
    #: loaded: the service will not miss what is sent to it from now on.
    ready: bool = False
    pid: int = 0
    uptime_s: float = 0.0
    rates_hz: dict[str, float] = Field(default_factory=dict)
    counters: dict[str, int] = Field(default_factory=dict)
    info: dict[str, Any] = Field(default_factory=dict)


class ControllerStatus(Message):
    """Per-tick report of the controller (``controller/status``)."""

    model_version: str = ""
    reference_kind: str = ""
    #: The state stamp [ns] the reference's time counts from (0: none yet).
    reference_t0_ns: int = 0
    position_error_m: float = 0.0
    yaw_error_rad: float = 0.0
    saturated: bool = False
    matching_residual: float = 0.0
    compute_ms: float = 0.0


class DynamicsChange(Message):
    """The robot's dynamics changed (``model/change``, from the controller): the driving
    model's error rose and stayed above its baseline (:mod:`dlfo.control.change`).

    ``stamp_ns``: when it was detected and ``since_ns`` when the rise began, both on the
    clock of the robot states; ``error_m``: the error level then, ``baseline_m``: the level
    it rose from [m] (``source`` ``prediction``: the live open-loop prediction error of the
    controller's guard; ``tracking``: the position error); ``model_version``: the model
    that drove.
    """

    since_ns: int = Field(ge=0)
    error_m: float = Field(ge=0, allow_inf_nan=False)
    baseline_m: float = Field(ge=0, allow_inf_nan=False)
    model_version: str = ""
    source: Literal["prediction", "tracking"] = "prediction"


class SimCommand(Message):
    """An experiment command to the simulator (``sim/command``).

    * ``reset``: place the robot at rest at ``pose``; ``set_world``: load ``world``, then reset.
    * ``set_payload``: bolt ``payload_mass_kg`` [kg] at ``payload_offset_m`` [m, body frame]
      onto the chassis, replacing any payload (mass 0 removes it). The robot does not stop:
      pose, twist, wheel speeds and the clock carry over, only the dynamics change.
    * ``push``: an external force ``push_force_n`` = (F_x, F_y) [N, world frame] on the
      chassis for ``push_duration_s`` [s, simulated time], then none (a disturbance, not a
      dynamics change). The simulator accepts a duration in (0, 5] s and a force of at most
      1000 N; any other is refused with a ``sim_command_failed`` diagnostic.
    * ``pause``, ``resume``; ``set_lidar`` turns the LiDAR on or off (``lidar``): an
      experiment that reads no clouds saves their casting.

    The simulator checks each action's values against its own limits and reports a refusal
    as a diagnostic; the fields here only need to be finite where noted.
    """

    action: Literal["reset", "set_world", "set_payload", "pause", "resume", "set_lidar", "push"]
    pose: tuple[float, float, float] = (0.0, 0.0, 0.0)  # (x [m], y [m], yaw [rad])
    world: str = ""
    payload_mass_kg: float = 0.0
    payload_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    lidar: bool = True
    push_force_n: tuple[FiniteFloat, FiniteFloat] = (0.0, 0.0)  # (F_x, F_y) [N], world frame
    push_duration_s: float = Field(default=0.0, allow_inf_nan=False)  # [s], simulated time


class ControllerCommand(Message):
    """An experiment command to the controller (``controller/command``).

    ``activate``/``deactivate`` start and stop commanding the robot (an inactive controller
    publishes nothing on ``cmd/wheels``); ``select_model`` switches to ``nominal``,
    ``oracle`` (simulation only), ``latest`` (the newest pushed weights) or a file path.
    """

    action: Literal["activate", "deactivate", "select_model"]
    model: str = ""
    #: With ``select_model`` ``oracle``: the true robot carrying this payload [kg] at this
    #: centre of mass [m, body frame], as the simulator's ``set_payload`` gave it (0: none).
    payload_mass_kg: float = Field(default=0.0, ge=0.0, allow_inf_nan=False)
    payload_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)


class TrajectoryEvent(Message):
    """Marks the start or end of a data-collection trajectory (``collect/events``)."""

    event: Literal["start", "end"]
    index: int = Field(ge=0)
    steps: int = Field(default=0, ge=0)
    dt_s: float = Field(default=0.05, gt=0)
    initial_state: RobotState | None = None


class RunPhase(Message):
    """The phase an experiment enters (``run/phase``), e.g. ``collect`` or ``evaluate``.

    Recorders apply their rules for that phase (``recorder.phases``) from this message on.
    """

    phase: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_\-]+$")
    detail: str = ""


class Tick(Message):
    """A simulated-clock tick in lockstep mode (``sim/clock``)."""

    sim_time_s: float = 0.0
    step: int = 0


#: Every message type, by name, for the codec and the recorder.
MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.__name__: cls
    for cls in (
        PointCloud,
        Scan,
        Correspondences,
        WheelCommand,
        RobotState,
        WheelOdometry,
        AppliedInput,
        ModelWeights,
        Diagnostic,
        ReferenceTrajectory,
        ServiceStatus,
        ControllerStatus,
        DynamicsChange,
        SimCommand,
        ControllerCommand,
        TrajectoryEvent,
        RunPhase,
        Tick,
    )
}
