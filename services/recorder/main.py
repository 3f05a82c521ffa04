"""Record the bus to MCAP.

Run it::

    dlfo run recorder --set recorder.output=out/run.mcap
    dlfo record -o out/run.mcap            # the same, from the record command

Every sample on the configured key expressions is written as received (see
:mod:`dlfo.mcaplog` for the file layout); the file is flushed every
``recorder.flush_period_s`` and finished cleanly on SIGINT/SIGTERM.
"""

from __future__ import annotations

import logging
import threading
import time

from dlfo.bus import Bus, payload_bytes
from dlfo.config import DlfoConfig, dump_config
from dlfo.mcaplog import McapRecorder
from dlfo.runtime import run_service

log = logging.getLogger("dlfo.recorder")


def record(bus: Bus, cfg: DlfoConfig, stop: threading.Event, duration_s: float | None = None) -> None:
    rc = cfg.recorder
    rec = McapRecorder(
        rc.output,
        flush_period_s=rc.flush_period_s,
        chunk_size_bytes=rc.chunk_size_bytes,
        compression=rc.compression,
        foxglove_views=rc.foxglove_views,
        foxglove_max_points=rc.foxglove_max_points,
        metadata={"robot_id": cfg.bus.robot_id, "seed": str(cfg.seed)},
    )
    rec.add_attachment("config.yaml", dump_config(cfg).encode(), "application/yaml")

    def on_sample(sample) -> None:  # type: ignore[no-untyped-def]
        try:
            rec.write_sample(str(sample.key_expr), str(sample.encoding), payload_bytes(sample.payload))
        except Exception as exc:  # noqa: BLE001 - never lose the rest of the recording
            bus.diagnostic("record_error", repr(exc), key=str(sample.key_expr), level="error")

    for key in rc.topics:
        bus.subscribe_raw(key, on_sample)
    log.info("recording %s into %s", ", ".join(rc.topics), rc.output)
    bus.set_ready()
    deadline = None if duration_s is None else time.monotonic() + duration_s
    try:
        while not stop.wait(0.25):
            bus.info.update(messages=rec.stats.messages, bytes=rec.stats.bytes, file=str(rc.output))
            if deadline is not None and time.monotonic() >= deadline:
                break
    finally:
        rec.close()
        log.info("wrote %d messages (%d bytes) to %s", rec.stats.messages, rec.stats.bytes, rc.output)


def main(cfg: DlfoConfig, duration_s: float | None = None) -> int:
    return run_service("recorder", cfg, lambda bus, c, stop: record(bus, c, stop, duration_s))
