"""MCAP logging of the bus: writing, crash recovery, and reading back for replay.

Layout of a dlfo recording:

- one channel per Zenoh key (``dlfo/<robot>/<topic>``) whose messages are the original
  sample payloads byte for byte (message encoding ``application/vnd.dlfo``), with the
  message model's JSON schema (schema encoding ``jsonschema``, name ``dlfo.<Type>``) and
  the sample's Zenoh encoding in the channel metadata, so a replay republishes exactly
  what was received;
- Foxglove views beside them (``/foxglove/...``), in Foxglove's well-known protobuf
  schemas: ``foxglove.PointCloud`` for clouds and scans, ``foxglove.PoseInFrame`` and
  ``foxglove.FrameTransform`` for robot states (``world -> base_link``, ``base_link ->
  lidar``), ``foxglove.PosesInFrame`` for the reference path; opening the file in
  Foxglove shows the robot, its clouds and paths without any plugin;
- samples that are not dlfo payloads (foreign or garbage bytes) are kept too, on a channel
  with message encoding ``application/octet-stream``, so nothing received is lost.

The writer closes its chunk and flushes the file every ``flush_period_s``: a writer
killed with SIGKILL loses at most that much. Such a file has no footer and is not
readable by seeking readers; :func:`recover` rewrites every complete chunk into a valid
file.
"""

from __future__ import annotations

import json
import struct
import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Iterator

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message as McapMessage, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from dlfo import codec
from dlfo.geometry import matrix_to_quat
from dlfo.messages import MESSAGE_TYPES

log = logging.getLogger(__name__)

RAW_ENCODING = "application/octet-stream"
PROFILE = "dlfo"
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


@dataclass
class RecordStats:
    messages: int = 0
    bytes: int = 0
    per_key: dict[str, int] = field(default_factory=dict)
    undecodable: int = 0


class McapRecorder:
    """Thread-safe MCAP writer for bus samples (see module docstring)."""

    def __init__(
        self,
        output: str | Path | IO[bytes],
        *,
        flush_period_s: float = 1.0,
        chunk_size_bytes: int = 4 << 20,
        compression: str = "zstd",
        foxglove_views: bool = True,
        foxglove_max_points: int = 20000,
        metadata: dict[str, str] | None = None,
    ) -> None:
        if isinstance(output, (str, Path)):
            Path(output).parent.mkdir(parents=True, exist_ok=True)
            self._file: IO[bytes] = open(output, "wb")
            self._owns = True
        else:
            self._file, self._owns = output, False
        self._writer = Writer(self._file, chunk_size=chunk_size_bytes, compression=_COMPRESSION[compression])
        self._writer.start(profile=PROFILE, library="dlfo")
        if metadata:
            self._writer.add_metadata("dlfo", {k: str(v) for k, v in metadata.items()})
        self._lock = threading.Lock()
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], int] = {}
        self._views = _FoxgloveViews(self, foxglove_max_points) if foxglove_views else None
        self.stats = RecordStats()
        self._closed = False
        self._flush_stop = threading.Event()
        self._flusher = threading.Thread(target=self._flush_loop, args=(flush_period_s,), daemon=True)
        self._flusher.start()

    # -- registration --------------------------------------------------------------
    def _schema_id(self, name: str, encoding: str, data: bytes) -> int:
        sid = self._schemas.get(name)
        if sid is None:
            sid = self._writer.register_schema(name=name, encoding=encoding, data=data)
            self._schemas[name] = sid
        return sid

    def channel_id(self, topic: str, message_encoding: str, schema: tuple[str, str, bytes] | None,
                   metadata: dict[str, str] | None = None) -> int:
        ident = (topic, message_encoding)
        cid = self._channels.get(ident)
        if cid is None:
            sid = self._schema_id(*schema) if schema else 0
            cid = self._writer.register_channel(
                topic=topic, message_encoding=message_encoding, schema_id=sid, metadata=metadata or {}
            )
            self._channels[ident] = cid
        return cid

    # -- writing ----------------------------------------------------------------------
    def write_sample(self, key: str, encoding: str, payload: bytes, log_time_ns: int | None = None) -> None:
        """Record one bus sample as received (and its Foxglove view when it has one)."""
        log_time_ns = time.time_ns() if log_time_ns is None else log_time_ns
        type_name = None
        try:
            type_name, _ = codec.parse_encoding(encoding)
        except codec.DecodeError:
            pass
        cls = MESSAGE_TYPES.get(type_name or "")
        with self._lock:
            if self._closed:
                return
            if cls is not None:
                schema = (f"dlfo.{cls.type_name()}", "jsonschema", json.dumps(cls.model_json_schema()).encode())
                cid = self.channel_id(key, codec.MIME, schema, {"zenoh_encoding": encoding})
            else:
                cid = self.channel_id(key, RAW_ENCODING, None, {"zenoh_encoding": encoding})
            self._add(cid, log_time_ns, payload)
            self.stats.messages += 1
            self.stats.bytes += len(payload)
            self.stats.per_key[key] = self.stats.per_key.get(key, 0) + 1
        if cls is not None and self._views is not None:
            try:
                msg = codec.decode(payload, cls)
            except codec.DecodeError:
                self.stats.undecodable += 1
                return
            self._views.write(key, msg, log_time_ns)

    def _add(self, channel_id: int, log_time_ns: int, data: bytes, publish_time_ns: int | None = None) -> None:
        self._writer.add_message(
            channel_id=channel_id,
            log_time=log_time_ns,
            publish_time=log_time_ns if publish_time_ns is None else publish_time_ns,
            data=data,
        )

    def write_view(self, topic: str, schema: Any, data: bytes, log_time_ns: int) -> None:
        """Write a Foxglove-native protobuf message (schema from ``foxglove.messages``)."""
        with self._lock:
            if self._closed:
                return
            cid = self.channel_id(topic, "protobuf", (schema.name, schema.encoding, bytes(schema.data)))
            self._add(cid, log_time_ns, data)

    def add_attachment(self, name: str, data: bytes, media_type: str = "application/octet-stream") -> None:
        now = time.time_ns()
        with self._lock:
            if not self._closed:
                self._writer.add_attachment(create_time=now, log_time=now, name=name, media_type=media_type, data=data)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        with self._lock:
            if not self._closed:
                self._writer.add_metadata(name, {k: str(v) for k, v in data.items()})

    def flush(self) -> None:
        with self._lock:
            if not self._closed:
                self._writer.flush()

    def _flush_loop(self, period: float) -> None:
        while not self._flush_stop.wait(period):
            try:
                self.flush()
            except (OSError, ValueError):
                log.exception("MCAP flush failed")

    def close(self) -> None:
        """Finish the file (summary, footer); safe to call twice."""
        self._flush_stop.set()
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._writer.finish()
            if self._owns:
                self._file.close()

    def __enter__(self) -> "McapRecorder":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _FoxgloveViews:
    """Foxglove well-known messages derived from dlfo messages."""

    def __init__(self, rec: McapRecorder, max_points: int) -> None:
        import foxglove.messages as fm

        self.fm = fm
        self.rec = rec
        self.max_points = max_points
        self._extrinsics: set[tuple[str, bytes]] = set()

    def _ts(self, ns: int) -> Any:
        return self.fm.Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)

    def _vec(self, p: np.ndarray) -> Any:
        return self.fm.Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2]))

    def _quat(self, q_wxyz: np.ndarray) -> Any:
        w, x, y, z = (float(v) for v in q_wxyz)
        return self.fm.Quaternion(w=w, x=x, y=y, z=z)

    def _pose(self, p: np.ndarray, q_wxyz: np.ndarray) -> Any:
        return self.fm.Pose(position=self._vec(p), orientation=self._quat(q_wxyz))

    def _emit(self, topic: str, msg: Any, log_time_ns: int) -> None:
        self.rec.write_view(topic, msg.get_schema(), msg.encode(), log_time_ns)

    def write(self, key: str, msg: Any, log_time_ns: int) -> None:
        name = type(msg).__name__
        robot = key.split("/")[1] if key.count("/") >= 2 else "robot"
        base = f"{robot}/base_link"
        if name in ("PointCloud", "Scan"):
            frame = f"{robot}/lidar" if name == "PointCloud" else base
            if name == "PointCloud":
                self._lidar_tf(robot, msg, log_time_ns)
            self._cloud(f"/foxglove/{key}", frame, msg.points, msg.stamp_ns, log_time_ns)
        elif name == "RobotState":
            parent = robot + ("/odom" if msg.frame_id == "odom" else "/world")
            pose = self._pose(msg.position, msg.orientation)
            self._emit(f"/foxglove/{key}/pose", self.fm.PoseInFrame(timestamp=self._ts(msg.stamp_ns), frame_id=parent, pose=pose), log_time_ns)
            if msg.frame_id == "world" and key.endswith("state/truth"):
                tf = self.fm.FrameTransform(
                    timestamp=self._ts(msg.stamp_ns), parent_frame_id=parent, child_frame_id=base,
                    translation=self._vec(msg.position), rotation=self._quat(msg.orientation),
                )
                self._emit(f"/foxglove/{robot}/tf", tf, log_time_ns)
        elif name == "ReferenceTrajectory" and len(msg.samples):
            self._reference(f"/foxglove/{key}", robot, msg, log_time_ns)

    def _lidar_tf(self, robot: str, msg: Any, log_time_ns: int) -> None:
        ext = np.asarray(msg.extrinsic)

        tf = self.fm.FrameTransform(
            timestamp=self._ts(msg.stamp_ns), parent_frame_id=f"{robot}/base_link", child_frame_id=f"{robot}/lidar",
            translation=self._vec(ext[:3, 3]),
            rotation=self._quat(matrix_to_quat(ext[:3, :3])),
        )
        self._emit(f"/foxglove/{robot}/tf", tf, log_time_ns)

    def _cloud(self, topic: str, frame: str, points: np.ndarray, stamp_ns: int, log_time_ns: int) -> None:
        fm = self.fm
        pts = np.ascontiguousarray(points, dtype="<f4")
        if self.max_points and len(pts) > self.max_points:
            pts = pts[:: int(np.ceil(len(pts) / self.max_points))]
        fields = [fm.PackedElementField(name=n, offset=4 * i, type=fm.PackedElementFieldNumericType.Float32)
                  for i, n in enumerate("xyz")]
        cloud = fm.PointCloud(
            timestamp=self._ts(stamp_ns), frame_id=frame, pose=self._pose(np.zeros(3), np.array([1.0, 0, 0, 0])),
            point_stride=12, fields=fields, data=pts.tobytes(),
        )
        self._emit(topic, cloud, log_time_ns)

    def _reference(self, topic: str, robot: str, msg: Any, log_time_ns: int) -> None:
        poses = []
        for _, x, y, yaw in np.asarray(msg.samples):
            q = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
            poses.append(self._pose(np.array([x, y, 0.0]), q))
        self._emit(topic, self.fm.PosesInFrame(timestamp=self._ts(msg.stamp_ns), frame_id=f"{robot}/world", poses=poses), log_time_ns)


# -- reading ------------------------------------------------------------------------


@dataclass(frozen=True)
class RecordedSample:
    key: str
    encoding: str
    payload: bytes
    log_time_ns: int


def iter_samples(path: str | Path, keys: list[str] | None = None) -> Iterator[RecordedSample]:
    """Yield the recorded bus samples (not the Foxglove views) in log-time order."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        for _schema, channel, message in reader.iter_messages(log_time_order=True):
            if channel.message_encoding not in (codec.MIME, RAW_ENCODING) or not channel.topic.startswith("dlfo/"):
                continue
            if keys and channel.topic not in keys:
                continue
            yield RecordedSample(
                key=channel.topic,
                encoding=channel.metadata.get("zenoh_encoding", ""),
                payload=bytes(message.data),
                log_time_ns=message.log_time,
            )


def recover(src: str | Path, dst: str | Path) -> RecordStats:
    """Rewrite every complete record of a damaged MCAP file (e.g. writer SIGKILLed) into ``dst``.

    Reads the file as a stream, so a missing footer or a torn last chunk only ends the
    read; schemas, channels, messages, attachments and metadata seen before it are kept.
    """
    stats = RecordStats()
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    out_schema: dict[int, int] = {}
    out_channel: dict[int, int] = {}
    with open(src, "rb") as f, open(dst, "wb") as out:
        writer = Writer(out, compression=CompressionType.ZSTD)
        writer.start(profile=PROFILE, library="dlfo-recover")
        try:
            for record in StreamReader(f, skip_magic=False).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, McapMessage):
                    ch = channels.get(record.channel_id)
                    if ch is None:
                        continue
                    if ch.id not in out_channel:
                        sid = 0
                        if ch.schema_id in schemas:
                            if ch.schema_id not in out_schema:
                                s = schemas[ch.schema_id]
                                out_schema[ch.schema_id] = writer.register_schema(s.name, s.encoding, s.data)
                            sid = out_schema[ch.schema_id]
                        out_channel[ch.id] = writer.register_channel(ch.topic, ch.message_encoding, sid, ch.metadata)
                    writer.add_message(out_channel[ch.id], record.log_time, record.data, record.publish_time,
                                       record.sequence)
                    stats.messages += 1
                    stats.bytes += len(record.data)
                    stats.per_key[ch.topic] = stats.per_key.get(ch.topic, 0) + 1
                elif type(record).__name__ == "Attachment":
                    writer.add_attachment(record.create_time, record.log_time, record.name, record.media_type, record.data)
                elif type(record).__name__ == "Metadata":
                    writer.add_metadata(record.name, record.metadata)
        except (McapError, EOFError, ValueError, OSError, struct.error) as exc:
            log.info("recovery stopped at a damaged record: %s", exc)
        writer.finish()
    return stats


def summary(path: str | Path) -> dict[str, int]:
    """Message count per channel topic of a valid file."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        s = reader.get_summary()
        if s is None:
            return {}
        counts = s.statistics.channel_message_counts if s.statistics else {}
        return {ch.topic: counts.get(cid, 0) for cid, ch in s.channels.items()}
