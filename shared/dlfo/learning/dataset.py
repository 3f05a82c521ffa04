"""Training data from the bus or from recordings: trajectories of correspondences.

A data set is D trajectories of N control intervals at a fixed ``dt`` (DLFO paper,
Problem 1). For interval n of trajectory d it holds the wheel input u held over the
interval, up to M correspondences (y_n, y_n+1) with target normals, a validity mask (a
missing or failed registration leaves the whole interval masked, never zero-filled), the
initial state x0, and, in simulation, the true states for evaluation.

Where the inputs come from: ``robot/applied`` when the recording has it (what the robot
applied over each interval, published on the recoverable journal class; in simulation it
also carries the true state at the interval's end); otherwise the wheel command the
registration service attached to the interval's pair, or, for a pair without one, the
``cmd/wheels`` command matched by the same rule (:func:`interval_command`: the newest sent
by the end of the interval's first quarter, if sent for this interval).
An interval whose input is unknown (no applied record, or no
command for longer than one interval) is flagged in ``u_mask`` and its pairs are masked:
an input is never guessed, reused past its interval or filled with zeros.

Where the trajectories come from:

- ``collect/events`` (``dlfo collect``): each start event carries x0 and the length;
- otherwise contiguous runs of scans (gaps over ``RUN_GAP_PERIODS`` = 2.5 dt split them),
  x0 = rest at the identity pose, as for a real robot that starts each run standing still.

Where the correspondences come from: recorded ``registration/pairs``; or, for a
recording of raw clouds only (``lidar/points``, or ROS 2 ``sensor_msgs/msg/PointCloud2``
with topics mapped in config), registration is run offline through the same scan
pipeline (:mod:`dlfo.learning.offline`), with the same settings, as the live services.

State vectors are (18,): p (3) [m], R (9, row-major, body to world), v (3) [m/s],
omega (3) [rad/s], as in :mod:`dlfo.model`.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dlfo.config import DlfoConfig
from dlfo.geometry import quat_to_matrix, se3_exp, se3_log
from dlfo.model.data import TrajectorySet
from dlfo.physics.params import (
    JACKAL_LEFT_WHEEL_JOINTS,
    JACKAL_RIGHT_WHEEL_JOINTS,
    JACKAL_TRACK_M,
    JACKAL_WHEEL_RADIUS_M,
    wheels_of_twist,
)
from dlfo.wire import codec
from dlfo.wire import messages as m

log = logging.getLogger(__name__)

#: Scans closer in time than this fraction of dt are the same sample.
STAMP_TOLERANCE = 0.25
#: A pair may span at most this many control intervals (a LiDAR at a quarter of the
#: control rate); its loss then compares the model's motion over those intervals.
MAX_PAIR_SPAN = 4


def state_vector(s: m.RobotState) -> np.ndarray:
    """(18,) state of a RobotState message."""
    R = quat_to_matrix(s.orientation)
    return np.concatenate([s.position, R.reshape(9), s.linear_velocity, s.angular_velocity])


def rest_state() -> np.ndarray:
    """(18,) identity pose, zero twist."""
    return np.concatenate([np.zeros(3), np.eye(3).reshape(9), np.zeros(6)])


class Recording:
    """Decoded dlfo messages of one robot, grouped by topic, sorted by stamp."""

    def __init__(self) -> None:
        self.events: list[m.TrajectoryEvent] = []
        self.pairs: list[m.Correspondences] = []
        self.commands: list[m.WheelCommand] = []
        self.truth: list[m.RobotState] = []
        self.applied: list[m.AppliedInput] = []
        self.clouds: list[m.PointCloud] = []
        self.skipped = 0

    def add(self, topic: str, payload: bytes) -> None:
        wanted = {"collect/events": self.events, "registration/pairs": self.pairs, "cmd/wheels": self.commands,
                  "state/truth": self.truth, "robot/applied": self.applied, "lidar/points": self.clouds}
        target = wanted.get(topic)
        if target is None:
            return
        try:
            target.append(codec.decode(payload))
        except codec.DecodeError:
            self.skipped += 1

    def sort(self) -> None:
        for lst in (self.events, self.pairs, self.commands, self.truth, self.applied, self.clouds):
            lst.sort(key=lambda x: (x.stamp_ns, x.seq))

    @classmethod
    def from_mcap(cls, paths: Iterable[str | Path], robot_id: str | None = None) -> Recording:
        from dlfo.recording.mcaplog import iter_samples

        rec = cls()
        for path in paths:
            for s in iter_samples(path):
                parts = s.key.split("/", 2)
                if len(parts) < 3 or (robot_id and parts[1] != robot_id):
                    continue
                rec.add(parts[2], s.payload)
        rec.sort()
        return rec


class BagError(ValueError):
    """A ROS 2 bag that cannot give training data; the text names the topic, field or setting."""


#: Command message types that carry a body twist (v = linear.x, omega = angular.z).
TWIST_TYPES = ("geometry_msgs/msg/Twist", "geometry_msgs/msg/TwistStamped")


@dataclass
class BagTopics:
    """Where each stream of a ROS 2 bag is (topic names as in the bag)."""

    cloud: str
    command: str
    command_field: str = "data"
    joint_states: str = ""
    left_joints: tuple[str, ...] = JACKAL_LEFT_WHEEL_JOINTS
    right_joints: tuple[str, ...] = JACKAL_RIGHT_WHEEL_JOINTS
    base_frame: str = "base_link"


def _bag_channels(paths: list[Path]) -> dict[str, str]:
    """topic -> message type over all files; :class:`BagError` for a missing or unreadable file."""
    from mcap.reader import make_reader

    out: dict[str, str] = {}
    for path in paths:
        try:
            with open(path, "rb") as f:
                summary = make_reader(f).get_summary()
        except OSError as exc:
            raise BagError(f"cannot read {path}: {exc.strerror or exc}") from None
        except Exception as exc:  # noqa: BLE001 - mcap raises its own errors for bad files
            raise BagError(f"{path} is not a readable MCAP file: {exc}") from None
        if summary is None:
            raise BagError(f"{path} has no MCAP summary (was the recording closed?)")
        schemas = summary.schemas
        for ch in summary.channels.values():
            schema = schemas.get(ch.schema_id)
            out[ch.topic] = schema.name if schema is not None else ""
    return out


def read_ros2_mcap(paths: Iterable[str | Path], *, cloud_topic: str, command_topic: str,
                   command_field: str = "data", extrinsic: np.ndarray | None = None,
                   command_mode: str = "torque", joint_states_topic: str = "",
                   left_joints: Iterable[str] | None = None, right_joints: Iterable[str] | None = None,
                   wheel_radius_m: float = JACKAL_WHEEL_RADIUS_M, track_m: float = JACKAL_TRACK_M,
                   base_frame: str = "base_link", point_time: object = None) -> Recording:
    """A :class:`Recording` from a ROS 2 bag (MCAP): PointCloud2 sweeps and wheel commands.

    Commands (``command_topic``), by message type:

    - ``std_msgs/msg/Float64MultiArray``: ``data[0:2]`` (left, right) in the robot's input
      units (``command_mode``);
    - ``sensor_msgs/msg/JointState``: ``command_field`` ``effort`` (torques: torque mode) or
      ``velocity`` (wheel-speed set-points: velocity mode), the wheel joints matched by name
      (``left_joints`` / ``right_joints``, averaged), never by position;
    - ``geometry_msgs/msg/Twist`` / ``TwistStamped`` (a Jackal's ``cmd_vel``): (v, omega)
      turned into wheel-speed set-points with ``wheel_radius_m`` and ``track_m``.

    Set-points become the Delta-omega input (set-point minus the wheel speed measured on
    ``joint_states_topic`` at the command): they need ``command_mode == "velocity"`` and
    that topic. The LiDAR extrinsic comes from ``/tf_static`` (``base_frame`` -> the clouds'
    frame) when the bag has it, else ``extrinsic``. Per-point times are read as
    ``point_time`` (a :class:`dlfo.registration.pointcloud2.PointTimeSpec`; None: by field
    name and type) says, and each cloud is stamped at its last point as on the bus
    (:func:`dlfo.wire.ros2.cloud_from_pointcloud2`). Stamps follow the one rule for clouds
    (:func:`dlfo.registration.pipeline.cloud_stamp_ns`): the message header's stamp when
    present and > 0, else the log time; commands and wheel speeds are stamped the same way.

    Raises :class:`BagError` naming the file, topic, field or setting when the bag cannot
    give clouds and commands (a missing file, an absent topic, a field the messages do not
    have, a command type that does not fit ``command_mode``, no command at all).
    """
    from dlfo.registration.pipeline import cloud_stamp_ns, iter_ros2_messages
    from dlfo.wire.ros2 import Ros2MessageError, cloud_from_recorded

    files = [Path(p) for p in paths]
    channels = _bag_channels(files)
    known = ", ".join(f"{t} ({channels[t]})" for t in sorted(channels)) or "none"
    for what, topic in (("learner.ros2_cloud_topic", cloud_topic), ("learner.ros2_command_topic", command_topic)):
        if topic not in channels:
            raise BagError(f"{what}={topic!r} is not in the bag; its topics: {known}")
    cmd_type = channels[command_topic]
    setpoints = cmd_type in TWIST_TYPES or (cmd_type == "sensor_msgs/msg/JointState" and command_field == "velocity")
    if cmd_type == "sensor_msgs/msg/JointState" and command_field not in ("effort", "velocity"):
        raise BagError(f"{command_topic} holds JointState: learner.ros2_command_field must be effort (torques) "
                       f"or velocity (wheel-speed set-points), not {command_field!r}")
    if cmd_type == "sensor_msgs/msg/JointState" and command_field == "effort" and command_mode != "torque":
        raise BagError(f"{command_topic}.effort holds torques: set sim.input.mode=torque")
    if setpoints:
        if command_mode != "velocity":
            raise BagError(f"{command_topic} ({cmd_type}{'.velocity' if 'Joint' in cmd_type else ''}) holds "
                           "wheel-speed set-points, not torques: set sim.input.mode=velocity")
        if joint_states_topic not in channels:
            raise BagError(f"wheel-speed set-points on {command_topic} need the measured wheel speeds: "
                           f"ros2_bridge.joint_states_topic={joint_states_topic!r} is not in the bag; its topics: "
                           f"{known}")
    left = tuple(left_joints or BagTopics("", "").left_joints)
    right = tuple(right_joints or BagTopics("", "").right_joints)
    T = np.eye(4) if extrinsic is None else np.asarray(extrinsic, dtype=float)
    wanted = [cloud_topic, command_topic] + ([joint_states_topic] if setpoints else [])
    wanted += ["/tf_static"] if "/tf_static" in channels else []
    rec = Recording()
    raw: list[tuple[int, float, float, bool]] = []  # (stamp, left, right, is set-point)
    measured: list[tuple[int, float, float]] = []
    clouds: list[m.PointCloud] = []
    static: list = []
    problems: dict[str, str] = {}
    for path in files:
        for topic, log_time, ros in iter_ros2_messages(str(path), wanted):
            if topic == "/tf_static":
                static += list(getattr(ros, "transforms", []))
                continue
            stamp = cloud_stamp_ns(ros, log_time)
            if topic == cloud_topic:
                try:
                    clouds.append(cloud_from_recorded(ros, log_time, np.eye(4), topic=topic, point_time=point_time))
                except Ros2MessageError as exc:
                    rec.skipped += 1
                    problems.setdefault(topic, str(exc))
                continue
            try:
                if topic == joint_states_topic and topic != command_topic:
                    measured.append((stamp, *_wheels(ros, "velocity", left, right, topic)))
                    continue
                values = _command_values(ros, cmd_type, command_field, left, right, topic, wheel_radius_m, track_m)
            except BagError as exc:
                rec.skipped += 1
                problems.setdefault(topic, str(exc))
                continue
            raw.append((stamp, values[0], values[1], setpoints))
            if topic == joint_states_topic:
                measured.append((stamp, *_wheels(ros, "velocity", left, right, topic)))
    if not raw:
        why = problems.get(command_topic, "no message")
        raise BagError(f"no usable command on {command_topic} ({cmd_type}): {why}")
    if not clouds:
        raise BagError(f"no usable cloud on {cloud_topic}: {problems.get(cloud_topic, 'no message')}")
    frame = clouds[0].frame_id
    if static:
        from dlfo.wire.ros2 import extrinsic_from_transforms

        T_tf = extrinsic_from_transforms(static, base_frame, frame)
        if T_tf is not None:
            T = T_tf
            log.info("LiDAR extrinsic from /tf_static (%s -> %s)", frame, base_frame)
        else:
            log.warning("/tf_static has no chain from %s to %s: the configured extrinsic is used", frame, base_frame)
    for cloud in clouds:
        cloud.extrinsic = np.asarray(T, dtype="<f8")
    rec.clouds = clouds
    if setpoints and not measured:
        why = problems.get(joint_states_topic, "no message")
        raise BagError(f"no usable wheel speed on {joint_states_topic}: {why} (ros2_bridge.left_joints/right_joints)")
    rec.commands = _commands(raw, sorted(measured), command_mode)
    if not rec.commands:
        raise BagError(f"no command on {command_topic} has a wheel speed measured on {joint_states_topic} before it")
    rec.sort()
    return rec


def _wheels(ros: object, what: str, left: tuple[str, ...], right: tuple[str, ...], topic: str) -> tuple[float, float]:
    from dlfo.wire.ros2 import Ros2MessageError, wheel_values

    try:
        return wheel_values(list(getattr(ros, "name", [])), list(getattr(ros, what, []) or []), left, right,
                            what=what, topic=topic)
    except Ros2MessageError as exc:
        raise BagError(str(exc)) from None


def _command_values(ros: object, cmd_type: str, field_name: str, left: tuple[str, ...], right: tuple[str, ...],
                    topic: str, r: float, b: float) -> tuple[float, float]:
    """(left, right) of one command message: inputs, or wheel-speed set-points [rad/s]."""
    if cmd_type in TWIST_TYPES:
        tw = getattr(ros, "twist", ros)
        v, w = float(tw.linear.x), float(tw.angular.z)
        if not (np.isfinite(v) and np.isfinite(w)):
            raise BagError(f"{topic}: twist is not finite")
        return wheels_of_twist(v, w, r, b)
    if cmd_type == "sensor_msgs/msg/JointState":
        return _wheels(ros, field_name, left, right, topic)
    if not hasattr(ros, field_name):
        raise BagError(f"{topic} ({cmd_type}) has no field {field_name!r} (learner.ros2_command_field)")
    values = list(getattr(ros, field_name) or [])
    if len(values) < 2 or not np.all(np.isfinite(values[:2])):
        raise BagError(f"{topic}.{field_name} holds {len(values)} values, not a finite (left, right) pair")
    return float(values[0]), float(values[1])


def _commands(raw: list[tuple[int, float, float, bool]], measured: list[tuple[int, float, float]],
              mode: str) -> list[m.WheelCommand]:
    """WheelCommands; set-points become Delta omega against the newest wheel speed measured
    at or before each command (commands before the first measurement are dropped)."""
    stamps = np.array([s for s, _l, _r in measured], dtype=np.int64)
    out = []
    for stamp, a, c, is_setpoint in raw:
        if is_setpoint:
            i = int(np.searchsorted(stamps, stamp, side="right")) - 1
            if i < 0:
                continue
            a, c = a - measured[i][1], c - measured[i][2]
        out.append(m.WheelCommand(stamp_ns=stamp, mode=mode, left=float(a), right=float(c)))
    return out


#: A pause between consecutive scans longer than this many periods splits a run of scans
#: into two (it is not one interval, and no trajectory spans it).
RUN_GAP_PERIODS = 2.5


def splits_run(gap_s: float | np.ndarray, dt: float) -> bool | np.ndarray:
    """Does a pause of ``gap_s`` [s] (a float or an array) between consecutive scans split
    a run of scans taken every ``dt`` [s]? (More than :data:`RUN_GAP_PERIODS` periods.)"""
    return gap_s > RUN_GAP_PERIODS * dt


def _runs(stamps_ns: list[int], dt: float) -> list[list[int]]:
    """Sorted scan stamps [ns] cut into runs at the pauses that :func:`splits_run`."""
    runs: list[list[int]] = []
    for st in stamps_ns:
        if runs and not splits_run((st - runs[-1][-1]) / 1e9, dt):
            runs[-1].append(st)
        else:
            runs.append([st])
    return runs


def bag_dt(rec: Recording) -> float | None:
    """The LiDAR period of a recording [s]: the median interval between clouds within runs
    (pauses that :func:`splits_run` at the first estimate are not intervals)."""
    stamps = np.array(sorted(c.stamp_ns for c in rec.clouds), dtype=np.int64)
    if stamps.size < 3:
        return None
    gaps = np.diff(stamps) / 1e9
    gaps = gaps[gaps > 0]
    if gaps.size == 0:
        return None
    first = float(np.median(gaps))
    return float(np.median(gaps[~splits_run(gaps, first)]))


def split_continuous(rec: Recording, *, dt: float, steps: int, min_trajectories: int) -> int:
    """Cut a recording without trajectory marks whose runs of scans (split at the pauses
    that :func:`splits_run`) are fewer than ``min_trajectories`` into trajectories of ``steps``
    intervals, as ``collect/events`` start marks (x0 unknown: rest). Returns how many
    trajectories it made (0: the recording has marks or enough runs, nothing changed)."""
    if rec.events:
        return 0
    runs = [r for r in _runs(sorted({c.stamp_ns for c in rec.clouds}), dt) if len(r) > 2]
    if len(runs) >= min_trajectories:
        return 0
    events = []
    for run in runs:
        for k in range(0, len(run) - steps, steps):  # whole chunks of steps intervals only
            events.append(m.TrajectoryEvent(stamp_ns=run[k], event="start", index=len(events), steps=steps, dt_s=dt))
    rec.events = events
    return len(events)


def interval_command(stamps_ns: np.ndarray, start_ns: int, dt: float) -> int | None:
    """Index of the command that drove the interval starting at ``start_ns`` [ns] of
    length ``dt`` [s], among commands stamped ``stamps_ns`` (sorted, int64 [ns]): the newest
    one sent by the end of the interval's first quarter, if it was sent for this interval
    (later than one interval before that), not held over from an earlier one; else None.

    The one rule: the registration service attaches this command to each pair, and a data
    set built from ``cmd/wheels`` uses it where a pair carries none."""
    tol = int(STAMP_TOLERANCE * dt * 1e9)
    i = int(np.searchsorted(stamps_ns, start_ns + tol, side="right")) - 1
    if i >= 0 and stamps_ns[i] > start_ns - int(round(dt * 1e9)) + tol:
        return i
    return None


def recording_dt(rec: Recording) -> float | None:
    """The control interval [s] the trajectories were driven at, as their start events
    carry it (``TrajectoryEvent.dt_s``; the newest when they differ), or None without
    events."""
    starts = [e for e in rec.events if e.event == "start"]
    return float(starts[-1].dt_s) if starts else None


def recording_input_mode(rec: Recording) -> str | None:
    """What the recorded inputs are ("torque" or "velocity", the spelling of
    ``AppliedInput.mode`` and ``WheelCommand.mode``): from the applied inputs when there
    are any, else the commands; the newest when they differ; None without inputs."""
    inputs = rec.applied or rec.commands
    return str(inputs[-1].mode) if inputs else None


def _segments(rec: Recording, dt: float) -> list[tuple[int, int, np.ndarray]]:
    """(start stamp, N, x0) per trajectory."""
    starts = [e for e in rec.events if e.event == "start"]
    if starts:
        out = []
        for e in starts:
            x0 = state_vector(e.initial_state) if e.initial_state is not None else rest_state()
            stamp = e.initial_state.stamp_ns if e.initial_state is not None else e.stamp_ns
            out.append((stamp, e.steps, x0))
        return out
    stamps = sorted({p.scan_stamps_ns[0] for p in rec.pairs} | {p.scan_stamps_ns[1] for p in rec.pairs})
    stamps = stamps or [c.stamp_ns for c in rec.clouds]
    return [(run[0], len(run) - 1, rest_state()) for run in _runs(stamps, dt) if len(run) > 2]


def build_trajectories(rec: Recording, *, m_corr: int, dt: float | None = None, steps: int | None = None,
                       cfg: DlfoConfig | None = None) -> TrajectorySet:
    """Arrange a recording into a :class:`TrajectorySet` (see module docstring).

    ``dt`` [s]: the interval the recording's start events carry (:func:`recording_dt`)
    when not given; a recording without events needs it. Trajectories are cut to a common
    N: ``steps``, or the shortest trajectory. A recording
    of raw clouds without pairs is registered first (:func:`dlfo.learning.offline.register_offline`)
    with the ``lidar_ingest`` and ``registration`` settings of ``cfg`` (default: the
    default config).
    """
    dt = dt if dt is not None else recording_dt(rec)
    if dt is None:
        raise ValueError("the recording carries no control interval (no collect events): give dt")
    if not rec.pairs and rec.clouds:
        from dlfo.learning.offline import register_offline

        rec.pairs = register_offline(rec.clouds, cfg if cfg is not None else DlfoConfig(), m_corr=m_corr)
    segs = _segments(rec, dt)
    if not segs:
        raise ValueError("the recording holds no trajectory (no collect events, pairs or clouds)")
    n = steps or min(s[1] for s in segs)
    segs = [s for s in segs if s[1] >= n]
    D = len(segs)
    u = np.zeros((D, n, 2))
    u_mask = np.zeros((D, n), bool)
    src = np.zeros((D, n, m_corr, 3), np.float32)
    dst = np.zeros_like(src)
    normals = np.zeros_like(src)
    motion = np.full((D, n, 4, 4), np.nan)  # the registration's Delta T_n of each used pair
    span = np.ones((D, n), np.int64)  # intervals each pair spans
    mask = np.zeros((D, n, m_corr), bool)
    x0 = np.stack([s[2] for s in segs])
    stamps = np.zeros((D, n + 1), np.int64)
    # Inputs and truth: the robot's own record of what it applied, when there is one.
    applied = rec.applied
    truth_src = [a.state_after for a in applied if a.state_after is not None] if applied else rec.truth
    states = np.full((D, n + 1, 18), np.nan) if truth_src else None
    pair_by_start = {p.scan_stamps_ns[0]: p for p in rec.pairs}
    pair_starts = np.array(sorted(pair_by_start), dtype=np.int64)
    cmd_stamps = np.array([c.stamp_ns for c in rec.commands], dtype=np.int64)
    applied_stamps = np.array([a.stamp_ns for a in applied], dtype=np.int64)
    truth_stamps = np.array([s.stamp_ns for s in truth_src], dtype=np.int64)
    tol = int(STAMP_TOLERANCE * dt * 1e9)
    for d, (t0, _, _) in enumerate(segs):
        for k in range(n + 1):
            t = t0 + int(round(k * dt * 1e9))
            stamps[d, k] = t
            if states is not None:
                j = _nearest(truth_stamps, t, tol)
                if k == 0:
                    states[d, k] = x0[d]
                elif j is not None:
                    states[d, k] = state_vector(truth_src[j])
            if k == n:
                break
            j = _nearest(pair_starts, t, tol)
            p = pair_by_start[int(pair_starts[j])] if j is not None else None
            if applied:
                i = _nearest(applied_stamps, t, tol)
                if i is not None:
                    u[d, k], u_mask[d, k] = applied[i].as_array(), True
            elif p is not None and p.command.size == 2:
                # the command registration matched to the pair (the rule of interval_command)
                u[d, k], u_mask[d, k] = p.command, True
            else:
                i = interval_command(cmd_stamps, t, dt)
                if i is not None:
                    u[d, k], u_mask[d, k] = rec.commands[i].as_array(), True
            if p is not None and u_mask[d, k]:
                c = min(p.count, m_corr)
                gap = (p.scan_stamps_ns[1] - p.scan_stamps_ns[0]) / 1e9
                s = int(round(gap / dt))  # a LiDAR slower than the control loop: s intervals
                ok = (p.quality != "poor" and 1 <= s <= MAX_PAIR_SPAN and k + s <= n
                      and abs(gap - s * dt) < STAMP_TOLERANCE * dt)
                if ok and c:
                    src[d, k, :c], dst[d, k, :c] = p.src[:c], p.dst[:c]
                    span[d, k] = s
                    if s == 1:
                        motion[d, k] = p.transform
                    else:  # the pair's motion shared out evenly over the intervals it spans
                        step = se3_exp(se3_log(np.asarray(p.transform, float)) / s)
                        for j in range(k, k + s):
                            if not np.isfinite(motion[d, j]).all():
                                motion[d, j] = step
                    if p.dst_normals.shape[0] >= c:
                        normals[d, k, :c] = p.dst_normals[:c]
                    mask[d, k, :c] = True
    if states is not None and np.isnan(states[:, 1:]).all():
        states = None  # no truth at all (a real robot); partial truth keeps its NaN gaps
    with_pairs = mask.any(-1)
    ts = TrajectorySet(u=u, src=src, dst=dst, normals=normals, mask=mask, x0=x0, dt=dt, stamps=stamps,
                       states=states, u_mask=u_mask, input_mode=recording_input_mode(rec), motion=motion,
                       span=span if (span > 1).any() else None)
    info = {"trajectories": D, "steps": n, "pairs_used": int(with_pairs.sum()),
            "intervals": D * n, "correspondences": int(mask.sum()),
            "intervals_missing_input": int((~u_mask).sum()),
            "input_source": "robot/applied" if applied else "cmd/wheels",
            "pair_span": int(span[with_pairs].max()) if with_pairs.any() else 1,
            "pair_fraction": [round(float(f), 4) for f in ts.covered().mean(axis=1)]}
    log.info("data set: %(trajectories)d trajectories x %(steps)d steps, %(pairs_used)d/%(intervals)d intervals "
             "with pairs, %(intervals_missing_input)d without a known input", info)
    if info["intervals_missing_input"]:
        log.warning("%d of %d intervals have no known input (%s): masked", info["intervals_missing_input"],
                    D * n, info["input_source"])
    ts.info = info
    return ts


def _nearest(sorted_stamps: np.ndarray, t: int, tol: int) -> int | None:
    if sorted_stamps.size == 0:
        return None
    i = int(np.searchsorted(sorted_stamps, t))
    best = None
    for j in (i - 1, i):
        if 0 <= j < sorted_stamps.size and abs(int(sorted_stamps[j]) - t) <= tol:
            if best is None or abs(int(sorted_stamps[j]) - t) < abs(int(sorted_stamps[best]) - t):
                best = j
    return best
