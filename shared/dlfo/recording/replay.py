"""Republish a recording onto the bus (``dlfo replay``).

Payloads go out byte for byte on their original keys, with their original Zenoh encoding
and the QoS of their topic's delivery class, spaced by their recorded log times divided
by ``speed``. Recording a replay therefore yields the same payloads in the same order.
(Live traffic is recorded in arrival order, which Zenoh priorities may make differ
from publication order across topics; the replay reproduces the recorded order.)
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any

import zenoh
import zenoh.ext

from dlfo.config import DlfoConfig
from dlfo.recording.mcaplog import iter_samples
from dlfo.runtime.bus import Bus
from dlfo.runtime.service import install_stop_handlers, setup_logging
from dlfo.wire.topics import UnknownTopicError, split_key, topic_by_name

log = logging.getLogger("dlfo.recording.replay")


def _publisher(bus: Bus, key: str, encoding: str) -> Any:
    try:
        delivery = topic_by_name(split_key(key)[1]).delivery
    except UnknownTopicError:
        delivery = "event"
    enc = zenoh.Encoding(encoding) if encoding else None
    # One priority, BLOCK, no express for every key: Zenoh keeps the order of samples
    # within a priority, so the replay arrives in the recorded order across topics too,
    # and nothing recorded is dropped.
    qos = dict(congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.DATA)
    if delivery == "artifact":
        return zenoh.ext.declare_advanced_publisher(
            bus.session, key, encoding=enc, cache=zenoh.ext.CacheConfig(max_samples=1),
            publisher_detection=True, **qos,
        )
    return bus.session.declare_publisher(key, encoding=enc, **qos)


def replay(cfg: DlfoConfig, path: str | Path, *, speed: float = 1.0, loop: bool = False,
           stop: threading.Event | None = None, settle_s: float = 0.5) -> int:
    """Publish every recorded bus sample of ``path``; returns 0 when done."""
    if speed <= 0:
        raise ValueError("speed must be positive")
    setup_logging("replay")
    if stop is None:
        stop = threading.Event()
        install_stop_handlers(stop)
    samples = list(iter_samples(path))  # a missing or unreadable file stops here, before the bus
    with Bus(cfg.bus, "replay", status=False) as bus:
        pubs: dict[tuple[str, str], Any] = {}
        # Declare every publisher first and give subscribers a moment to match them.
        for s in samples:
            if (s.key, s.encoding) not in pubs:
                pubs[(s.key, s.encoding)] = _publisher(bus, s.key, s.encoding)
        stop.wait(settle_s)
        sent = 0
        while not stop.is_set():
            t0_log = samples[0].log_time_ns if samples else 0
            t0 = time.monotonic()
            for s in samples:
                due = t0 + (s.log_time_ns - t0_log) / 1e9 / speed
                delay = due - time.monotonic()
                if delay > 0 and stop.wait(delay):
                    break
                pubs[(s.key, s.encoding)].put(s.payload)
                sent += 1
            if not loop:
                break
        stop.wait(settle_s)
        log.info("replayed %d samples from %s", sent, path)
    return 0
