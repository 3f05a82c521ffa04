"""The common shape of a dlfo service process.

:func:`run_service` installs SIGINT/SIGTERM handlers that set a stop event, opens the
service's :class:`~dlfo.runtime.bus.Bus`, runs the service body until it returns or the stop event
is set, and closes the bus. A service module exposes ``main(cfg) -> int`` that calls it.
"""

from __future__ import annotations

import ctypes
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

from dlfo.config import DlfoConfig, dump_config
from dlfo.runtime.bus import Bus

log = logging.getLogger(__name__)

ServiceBody = Callable[[Bus, DlfoConfig, threading.Event], None]


def setup_logging(name: str, level: str | None = None) -> None:
    level = level or os.environ.get("DLFO_LOG", "INFO")
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.INFO),
        format=f"%(asctime)s %(levelname).1s {name}: %(message)s",
        datefmt="%H:%M:%S",
        stream=sys.stderr,
        force=True,
    )


class SteadyWallClock:
    """Wall-clock stamps that never step: the UNIX time read once at construction plus
    the monotonic time elapsed since. A wall clock stepped backward or forward (NTP, a
    manual set) then neither reorders nor jumps the stamps of a running source; they drift
    from the wall clock only as the monotonic clock does."""

    def __init__(self) -> None:
        self._wall0 = time.time_ns()
        self._mono0 = time.monotonic_ns()

    def now_ns(self) -> int:
        return self._wall0 + (time.monotonic_ns() - self._mono0)


def die_with_parent() -> None:
    """Ask the kernel to send this process SIGTERM when its parent dies (Linux only):
    for service processes under the launcher and worker processes under a service."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def install_stop_handlers(stop: threading.Event) -> None:
    """SIGINT and SIGTERM set ``stop`` (a second signal exits at once)."""

    def handler(signum: int, _frame: object) -> None:
        if stop.is_set():
            os._exit(128 + signum)
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def save_effective_config(cfg: DlfoConfig, directory: str | os.PathLike, name: str = "config.yaml") -> Path:
    """Write the effective configuration next to a run's outputs, for reproducibility."""
    path = Path(directory) / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(dump_config(cfg))
    return path


def run_periodic(period_s: float, tick: Callable[[], None], stop: threading.Event,
                 on_late: Callable[[], None] | None = None) -> None:
    """Call ``tick`` every ``period_s`` seconds until ``stop`` is set.

    Ticks keep a fixed schedule; a tick that overruns its slot restarts the schedule from
    now (no burst of catch-up ticks) and calls ``on_late``.
    """
    next_t = time.monotonic()
    while not stop.is_set():
        next_t += period_s
        tick()
        delay = next_t - time.monotonic()
        if delay > 0:
            stop.wait(delay)
        else:
            if on_late is not None:
                on_late()
            next_t = time.monotonic()


def run_service(name: str, cfg: DlfoConfig, body: ServiceBody) -> int:
    """Run one service until it finishes or is told to stop; returns the exit code."""
    setup_logging(name)
    stop = threading.Event()
    install_stop_handlers(stop)
    bus = Bus(cfg.bus, name, ready=False)  # the body announces readiness (Bus.set_ready)
    log.info("up (pid %d, robot %s)", os.getpid(), cfg.bus.robot_id)
    try:
        body(bus, cfg, stop)
    finally:
        bus.state = "stopping"
        bus.close()
        log.info("stopped")
    return 0
