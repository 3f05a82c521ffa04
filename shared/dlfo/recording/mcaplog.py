"""MCAP logging of the bus: writing, crash recovery, and reading back for replay.

Layout of a dlfo recording:

- **bus payloads**: one channel per Zenoh key (``dlfo/<robot>/<topic>``) whose messages
  are the received sample payloads byte for byte (message encoding
  ``application/vnd.dlfo``, schema ``dlfo.<Type>``, the sample's Zenoh encoding in the
  channel metadata), so a replay republishes exactly what was received and training
  reads exactly what the services saw. Samples that are not dlfo payloads (foreign or
  garbage bytes) are kept too, with message encoding ``application/octet-stream``:
  nothing received is lost.
- **readable views** beside them (:mod:`dlfo.recording.views`): a JSON mirror with a
  JSON schema of every scalar and structured message on ``/<robot>/<topic>``, and
  Foxglove's well-known protobuf schemas for the scene: ``/tf``, clouds, poses, the
  reference and driven paths, and diagnostics as ``foxglove.Log``. Foxglove's Plot, Raw
  Messages, 3D and Log panels and any MCAP library read them without dlfo.
- **one clock**: log times, publish times and every view stamp are on the run's clock
  (``recorder.time_base``: simulation time with the lockstep simulator, else UNIX
  time). The metadata record ``time`` says which.
- **the policy** (:class:`RecordPolicy`): per topic, per delivery class and per
  experiment phase, the payload and the views are each kept whole, every k-th, or not
  at all. By default each LiDAR sweep is stored once per topic: raw clouds as payloads
  (training registers them offline), filtered scans as Foxglove point clouds; during an
  ``evaluate`` phase no raw clouds and every 20th scan. The metadata record
  ``recording_policy`` holds the effective rules.

The writer closes its chunk and flushes the file every ``flush_period_s``: a writer
killed with SIGKILL loses at most that much. Such a file has no footer and is not
readable by seeking readers; :func:`recover` rewrites every complete chunk into a valid
file. A write that fails (a full disk, a file size limit, a revoked permission) stops
the recording with :class:`RecordingError`, naming the file; what was flushed before
stays recoverable the same way.
"""

from __future__ import annotations

import functools
import json
import logging
import struct
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from mcap.exceptions import InvalidMagic, McapError
from mcap.reader import make_reader
from mcap.records import Channel, Schema
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader
from mcap.writer import MCAP0_MAGIC, CompressionType, Writer

from dlfo.config.sections import DEFAULT_PHASES, DEFAULT_RULES, PhaseRules, RecordRule
from dlfo.recording.views import RunClock, TimeBase, ViewConverter, ViewMessage
from dlfo.wire import codec
from dlfo.wire import messages as m
from dlfo.wire.topics import UnknownTopicError, split_key, topic_by_name

log = logging.getLogger(__name__)

RAW_ENCODING = "application/octet-stream"
PROFILE = "dlfo"
#: What to do about a recording the reader refuses (said with the refusal).
RECOVER_HINT = "dlfo record --recover repairs a recording cut off by a crash"
_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


class RecordingError(RuntimeError):
    """The recording cannot be created or written; the text names the file and the reason."""

    def __init__(self, path: str, reason: str, errno: int | None = None) -> None:
        super().__init__(reason)
        self.path, self.errno = path, errno


@dataclass
class RecordStats:
    #: Bus samples received.
    messages: int = 0
    #: Payload bytes received.
    bytes: int = 0
    per_key: dict[str, int] = field(default_factory=dict)
    undecodable: int = 0
    #: Payloads written, and payloads the policy left out.
    kept: int = 0
    skipped: int = 0
    #: Readable view messages written, and their bytes.
    views: int = 0
    view_bytes: int = 0


def _topic_of(key: str) -> tuple[str, str | None]:
    """(topic name, delivery class) of a bus key; foreign keys have no class."""
    try:
        name = split_key(key)[1]
    except UnknownTopicError:
        return key, None
    try:
        return name, topic_by_name(name).delivery
    except UnknownTopicError:
        return name, None


def _merge(*rules: RecordRule | None) -> tuple[Any, Any]:
    """(payload, view) from rules, first set field wins; unset everywhere: ``all``."""
    payload = next((r.payload for r in rules if r is not None and r.payload is not None), "all")
    view = next((r.view for r in rules if r is not None and r.view is not None), "all")
    return payload, view


MAGIC = b"\x89MCAP0\r\n"


def keep_interrupted(path: Path) -> Path | None:
    """Move an interrupted recording (no footer: its writer died or its disk filled) at
    ``path`` aside to ``<stem>.interrupted-<n>.mcap``, so that a restarted recorder does not
    overwrite it; returns the new path, or None when there was nothing to keep."""
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        return None
    if size == 0:
        return None
    with open(path, "rb") as f:
        f.seek(max(size - len(MAGIC), 0))
        if f.read() == MAGIC:
            return None
    n = 1
    while (target := path.with_name(f"{path.stem}.interrupted-{n}{path.suffix}")).exists():
        n += 1
    path.rename(target)
    log.warning("kept the interrupted recording %s as %s (dlfo record --recover reads it)", path, target)
    return target


class RecordPolicy:
    """Which payloads and views a recorder keeps (see ``recorder.rules`` and ``phases``).

    For each field (payload, view) of a topic in a delivery class, during a phase, the
    first rule that sets it wins, in this order: the phase's topic rule (configured,
    then built in), the phase's class rule (configured, then built in), the topic rule
    (configured, then :data:`dlfo.config.sections.DEFAULT_RULES`), the class rule; a field set
    nowhere is ``all``. ``all`` keeps every message, an integer k every k-th (the first,
    the (k+1)-th, ...), ``off`` none.
    """

    def __init__(self, classes: dict[str, RecordRule] | None = None, rules: dict[str, RecordRule] | None = None,
                 phases: dict[str, PhaseRules] | None = None, *, builtin: bool = True) -> None:
        self.classes = dict(classes or {})
        self.rules = dict(rules or {})
        self.phases = dict(phases or {})
        self.builtin_rules = dict(DEFAULT_RULES) if builtin else {}
        self.builtin_phases = dict(DEFAULT_PHASES) if builtin else {}
        self.phase = ""
        self._cache: dict[tuple[str, str], tuple[Any, Any]] = {}
        self._counts: dict[tuple[str, str], int] = {}

    @classmethod
    def from_config(cls, rc: Any) -> RecordPolicy:
        return cls(rc.classes, rc.rules, rc.phases)

    def set_phase(self, phase: str) -> None:
        self.phase = phase

    def rule(self, key: str) -> tuple[Any, Any]:
        """(payload, view) for a bus key in the current phase."""
        ident = (key, self.phase)
        hit = self._cache.get(ident)
        if hit is not None:
            return hit
        name, delivery = _topic_of(key)
        user_phase = self.phases.get(self.phase) or PhaseRules()
        builtin_phase = self.builtin_phases.get(self.phase) or PhaseRules()
        chain = [user_phase.topics.get(name), builtin_phase.topics.get(name)]
        if delivery is not None:
            chain += [user_phase.classes.get(delivery), builtin_phase.classes.get(delivery)]
        chain += [self.rules.get(name), self.builtin_rules.get(name)]
        if delivery is not None:
            chain.append(self.classes.get(delivery))
        hit = self._cache[ident] = _merge(*chain)
        return hit

    def keep(self, key: str, what: str, every: Any) -> bool:
        """Count one message of ``key``'s ``what`` stream; whether to keep it."""
        if every == "off":
            return False
        if every == "all" or every == 1:
            return True
        n = self._counts.get((key, what), 0)
        self._counts[(key, what)] = n + 1
        return n % int(every) == 0

    def describe(self) -> dict[str, str]:
        """The effective rules, for the file's metadata."""
        def dump(rules: dict[str, Any]) -> str:
            return json.dumps({k: v.model_dump(exclude_none=True) for k, v in rules.items()}, sort_keys=True)

        phases = {**self.builtin_phases, **self.phases}
        return {
            "order": "phase topic > phase class > topic > class; configured over built-in; default all",
            "classes": dump(self.classes),
            "topics": dump({**self.builtin_rules, **self.rules}),
            "builtin_topics": dump(self.builtin_rules),
            "phases": json.dumps({p: {"builtin": self.builtin_phases.get(p, PhaseRules()).model_dump(exclude_none=True),
                                      "configured": self.phases.get(p, PhaseRules()).model_dump(exclude_none=True)}
                                  for p in phases}, sort_keys=True),
        }


@functools.cache
def _json_schema(cls: type[m.Message]) -> tuple[str, str, bytes]:
    """(name, encoding, data) of ``cls``'s MCAP schema: its JSON schema, generated once
    (pydantic takes milliseconds per call)."""
    return f"dlfo.{cls.type_name()}", "jsonschema", json.dumps(cls.model_json_schema()).encode()


class McapRecorder:
    """Thread-safe MCAP writer for bus samples (see module docstring).

    Args:
        output: a path (parent folders are created) or a binary stream.
        policy: what to keep (default: :class:`RecordPolicy` with the built-in rules).
        time_base: ``sim`` or ``wall`` (see :class:`dlfo.recording.views.RunClock`).
        foxglove_views: write the readable views at all.
        foxglove_max_points: clouds in the views are downsampled to this many points.

    Raises:
        RecordingError: the file cannot be created or written.
    """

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
        policy: RecordPolicy | None = None,
        time_base: TimeBase = "wall",
    ) -> None:
        self.path = str(output) if isinstance(output, (str, Path)) else getattr(output, "name", "<stream>")
        if isinstance(output, (str, Path)):
            try:
                Path(output).parent.mkdir(parents=True, exist_ok=True)
                keep_interrupted(Path(output))
                self._file: IO[bytes] = open(output, "wb")
            except OSError as exc:
                raise RecordingError(str(output), f"cannot create the recording {output}: {exc.strerror or exc}",
                                     exc.errno) from None
            self._owns = True
        else:
            self._file, self._owns = output, False
        self.policy = policy or RecordPolicy()
        self.clock = RunClock(time_base)
        self._lock = threading.Lock()
        self._schemas: dict[tuple[str, str, bytes], int] = {}
        self._channels: dict[tuple[str, str, str], int] = {}
        self._views = ViewConverter(max_points=foxglove_max_points) if foxglove_views else None
        self.stats = RecordStats()
        self.error: RecordingError | None = None
        self._closed = False
        self._writer = Writer(self._file, chunk_size=chunk_size_bytes, compression=_COMPRESSION[compression])
        self._guard(self._start, metadata)
        self._flush_stop = threading.Event()
        self._flusher = threading.Thread(target=self._flush_loop, args=(flush_period_s,), daemon=True)
        self._flusher.start()

    def _start(self, metadata: dict[str, str] | None) -> None:
        self._writer.start(profile=PROFILE, library="dlfo")
        if metadata:
            self._writer.add_metadata("dlfo", {k: str(v) for k, v in metadata.items()})
        self._writer.add_metadata("time", {
            "base": self.clock.base, "log_time": self.clock.description, "publish_time": self.clock.description,
            "view_stamps": self.clock.description,
            "payload_stamps": "as published: simulation time from simulated sources, UNIX time from others "
                              "(status, diagnostics, model pushes); views carry those as source_stamp_ns",
        })
        self._writer.add_metadata("recording_policy", self.policy.describe())

    def _guard(self, fn: Any, *args: Any) -> Any:
        """Run a write; a failed one stops the recording with a :class:`RecordingError`."""
        try:
            return fn(*args)
        except OSError as exc:
            self._fail(exc)
            raise self.error from None  # type: ignore[misc]

    def _fail(self, exc: OSError) -> None:
        if self.error is None:
            self.error = RecordingError(self.path, f"cannot write the recording {self.path}: "
                                        f"{exc.strerror or exc}; what was flushed before is recoverable "
                                        f"with 'dlfo record --recover {self.path} -o FIXED.mcap'", exc.errno)
            log.error("%s", self.error)
        self._closed = True
        if self._owns:
            try:
                self._file.close()
            except OSError:
                pass

    # -- registration --------------------------------------------------------------
    def _schema_id(self, name: str, encoding: str, data: bytes) -> int:
        ident = (name, encoding, data)
        sid = self._schemas.get(ident)
        if sid is None:
            sid = self._writer.register_schema(name=name, encoding=encoding, data=data)
            self._schemas[ident] = sid
        return sid

    def channel_id(self, topic: str, message_encoding: str, schema: tuple[str, str, bytes] | None,
                   metadata: dict[str, str] | None = None) -> int:
        ident = (topic, message_encoding, schema[0] if schema else "")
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
        """Record one bus sample as the policy says (payload and views).

        Raises:
            RecordingError: the file could not be written (the recording has stopped).
        """
        try:
            type_name, _ = codec.parse_encoding(encoding)
        except codec.DecodeError:
            type_name = None
        cls = m.MESSAGE_TYPES.get(type_name or "")
        msg = None
        if cls is not None:
            try:
                msg = codec.decode(payload, cls)
            except codec.DecodeError:
                msg = None
        with self._lock:
            if self._closed:
                return
            self.stats.messages += 1
            self.stats.bytes += len(payload)
            self.stats.per_key[key] = self.stats.per_key.get(key, 0) + 1
            if cls is not None and msg is None:
                self.stats.undecodable += 1
            if msg is not None:
                self.clock.observe(msg.stamp_ns)
                if isinstance(msg, m.RunPhase):
                    self.policy.set_phase(msg.phase)
            log_time = self.clock.log_time() if log_time_ns is None else log_time_ns
            keep_payload, keep_view = self.policy.rule(key)
            # A payload that is not a valid dlfo message is always kept: nothing is lost.
            if msg is None or self.policy.keep(key, "payload", keep_payload):
                self._guard(self._write_payload, key, encoding, payload, cls, log_time,
                            msg.stamp_ns if msg is not None else log_time)
                self.stats.kept += 1
            else:
                self.stats.skipped += 1
            if msg is None or self._views is None:
                return
            stamp = self.clock.stamp_of(msg.stamp_ns, log_time)
            out = self._views.frames(key, msg, stamp)
            if self.policy.keep(key, "view", keep_view):
                out += self._views.views(key, msg, stamp)
            for view in out:
                self._guard(self._write_view, view, log_time)

    def _write_payload(self, key: str, encoding: str, payload: bytes, cls: type[m.Message] | None,
                       log_time: int, stamp_ns: int) -> None:
        meta = {"zenoh_encoding": encoding, "clock": self.clock.base}
        if cls is not None:
            cid = self.channel_id(key, codec.MIME, _json_schema(cls), meta)
        else:
            cid = self.channel_id(key, RAW_ENCODING, None, meta)
        publish = stamp_ns if self.clock.on_base(stamp_ns) else log_time
        self._writer.add_message(channel_id=cid, log_time=log_time, publish_time=publish, data=payload)

    def _write_view(self, view: ViewMessage, log_time: int) -> None:
        s = view.schema
        meta = {"clock": self.clock.base}
        if view.topic != "/tf":
            meta["source"] = view.source
        cid = self.channel_id(view.topic, s.message_encoding, (s.name, s.encoding, s.data), meta)
        self._writer.add_message(channel_id=cid, log_time=log_time, publish_time=view.stamp_ns, data=view.data)
        self.stats.views += 1
        self.stats.view_bytes += len(view.data)

    def add_attachment(self, name: str, data: bytes, media_type: str = "application/octet-stream") -> None:
        with self._lock:
            if not self._closed:
                now = self.clock.log_time()
                self._guard(self._writer.add_attachment, now, now, name, media_type, data)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        with self._lock:
            if not self._closed:
                self._guard(self._writer.add_metadata, name, {k: str(v) for k, v in data.items()})

    def flush(self) -> None:
        with self._lock:
            if not self._closed:
                self._guard(self._flush_now)

    def _flush_now(self) -> None:
        self._writer.flush()

    def _flush_loop(self, period: float) -> None:
        while not self._flush_stop.wait(period):
            try:
                self.flush()
            except RecordingError:
                return
            except ValueError:
                log.exception("MCAP flush failed")

    def close(self) -> None:
        """Finish the file (summary, footer); safe to call twice.

        Raises:
            RecordingError: the footer could not be written (the data flushed before it
                stays recoverable).
        """
        self._flush_stop.set()
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.finish()
                if self._owns:
                    self._file.close()
            except OSError as exc:
                self._fail(exc)
                raise self.error from None  # type: ignore[misc]

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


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
    Raises ``mcap.exceptions.InvalidMagic`` for a file that does not start as MCAP.
    """
    stats = RecordStats()
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    out_schema: dict[int, int] = {}
    out_channel: dict[int, int] = {}
    with open(src, "rb") as f:  # a file that is no MCAP at all is refused before dst is made
        head = f.read(len(MCAP0_MAGIC))
    if head != MCAP0_MAGIC:
        raise InvalidMagic(head)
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
                    writer.add_attachment(record.create_time, record.log_time, record.name, record.media_type,
                                          record.data)
                elif type(record).__name__ == "Metadata":
                    writer.add_metadata(record.name, record.metadata)
        except (McapError, EOFError, ValueError, OSError, struct.error) as exc:
            log.info("recovery stopped at a damaged record: %s", exc)
        writer.finish()
    return stats


def summary(path: str | Path) -> dict[str, int]:
    """Message count per channel topic of a valid file.

    A bus key whose payloads the policy left out but whose views were recorded (the
    filtered scans, by default) is listed too, with the count of its views: the keys of
    the result starting with ``dlfo/`` are every bus topic the file covers.
    """
    with open(path, "rb") as f:
        reader = make_reader(f)
        s = reader.get_summary()
        if s is None:
            return {}
        counts = s.statistics.channel_message_counts if s.statistics else {}
        out: dict[str, int] = {}
        covered: dict[str, int] = {}
        for cid, ch in s.channels.items():
            out[ch.topic] = out.get(ch.topic, 0) + counts.get(cid, 0)
            source = ch.metadata.get("source", "")
            if source:
                covered[source] = max(covered.get(source, 0), counts.get(cid, 0))
        for key, n in covered.items():
            out.setdefault(key, n)
        return out


def open_recorder(cfg: Any, output: str | Path | None = None, **extra_metadata: str) -> McapRecorder:
    """The recorder that the ``recorder`` section of a :class:`~dlfo.config.DlfoConfig`
    describes, writing ``output`` (default ``recorder.output``): the same policy, time base
    and metadata for the recorder service and for ``dlfo collect``. Raises
    :class:`RecordingError` when the file cannot be opened."""
    from dlfo.recording.views import resolve_time_base

    rc = cfg.recorder
    return McapRecorder(
        rc.output if output is None else output,
        flush_period_s=rc.flush_period_s,
        chunk_size_bytes=rc.chunk_size_bytes,
        compression=rc.compression,
        foxglove_views=rc.foxglove_views,
        foxglove_max_points=rc.foxglove_max_points,
        metadata={"robot_id": cfg.bus.robot_id, "seed": str(cfg.seed), "sim_clock": cfg.sim.clock, **extra_metadata},
        policy=RecordPolicy.from_config(rc),
        time_base=resolve_time_base(rc.time_base, cfg.sim.clock),
    )
