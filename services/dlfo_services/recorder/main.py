"""Record the bus to MCAP.

Run it::

    dlfo run recorder --set recorder.output=out/run.mcap
    dlfo record -o out/run.mcap            # the same, from the record command
    dlfo record -o out/run.mcap --set recorder.rules.lidar/points.payload=10   # every 10th sweep

Every sample on the configured key expressions is written as the recording policy says
(``recorder.rules``, ``recorder.phases``; see :mod:`dlfo.recording.mcaplog` for the file layout),
on one clock (``recorder.time_base``); the file is flushed every
``recorder.flush_period_s`` and finished cleanly on SIGINT/SIGTERM. When the file cannot
be created or written (unwritable folder, full disk) the recorder reports it on
``diagnostics``, logs the path and the reason and exits with status 1; what it flushed
before stays recoverable with ``dlfo record --recover``.
"""

from __future__ import annotations

import logging
import threading
import time

from dlfo.config import DlfoConfig, dump_config
from dlfo.recording.mcaplog import RecordingError, open_recorder
from dlfo.runtime.bus import Bus, payload_bytes
from dlfo.runtime.service import run_service

log = logging.getLogger("dlfo.recorder")


def record(bus: Bus, cfg: DlfoConfig, stop: threading.Event, duration_s: float | None = None) -> int:
    """Record until ``stop`` (or ``duration_s``); 1 when the file could not be written."""
    rc = cfg.recorder
    try:
        rec = open_recorder(cfg)
        rec.add_attachment("config.yaml", dump_config(cfg).encode(), "application/yaml")
    except RecordingError as exc:
        log.error("%s", exc)
        bus.diagnostic("record_failed", str(exc), key=str(rc.output), level="error")
        return 1
    failed = threading.Event()

    def on_sample(sample) -> None:  # type: ignore[no-untyped-def]
        if failed.is_set():
            return
        try:
            rec.write_sample(str(sample.key_expr), str(sample.encoding), payload_bytes(sample.payload))
        except RecordingError:
            failed.set()
        except Exception as exc:  # noqa: BLE001 - never lose the rest of the recording
            bus.diagnostic("record_error", repr(exc), key=str(sample.key_expr), level="error")

    for key in rc.topics:
        bus.subscribe_raw(key, on_sample)
    log.info("recording %s into %s (clock: %s)", ", ".join(rc.topics), rc.output, rec.clock.description)
    bus.set_ready()
    deadline = None if duration_s is None else time.monotonic() + duration_s
    try:
        while not stop.wait(0.25):
            s = rec.stats
            bus.info.update(messages=s.messages, bytes=s.bytes, kept=s.kept, skipped=s.skipped, views=s.views,
                            file=str(rc.output), phase=rec.policy.phase)
            if failed.is_set() or rec.error is not None:
                break
            if deadline is not None and time.monotonic() >= deadline:
                break
    finally:
        try:
            rec.close()
        except RecordingError:
            pass
    if rec.error is not None:
        bus.diagnostic("record_failed", str(rec.error), key=str(rc.output), level="error")
        time.sleep(0.2)  # let the diagnostic leave before the session closes
        return 1
    s = rec.stats
    log.info("wrote %d of %d messages (%d left out by the policy), %d views, to %s",
             s.kept, s.messages, s.skipped, s.views, rc.output)
    return 0


def main(cfg: DlfoConfig, duration_s: float | None = None) -> int:
    code = [0]

    def body(bus: Bus, c: DlfoConfig, stop: threading.Event) -> None:
        code[0] = record(bus, c, stop, duration_s)

    run_service("recorder", cfg, body)
    return code[0]
