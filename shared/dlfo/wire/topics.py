"""Topic names, their message types and their delivery class.

Every key expression is ``dlfo/<robot_id>/<topic>``: one workstation can serve several
robots and two robots never collide. The delivery class picks Zenoh QoS in
:mod:`dlfo.runtime.bus`:

- ``command``: priority REAL_TIME, express, congestion DROP (a late command is useless);
- ``sensor``: DROP, and a subscriber keeps only the newest sample (a ring of one);
- ``state``: DROP, every sample delivered in order to a callback;
- ``event``: BLOCK (must arrive: diagnostics, status, trajectory boundaries);
- ``artifact``: BLOCK at low priority with a one-sample publisher cache, so a late joiner
  (a restarted controller) receives the current value. Used for model weights, which are
  multi-fragment messages that DROP would discard under back-pressure.
- ``journal``: BLOCK with a publisher cache of the last samples, heartbeats and
  subscriber-side recovery: a subscriber that misses a sample (a link that closed under
  back-pressure, a restart) gets it again. Used for the learner's training data:
  trajectory boundaries, correspondences and the inputs the robot applied.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from dlfo.wire import messages as m

KEY_ROOT = "dlfo"

DeliveryClass = Literal["command", "sensor", "state", "event", "artifact", "journal"]


@dataclass(frozen=True)
class Topic:
    name: str
    message: type[m.Message]
    delivery: DeliveryClass

    def key(self, robot_id: str) -> str:
        return f"{KEY_ROOT}/{robot_id}/{self.name}"


LIDAR_POINTS = Topic("lidar/points", m.PointCloud, "sensor")
LIDAR_SCAN = Topic("lidar/scan", m.Scan, "sensor")
REGISTRATION_PAIRS = Topic("registration/pairs", m.Correspondences, "journal")
CMD_WHEELS = Topic("cmd/wheels", m.WheelCommand, "command")
STATE_TRUTH = Topic("state/truth", m.RobotState, "state")
STATE_LIDAR_ODOM = Topic("state/lidar_odom", m.RobotState, "state")
#: A real robot's own odometry (its wheel/IMU filter), published by the ROS 2 bridge.
STATE_ODOM = Topic("state/odom", m.RobotState, "state")
WHEELS_ODOM = Topic("wheels/odom", m.WheelOdometry, "state")
MODEL_WEIGHTS = Topic("model/weights", m.ModelWeights, "artifact")
DIAGNOSTICS = Topic("diagnostics", m.Diagnostic, "event")
REFERENCE = Topic("reference/trajectory", m.ReferenceTrajectory, "event")
CONTROLLER_STATUS = Topic("controller/status", m.ControllerStatus, "state")
SIM_COMMAND = Topic("sim/command", m.SimCommand, "event")
CONTROLLER_COMMAND = Topic("controller/command", m.ControllerCommand, "event")
SIM_CLOCK = Topic("sim/clock", m.Tick, "state")
COLLECT_EVENTS = Topic("collect/events", m.TrajectoryEvent, "journal")
ROBOT_APPLIED = Topic("robot/applied", m.AppliedInput, "journal")
RUN_PHASE = Topic("run/phase", m.RunPhase, "event")
#: The controller saw the robot's dynamics change (the driving model's error rose).
MODEL_CHANGE = Topic("model/change", m.DynamicsChange, "event")


def status_topic(service: str) -> Topic:
    """The periodic status topic of one service."""
    return Topic(f"status/{service}", m.ServiceStatus, "event")


ALL_TOPICS: dict[str, Topic] = {
    t.name: t
    for t in (
        LIDAR_POINTS,
        LIDAR_SCAN,
        REGISTRATION_PAIRS,
        CMD_WHEELS,
        STATE_TRUTH,
        STATE_LIDAR_ODOM,
        STATE_ODOM,
        WHEELS_ODOM,
        MODEL_WEIGHTS,
        DIAGNOSTICS,
        REFERENCE,
        CONTROLLER_STATUS,
        SIM_COMMAND,
        CONTROLLER_COMMAND,
        SIM_CLOCK,
        COLLECT_EVENTS,
        ROBOT_APPLIED,
        RUN_PHASE,
        MODEL_CHANGE,
    )
}


class UnknownTopicError(KeyError):
    """A topic name that dlfo does not define."""


def topic_by_name(name: str) -> Topic:
    """Look a topic up by its name (``"cmd/wheels"``) or full key (``"dlfo/r/cmd/wheels"``)."""
    if name in ALL_TOPICS:
        return ALL_TOPICS[name]
    parts = name.split("/")
    if len(parts) >= 3 and parts[0] == KEY_ROOT:
        return topic_by_name("/".join(parts[2:]))
    if parts[0] == "status" and len(parts) == 2:
        return status_topic(parts[1])
    raise UnknownTopicError(f"unknown topic {name!r}; known: {', '.join(sorted(ALL_TOPICS))}")


def split_key(key: str) -> tuple[str, str]:
    """``"dlfo/<robot>/<topic...>"`` -> (robot_id, topic name)."""
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != KEY_ROOT:
        raise UnknownTopicError(f"not a dlfo key: {key!r}")
    return parts[1], "/".join(parts[2:])
