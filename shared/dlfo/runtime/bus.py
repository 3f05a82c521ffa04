"""Typed publish/subscribe over Zenoh.

A :class:`Bus` is one service's Zenoh session. It publishes and subscribes
:mod:`dlfo.wire.messages` models on ``dlfo/<robot_id>/<topic>`` with the QoS of the topic's
delivery class (:mod:`dlfo.wire.topics`), declares the service's liveliness token
``dlfo/<robot_id>/alive/<service>``, reports bad samples on ``diagnostics`` and publishes
a periodic :class:`~dlfo.wire.messages.ServiceStatus` with per-topic message rates.

A sample that fails to decode never reaches the callback and never kills the subscriber:
it is counted, reported (rate-limited) and dropped. An exception raised by the callback
itself is treated the same way.

Example::

    from dlfo.runtime.bus import Bus
    from dlfo.config import load_config
    from dlfo.wire import topics, messages

    cfg = load_config()
    with Bus(cfg.bus, "teleop") as bus:
        pub = bus.publisher(topics.CMD_WHEELS)
        pub.put(messages.WheelCommand(left=1.0, right=1.0))
"""

from __future__ import annotations

import itertools
import json
import logging
import os
import threading
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any, Generic, TypeVar

import zenoh
import zenoh.ext

from dlfo.config import BusSection
from dlfo.wire import codec
from dlfo.wire.messages import Diagnostic, Message, ServiceStatus
from dlfo.wire.topics import DIAGNOSTICS, Topic, status_topic

log = logging.getLogger(__name__)

M = TypeVar("M", bound=Message)

_QOS: dict[str, dict[str, Any]] = {
    "command": dict(
        congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.REAL_TIME, express=True
    ),
    "sensor": dict(congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.DATA),
    "state": dict(congestion_control=zenoh.CongestionControl.DROP, priority=zenoh.Priority.DATA_HIGH),
    "event": dict(congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.DATA),
    "artifact": dict(congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.DATA_LOW),
    "journal": dict(congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.DATA),
}
#: Fields every publisher stamps on the messages it sends.
_STAMPED = ("seq", "robot_id")
#: Samples a journal publisher keeps for recovery and late joiners.
JOURNAL_DEPTH = 256
#: Heartbeat period of journal publishers [s]: the longest a lost last sample goes unnoticed.
JOURNAL_HEARTBEAT_S = 0.5


def zenoh_config(cfg: BusSection, mode: str | None = None) -> zenoh.Config:
    """Build the Zenoh session config of a service from its bus section.

    Multicast scouting is off: services find each other through their host's router.
    """
    conf = zenoh.Config.from_file(str(cfg.zenoh_config)) if cfg.zenoh_config else zenoh.Config()
    mode = mode or cfg.mode
    conf.insert_json5("mode", json.dumps(mode))
    if cfg.connect:
        conf.insert_json5("connect/endpoints", json.dumps(cfg.connect))
    listen = cfg.listen or (["tcp/127.0.0.1:0"] if mode == "peer" else [])
    if mode != "client":
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if cfg.shm_pool_mb > 0:
        conf.insert_json5("transport/shared_memory/transport_optimization/pool_size",
                          str(int(cfg.shm_pool_mb * (1 << 20))))
    else:
        conf.insert_json5("transport/shared_memory/enabled", "false")
    # The weights publisher's cache orders samples by timestamp, which peers and clients
    # do not add unless asked to.
    conf.insert_json5("timestamping/enabled", json.dumps({"router": True, "peer": True, "client": True}))
    return conf


def payload_bytes(payload: zenoh.ZBytes) -> bytes:
    """The bytes of a received payload, in one copy.

    A large payload from a session on the same host arrives in Zenoh's shared memory;
    copying it out as a ``ZShm`` reads it once, where ``ZBytes.to_bytes`` first zero-fills
    the new buffer and then copies (35 us less for a 1.2 MB cloud on this machine class).
    """
    try:
        shm = payload.as_shm()
    except Exception:  # noqa: BLE001 - a build without shared memory
        shm = None
    return bytes(shm) if shm is not None else payload.to_bytes()


class RateMeter:
    """Turns monotonically growing event counts into rates.

    Publishers and subscribers count their own samples (one attribute increment on the hot
    path); :meth:`rates` reports, per key, the rate since its previous call.
    """

    def __init__(self) -> None:
        self._last_counts: dict[str, int] = {}
        self._last_t = time.monotonic()
        self._lock = threading.Lock()

    def rates(self, counts: dict[str, int]) -> dict[str, float]:
        now = time.monotonic()
        with self._lock:
            dt = max(now - self._last_t, 1e-6)
            out = {key: max(n - self._last_counts.get(key, 0), 0) / dt for key, n in counts.items()}
            self._last_counts, self._last_t = dict(counts), now
        return out


class TypedPublisher(Generic[M]):
    """Publishes one message type on one key, stamping sequence numbers and robot id."""

    def __init__(self, bus: Bus, topic: Topic, robot_id: str, lossless: bool = False) -> None:
        self.topic = topic
        self.key = topic.key(robot_id)
        self._bus = bus
        self._robot_id = robot_id
        self._seq = itertools.count(1)  # next() is atomic under the GIL
        self.meter_key = "pub:" + topic.name
        self.sent = 0
        qos = dict(_QOS[topic.delivery])
        if lossless:
            # Data collection: wait for slow subscribers instead of dropping their samples.
            qos["congestion_control"] = zenoh.CongestionControl.BLOCK
        enc = zenoh.Encoding(codec.encoding_for(topic.message))
        if topic.delivery in ("artifact", "journal"):
            journal = topic.delivery == "journal"
            self._pub = zenoh.ext.declare_advanced_publisher(
                bus.session,
                self.key,
                encoding=enc,
                cache=zenoh.ext.CacheConfig(max_samples=JOURNAL_DEPTH if journal else 1),
                sample_miss_detection=(
                    zenoh.ext.MissDetectionConfig(heartbeat=JOURNAL_HEARTBEAT_S, sporadic_heartbeat=None)
                    if journal else None
                ),
                publisher_detection=True,
                **qos,
            )
        else:
            self._pub = bus.session.declare_publisher(self.key, encoding=enc, **qos)

    def put(self, msg: M) -> M:
        """Stamp ``seq`` and ``robot_id``, encode and publish; returns the message sent."""
        if not isinstance(msg, self.topic.message):
            raise TypeError(f"{self.key} carries {self.topic.message.__name__}, not {type(msg).__name__}")
        # Plain attribute writes: the model does not validate assignments, and pydantic's
        # __setattr__ costs several microseconds on this hot path.
        msg.__dict__.update(seq=next(self._seq), robot_id=self._robot_id)
        msg.__pydantic_fields_set__.update(_STAMPED)
        self._pub.put(codec.encode(msg))
        self.sent += 1
        return msg

    def put_raw(self, payload: bytes) -> None:
        """Publish already-encoded bytes unchanged (replay)."""
        self._pub.put(payload)
        self.sent += 1

    def undeclare(self) -> None:
        try:
            self._pub.undeclare()
        except Exception:  # noqa: BLE001 - a closed session has undeclared it already
            pass


class TypedSubscriber(Generic[M]):
    """Delivers decoded messages of one topic to a callback.

    Sensor topics keep only the newest sample (a one-slot ring drained by a worker thread),
    so a slow consumer always processes the latest cloud; other classes deliver every
    sample in order on Zenoh's callback thread. With ``with_bytes`` the callback also gets
    the bytes the message was decoded from (``callback(msg, data)``), for a consumer that
    keeps messages as they came instead of encoding them again.
    """

    def __init__(
        self,
        bus: Bus,
        topic: Topic,
        callback: Callable[..., None],
        robot_id: str,
        newest_only: bool | None = None,
        with_bytes: bool = False,
    ) -> None:
        self.topic = topic
        self.with_bytes = with_bytes
        self.key = topic.key(robot_id)
        self.received = 0
        self.rejected = 0
        self.meter_key = "sub:" + topic.name
        self._bus = bus
        self._callback = callback
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        newest_only = topic.delivery == "sensor" if newest_only is None else newest_only
        if topic.delivery in ("artifact", "journal"):
            journal = topic.delivery == "journal"
            self._sub = zenoh.ext.declare_advanced_subscriber(
                bus.session,
                self.key,
                self._on_sample,
                history=zenoh.ext.HistoryConfig(detect_late_publishers=True),
                recovery=zenoh.ext.RecoveryConfig(periodic_queries=None, heartbeat=True) if journal else None,
                subscriber_detection=True,
            )
        elif newest_only:
            self._sub = bus.session.declare_subscriber(self.key, zenoh.handlers.RingChannel(1))
            self._thread = threading.Thread(target=self._drain, name=f"sub:{topic.name}", daemon=True)
            self._thread.start()
        else:
            self._sub = bus.session.declare_subscriber(self.key, self._on_sample)

    def _drain(self) -> None:
        while not self._stop.is_set():
            try:
                sample = self._sub.recv()
            except Exception:  # noqa: BLE001 - raised when the subscriber is undeclared
                return
            self._on_sample(sample)
            # Let go of the sample before blocking again: holding it pins its buffer (in
            # the shared-memory pool on one host) until the next one arrives.
            del sample

    def _on_sample(self, sample: zenoh.Sample) -> None:
        data = payload_bytes(sample.payload)
        try:
            msg = codec.decode(data, self.topic.message)
        except codec.DecodeError as exc:
            self.rejected += 1
            self._bus.report_bad_sample(str(sample.key_expr), "decode_error", str(exc))
            return
        self.received += 1
        try:
            if self.with_bytes:
                self._callback(msg, data)
            else:
                self._callback(msg)
        except Exception as exc:  # noqa: BLE001 - one bad message must not stop delivery
            self.rejected += 1
            log.exception("handler for %s failed", self.key)
            self._bus.report_bad_sample(str(sample.key_expr), "handler_error", repr(exc))

    def undeclare(self) -> None:
        self._stop.set()
        try:
            self._sub.undeclare()
        except Exception:  # noqa: BLE001
            pass


class Bus:
    """One service's connection to the dlfo bus (see module docstring)."""

    def __init__(
        self,
        cfg: BusSection,
        service: str,
        *,
        liveliness: bool = True,
        status: bool = True,
        mode: str | None = None,
        ready: bool = True,
    ) -> None:
        self.cfg = cfg
        self.service = service
        self.robot_id = cfg.robot_id
        self.meter = RateMeter()
        self.counters: dict[str, int] = defaultdict(int)
        self.info: dict[str, Any] = {}
        self.state = "running"
        self.ready = False
        self._ready_token: Any = None
        self._started = time.monotonic()
        self._last_diag: dict[tuple[str, str], float] = {}
        self._diag_pending: dict[tuple[str, str], int] = defaultdict(int)
        self._lock = threading.Lock()
        self._closed = threading.Event()
        self.session = zenoh.open(zenoh_config(cfg, mode))
        self._entities: list[Any] = []
        self._token = (
            self.session.liveliness().declare_token(f"dlfo/{self.robot_id}/alive/{service}")
            if liveliness
            else None
        )
        self._diag_pub = TypedPublisher(self, DIAGNOSTICS, self.robot_id)
        if ready and liveliness:  # a client: nothing waits for it (services announce it themselves)
            self.set_ready()
        self._status_thread: threading.Thread | None = None
        if status:
            self._status_pub = TypedPublisher(self, status_topic(service), self.robot_id)
            self._status_thread = threading.Thread(target=self._status_loop, daemon=True, name="status")
            self._status_thread.start()

    # -- typed entities -------------------------------------------------------------
    def publisher(self, topic: Topic, robot_id: str | None = None, *, lossless: bool = False) -> TypedPublisher:
        """A typed publisher; ``lossless`` makes DROP classes BLOCK (no sample dropped)."""
        pub = TypedPublisher(self, topic, robot_id or self.robot_id, lossless)
        self._entities.append(pub)
        return pub

    def subscribe(
        self,
        topic: Topic,
        callback: Callable[..., None],
        *,
        robot_id: str | None = None,
        newest_only: bool | None = None,
        with_bytes: bool = False,
    ) -> TypedSubscriber:
        """Deliver ``topic``'s decoded messages to ``callback`` (see :class:`TypedSubscriber`;
        ``with_bytes``: ``callback(msg, data)`` with the bytes it was decoded from)."""
        sub = TypedSubscriber(self, topic, callback, robot_id or self.robot_id, newest_only, with_bytes)
        self._entities.append(sub)
        return sub

    def subscribe_raw(self, keyexpr: str, callback: Callable[[zenoh.Sample], None]) -> Any:
        """Subscribe to raw samples (the recorder and introspection tools)."""
        sub = self.session.declare_subscriber(keyexpr, callback)
        self._entities.append(sub)
        return sub

    # -- readiness ------------------------------------------------------------------
    def set_ready(self) -> None:
        """Announce that this service is ready, as distinct from alive.

        A bus opened with ``ready=False`` (every service, see :func:`dlfo.runtime.service.run_service`)
        calls it once every subscription and queryable is declared and the service's model
        or state is loaded: from then on it misses nothing that is sent to it. Declares the
        liveliness token ``dlfo/<robot_id>/ready/<service>`` and sets ``ready`` in the
        status. Drivers (``dlfo collect``, the demo) wait for it before they drive.
        """
        if self.ready or self._closed.is_set():
            return
        self.ready = True
        self._ready_token = self.session.liveliness().declare_token(f"dlfo/{self.robot_id}/ready/{self.service}")
        log.info("%s ready", self.service)

    # -- diagnostics ----------------------------------------------------------------
    def diagnostic(self, code: str, detail: str, *, key: str = "", level: str = "warn") -> None:
        """Publish a diagnostic, at most one per (key, code) per configured interval."""
        now = time.monotonic()
        with self._lock:
            self.counters[code] += 1
            ident = (key, code)
            self._diag_pending[ident] += 1
            last = self._last_diag.get(ident)
            if last is not None and now - last < self.cfg.diagnostic_min_interval_s:
                return
            self._last_diag[ident] = now
            count = self._diag_pending.pop(ident)
        log.warning("%s: %s %s", code, key, detail)
        if self._closed.is_set():
            return
        try:
            self._diag_pub.put(
                Diagnostic(level=level, source=self.service, code=code, detail=detail[:2000], key=key, count=count)
            )
        except Exception:  # noqa: BLE001 - diagnostics must never raise into callers
            log.exception("could not publish diagnostic")

    def count(self, name: str, n: int = 1) -> None:
        """Add to a counter reported in this service's status."""
        with self._lock:
            self.counters[name] += n

    def report_bad_sample(self, key: str, code: str, detail: str) -> None:
        self.diagnostic(code, detail, key=key)

    # -- status -----------------------------------------------------------------
    def status_message(self) -> ServiceStatus:
        with self._lock:
            counters = dict(self.counters)
        samples = self.sample_counts()
        counters.update(samples)  # totals since start: a lost sample shows as a count short
        return ServiceStatus(
            service=self.service,
            state=self.state,  # type: ignore[arg-type]
            ready=self.ready,
            pid=os.getpid(),
            uptime_s=time.monotonic() - self._started,
            rates_hz=self.meter.rates(samples),
            counters=counters,
            info=dict(self.info),
        )

    def sample_counts(self) -> dict[str, int]:
        """Samples sent (``pub:<topic>``) and delivered (``sub:<topic>``) so far, per topic."""
        counts: dict[str, int] = defaultdict(int)
        for ent in [self._diag_pub, *self._entities]:
            if isinstance(ent, TypedPublisher):
                counts[ent.meter_key] += ent.sent
            elif isinstance(ent, TypedSubscriber):
                counts[ent.meter_key] += ent.received
        return dict(counts)

    def _status_loop(self) -> None:
        while not self._closed.wait(self.cfg.status_period_s):
            try:
                self._status_pub.put(self.status_message())
            except Exception:  # noqa: BLE001 - keep reporting through transient errors
                log.debug("status publish failed", exc_info=True)

    # -- lifetime -------------------------------------------------------------------
    def close(self) -> None:
        if self._closed.is_set():
            return
        self._closed.set()
        for ent in reversed(self._entities):
            try:
                ent.undeclare()
            except Exception:  # noqa: BLE001
                pass
        for token in (self._ready_token, self._token):
            if token is None:
                continue
            try:
                token.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self.session.close()

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
