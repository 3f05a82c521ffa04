"""Foxglove-readable views of dlfo messages, shared by the recorder and ``dlfo view``.

A bus payload (:mod:`dlfo.wire.codec`) is dlfo's own binary format, which no viewer decodes.
:class:`ViewConverter` turns each decoded message into messages that Foxglove and the
MCAP libraries read, on these topics (``<robot>`` is the robot id):

==============================  ===========================  ==================================
topic                           schema                       from
==============================  ===========================  ==================================
``/tf``                         ``foxglove.FrameTransform``  ``state/truth`` (``<robot>/world ->
                                                             <robot>/base_link``), the LiDAR
                                                             extrinsic (``base_link -> lidar``)
``/<robot>/lidar/points``,      ``foxglove.PointCloud``      clouds (NaN rows dropped,
``/<robot>/lidar/scan``                                      downsampled to ``max_points``)
``/<robot>/state/truth/pose``   ``foxglove.PoseInFrame``     every state
``/<robot>/reference/path``     ``foxglove.PosesInFrame``    ``reference/trajectory``
``/<robot>/path/actual``        ``foxglove.PosesInFrame``    the driven path since the last
                                                             reference (``path_every`` states)
``/<robot>/diagnostics``        ``foxglove.Log``             ``diagnostics``
``/<robot>/<topic>``            ``dlfo.view.<Type>`` (JSON)  every other message: a JSON mirror
==============================  ===========================  ==================================

A JSON mirror holds the message's fields (arrays as nested lists, so ``position[0]``
plots; NaN as ``null``; model weights without the blob, ``blob_bytes`` instead) plus
``timestamp`` ``{sec, nsec}``. Its JSON schema (:func:`json_schema`) is derived from the
message model and lists every field.

One time base per run (:class:`RunClock`): with the lockstep simulator every stamp is
simulation time. A message whose publisher stamped it on the other clock (service
status and diagnostics carry UNIX time) gets its receive time on the run's clock as
``stamp_ns`` and ``timestamp`` in its views, and keeps its own stamp as
``source_stamp_ns`` and ``source_timestamp``; the bus payload itself is never changed.
"""

from __future__ import annotations

import functools
import math
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import orjson

from dlfo.geometry import matrix_to_quat
from dlfo.wire import messages as m
from dlfo.wire.arrays import ArraySpec, array_specs

#: Stamps at or above this (2001-09-09 in UNIX time) are UNIX time; below it, simulation
#: time (a simulation would have to run for 31 years to reach it).
WALL_MIN_NS = 10**18

TimeBase = Literal["sim", "wall"]


def resolve_time_base(setting: str, sim_clock: str) -> TimeBase:
    """``auto`` follows the simulator: ``sim`` with the lockstep clock, else ``wall``."""
    if setting == "auto":
        return "sim" if sim_clock == "lockstep" else "wall"
    if setting not in ("sim", "wall"):
        raise ValueError(f"time base {setting!r} is not one of auto, sim, wall")
    return setting  # type: ignore[return-value]


class RunClock:
    """The run's one clock, for log times and the stamps of every view.

    ``sim``: the newest simulation stamp seen in any message (the simulator stamps
    states, clouds and ticks; everything else follows it). ``wall``: UNIX time. Log
    times from :meth:`log_time` increase strictly, so messages received at one instant
    (a paused simulator) keep their order. Not thread-safe: callers hold their lock.
    """

    def __init__(self, base: TimeBase) -> None:
        if base not in ("sim", "wall"):
            raise ValueError(f"time base {base!r} is not sim or wall")
        self.base = base
        self._sim_now = 0
        self._last = 0

    @property
    def description(self) -> str:
        return "simulation time [ns] (lockstep simulator)" if self.base == "sim" else "UNIX time [ns]"

    def on_base(self, stamp_ns: int) -> bool:
        """Whether a stamp is on this clock."""
        return (stamp_ns < WALL_MIN_NS) == (self.base == "sim")

    def observe(self, stamp_ns: int) -> None:
        """Advance simulation time to a message's stamp (no effect on the wall clock)."""
        if self.base == "sim" and self._sim_now < stamp_ns < WALL_MIN_NS:
            self._sim_now = stamp_ns

    def log_time(self) -> int:
        """The receive time of a message on this clock (strictly increasing)."""
        now = self._sim_now if self.base == "sim" else time.time_ns()
        self._last = max(now, self._last + 1)
        return self._last

    def stamp_of(self, stamp_ns: int, log_time_ns: int) -> int:
        """A message's stamp on this clock: its own, or its receive time."""
        return stamp_ns if self.on_base(stamp_ns) else log_time_ns


# -- JSON mirrors ---------------------------------------------------------------------

JSON_SCHEMA_PREFIX = "dlfo.view."
_TIME_SCHEMA = {
    "type": "object",
    "description": "stamp on the run's clock (recording metadata 'time')",
    "properties": {"sec": {"type": "integer", "minimum": 0},
                   "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
    "required": ["sec", "nsec"],
    "additionalProperties": False,
}
#: Message types shown through a Foxglove well-known schema instead of a JSON mirror.
NO_MIRROR = (m.PointCloud, m.Scan, m.Diagnostic)


def _array_schema(spec: ArraySpec) -> dict[str, Any]:
    kind = spec.np_dtype.kind
    item: dict[str, Any] = {"type": "number" if kind == "f" else "integer"}
    if kind == "f" and spec.allow_nonfinite:
        item = {"type": ["number", "null"]}
    for dim in reversed(spec.shape):
        item = {"type": "array", "items": item} | ({} if dim is None else {"minItems": dim, "maxItems": dim})
    item["description"] = f"{spec.dtype} array {spec.shape_str}"
    return item


def _walk(node: Any, defs: dict[str, Any]) -> Any:
    """Inline ``$ref`` to nested messages and let numbers be null (NaN in JSON)."""
    if isinstance(node, list):
        return [_walk(n, defs) for n in node]
    if not isinstance(node, dict):
        return node
    ref = node.get("$ref")
    if isinstance(ref, str):
        name = ref.rsplit("/", 1)[-1]
        cls = m.MESSAGE_TYPES.get(name)
        if cls is None:
            return _walk(defs[name], defs)
        return _fields_schema(cls)
    out = {k: _walk(v, defs) for k, v in node.items() if k != "default"}
    if out.get("type") == "number":
        out["type"] = ["number", "null"]
    return out


@functools.cache
def _fields_schema(cls: type[m.Message]) -> dict[str, Any]:
    base = cls.model_json_schema()
    defs = base.get("$defs", {})
    specs = array_specs(cls)
    props: dict[str, Any] = {}
    for name in cls.model_fields:
        if cls is m.ModelWeights and name == "blob":
            props["blob_bytes"] = {"type": "integer", "minimum": 0, "description": "size of the weights blob"}
        elif name in specs:
            props[name] = _array_schema(specs[name])
        else:
            props[name] = _walk(base["properties"][name], defs)
    return {"type": "object", "title": cls.__name__, "properties": props, "required": list(props),
            "additionalProperties": False}


@functools.cache
def json_schema(cls: type[m.Message]) -> dict[str, Any]:
    """The JSON schema of a message type's mirror (self-contained: no ``$ref``)."""
    schema = dict(_fields_schema(cls))
    props = dict(schema["properties"])
    props["timestamp"] = _TIME_SCHEMA
    props["source_stamp_ns"] = {"type": "integer", "minimum": 0,
                                "description": "the publisher's own stamp, when it was on another clock"}
    props["source_timestamp"] = dict(_TIME_SCHEMA, description="source_stamp_ns as a time (a Plot's custom "
                                     "timestamp: learner progress over wall time while the simulator waits)")
    schema.update(title=JSON_SCHEMA_PREFIX + cls.__name__, properties=props,
                  required=[*schema["required"], "timestamp"],
                  description=(cls.__doc__ or "").strip().splitlines()[0])
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    if "$ref" in orjson.dumps(schema).decode():
        raise AssertionError(f"unresolved reference in the {cls.__name__} view schema")
    return schema


def _plain(msg: m.Message) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name in type(msg).model_fields:
        value = getattr(msg, name)
        if isinstance(value, m.Message):
            value = _plain(value)
        elif isinstance(value, float) and not math.isfinite(value):
            value = None
        out[name] = value
    return out


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):  # non-contiguous or big-endian arrays
        return np.ascontiguousarray(obj).astype(obj.dtype.newbyteorder("=")).tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def json_mirror(msg: m.Message, stamp_ns: int) -> bytes:
    """The JSON mirror of a message, stamped ``stamp_ns`` on the run's clock."""
    out = _plain(msg)
    if isinstance(msg, m.ModelWeights):
        out["blob_bytes"] = int(out.pop("blob").nbytes)
    if stamp_ns != msg.stamp_ns:
        out["source_stamp_ns"] = msg.stamp_ns
        out["source_timestamp"] = {"sec": msg.stamp_ns // 1_000_000_000, "nsec": msg.stamp_ns % 1_000_000_000}
        out["stamp_ns"] = stamp_ns
    out["timestamp"] = {"sec": stamp_ns // 1_000_000_000, "nsec": stamp_ns % 1_000_000_000}
    return orjson.dumps(out, default=_default, option=orjson.OPT_SERIALIZE_NUMPY)


# -- view records -----------------------------------------------------------------------


@dataclass(frozen=True)
class ViewSchema:
    """A schema as MCAP and the Foxglove WebSocket protocol carry it."""

    name: str
    encoding: Literal["protobuf", "jsonschema"]
    data: bytes

    @property
    def message_encoding(self) -> str:
        return "protobuf" if self.encoding == "protobuf" else "json"


@dataclass(frozen=True)
class ViewMessage:
    """One readable message: its topic, schema, encoded bytes and stamp (run clock)."""

    topic: str
    schema: ViewSchema
    data: bytes
    stamp_ns: int
    #: The bus key it was derived from.
    source: str


@functools.cache
def mirror_schema(cls: type[m.Message]) -> ViewSchema:
    return ViewSchema(JSON_SCHEMA_PREFIX + cls.__name__, "jsonschema", orjson.dumps(json_schema(cls)))


_LOG_LEVEL = {"info": "Info", "warn": "Warning", "error": "Error"}


class ViewConverter:
    """Turns decoded bus messages into :class:`ViewMessage` s (see module docstring).

    ``frames`` gives the transforms a message implies (kept whatever the recording
    rules say: the 3D scene needs them); ``views`` gives everything else. Stateful: it
    remembers the LiDAR extrinsic (sent on change and once per ``extrinsic_period_s``)
    and the driven path.
    """

    def __init__(self, *, max_points: int = 20000, path_every: int = 5, path_poses: int = 300,
                 path_emit_every: int = 40, extrinsic_period_s: float = 1.0) -> None:
        import foxglove.messages as fm

        self.fm = fm
        self.max_points = max_points
        self.path_every, self.path_emit_every = path_every, path_emit_every
        self._path: dict[str, deque] = {}
        self._path_count: dict[str, int] = {}
        self._path_last: dict[str, np.ndarray] = {}
        self.path_poses = path_poses
        self._extrinsic: dict[str, tuple[bytes, int]] = {}
        self._extrinsic_period_ns = int(extrinsic_period_s * 1e9)
        self._schemas: dict[str, ViewSchema] = {}
        self._reference_seen: dict[str, tuple[int, int]] = {}

    # -- helpers ------------------------------------------------------------------
    def _schema(self, msg: Any) -> ViewSchema:
        name = type(msg).__name__
        schema = self._schemas.get(name)
        if schema is None:
            s = msg.get_schema()
            schema = self._schemas[name] = ViewSchema(s.name, "protobuf", bytes(s.data))
        return schema

    def _out(self, topic: str, msg: Any, stamp_ns: int, source: str) -> ViewMessage:
        return ViewMessage(topic, self._schema(msg), msg.encode(), stamp_ns, source)

    def _ts(self, ns: int) -> Any:
        return self.fm.Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)

    def _vec(self, p: Any) -> Any:
        return self.fm.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2]))

    def _quat(self, q_wxyz: Any) -> Any:
        w, x, y, z = (float(v) for v in q_wxyz)
        return self.fm.Quaternion(w=w, x=x, y=y, z=z)

    def _pose(self, p: Any, q_wxyz: Any) -> Any:
        return self.fm.Pose(position=self._vec(p), orientation=self._quat(q_wxyz))

    @staticmethod
    def _names(key: str) -> tuple[str, str]:
        """(robot id, topic name) of a bus key; foreign keys keep their whole name."""
        parts = key.split("/", 2)
        if len(parts) == 3 and parts[0] == "dlfo":
            return parts[1], parts[2]
        return "robot", key.strip("/")

    # -- transforms -----------------------------------------------------------------
    def frames(self, key: str, msg: m.Message, stamp_ns: int) -> list[ViewMessage]:
        robot, topic = self._names(key)
        fm = self.fm
        if isinstance(msg, m.RobotState) and msg.frame_id == "world" and topic == "state/truth":
            tf = fm.FrameTransform(timestamp=self._ts(stamp_ns), parent_frame_id=f"{robot}/world",
                                   child_frame_id=f"{robot}/base_link", translation=self._vec(msg.position),
                                   rotation=self._quat(msg.orientation))
            return [self._out("/tf", tf, stamp_ns, key)]
        if isinstance(msg, m.PointCloud):
            ext = np.asarray(msg.extrinsic, dtype=float)
            ident = ext.tobytes()
            last = self._extrinsic.get(robot)
            if last is not None and last[0] == ident and stamp_ns - last[1] < self._extrinsic_period_ns:
                return []
            self._extrinsic[robot] = (ident, stamp_ns)
            tf = fm.FrameTransform(timestamp=self._ts(stamp_ns), parent_frame_id=f"{robot}/base_link",
                                   child_frame_id=f"{robot}/lidar", translation=self._vec(ext[:3, 3]),
                                   rotation=self._quat(matrix_to_quat(ext[:3, :3])))
            return [self._out("/tf", tf, stamp_ns, key)]
        return []

    # -- everything else ----------------------------------------------------------------
    def views(self, key: str, msg: m.Message, stamp_ns: int) -> list[ViewMessage]:
        robot, topic = self._names(key)
        base = f"/{robot}/{topic}"
        if isinstance(msg, m.PointCloud):
            return [self.cloud(base, f"{robot}/lidar", msg.points, stamp_ns, key)]
        if isinstance(msg, m.Scan):
            return [self.cloud(base, f"{robot}/base_link", msg.points, stamp_ns, key)]
        if isinstance(msg, m.Diagnostic):
            return [self.log_entry(f"/{robot}/diagnostics", msg, stamp_ns, key)]
        out = [ViewMessage(base, mirror_schema(type(msg)), json_mirror(msg, stamp_ns), stamp_ns, key)]
        if isinstance(msg, m.RobotState):
            frame = f"{robot}/{msg.frame_id}"
            pose = self.fm.PoseInFrame(timestamp=self._ts(stamp_ns), frame_id=frame,
                                       pose=self._pose(msg.position, msg.orientation))
            out.append(self._out(base + "/pose", pose, stamp_ns, key))
            if topic == "state/truth":
                out += self._actual_path(robot, msg, stamp_ns, key)
        elif isinstance(msg, m.ReferenceTrajectory) and len(msg.samples):
            out.append(self._reference(f"/{robot}/reference/path", robot, msg, stamp_ns, key))
            ident = (msg.stamp_ns, msg.seq)
            if self._reference_seen.get(robot) != ident:  # a new reference starts a new driven path
                self._reference_seen[robot] = ident
                self._path.pop(robot, None)
        return out

    def cloud(self, topic: str, frame: str, points: np.ndarray, stamp_ns: int, source: str,
              max_points: int | None = None) -> ViewMessage:
        fm = self.fm
        pts = np.asarray(points, dtype="<f4")
        pts = pts[np.isfinite(pts).all(axis=1)]
        limit = self.max_points if max_points is None else max_points
        if limit and len(pts) > limit:
            pts = pts[:: int(np.ceil(len(pts) / limit))]
        fields = [fm.PackedElementField(name=n, offset=4 * i, type=fm.PackedElementFieldNumericType.Float32)
                  for i, n in enumerate("xyz")]
        cloud = fm.PointCloud(timestamp=self._ts(stamp_ns), frame_id=frame,
                              pose=self._pose((0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0)), point_stride=12,
                              fields=fields, data=np.ascontiguousarray(pts).tobytes())
        return self._out(topic, cloud, stamp_ns, source)

    def log_entry(self, topic: str, d: m.Diagnostic, stamp_ns: int, source: str) -> ViewMessage:
        text = f"{d.code}: {d.detail}" if d.detail else d.code
        if d.key:
            text += f" [{d.key}]"
        if d.count > 1:
            text += f" (x{d.count})"
        level = getattr(self.fm.LogLevel, _LOG_LEVEL.get(d.level, "Unknown"))
        log = self.fm.Log(timestamp=self._ts(stamp_ns), level=level, message=text, name=d.source, file=d.key)
        return self._out(topic, log, stamp_ns, source)

    def _reference(self, topic: str, robot: str, msg: m.ReferenceTrajectory, stamp_ns: int,
                   source: str) -> ViewMessage:
        poses = []
        for _, x, y, yaw in np.asarray(msg.samples, dtype=float):
            poses.append(self._pose((x, y, 0.0), (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))))
        path = self.fm.PosesInFrame(timestamp=self._ts(stamp_ns), frame_id=f"{robot}/world", poses=poses)
        return self._out(topic, path, stamp_ns, source)

    def _actual_path(self, robot: str, msg: m.RobotState, stamp_ns: int, source: str) -> list[ViewMessage]:
        position = np.asarray(msg.position, dtype=float)
        last = self._path_last.get(robot)
        self._path_last[robot] = position
        if last is not None and np.linalg.norm(position - last) > 0.5:  # a reset: start over
            self._path.pop(robot, None)
        path = self._path.setdefault(robot, deque(maxlen=self.path_poses))
        n = self._path_count[robot] = self._path_count.get(robot, -1) + 1
        if n % self.path_every == 0 or not path:
            path.append(self._pose(position, msg.orientation))
        if n % self.path_emit_every:
            return []
        poses = self.fm.PosesInFrame(timestamp=self._ts(stamp_ns), frame_id=f"{robot}/world", poses=list(path))
        return [self._out(f"/{robot}/path/actual", poses, stamp_ns, source)]
