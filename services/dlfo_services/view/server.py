"""``dlfo view``: the running system, live in Foxglove.

Run it beside a running system (or as the ``view`` service of a profile)::

    dlfo view                                   # ws://127.0.0.1:8765
    dlfo view --host 0.0.0.0 --port 8765        # reachable from other machines
    dlfo view --set view.raw_clouds=true        # raw sweeps too, not only the scans

then, in Foxglove, *Open connection* -> *Foxglove WebSocket* -> ``ws://<host>:8765`` and
import ``deploy/foxglove/dlfo-layout.json`` (3D scene, plots, logs).

A Foxglove WebSocket server (the ``foxglove-sdk`` package) fed from the bus with the
same readable views the recorder writes (:mod:`dlfo.recording.views`): ``/tf``, the
filtered scans (every ``view.cloud_every``-th, at most ``view.cloud_max_points`` points,
so a Wi-Fi link keeps up), the reference and the driven path, the robot pose, tracking
error, commands and model version as plottable JSON channels (``controller/status``,
``cmd/wheels``, ``model/weights`` without the blob), service status, and diagnostics as
``foxglove.Log``. Stamps are on one clock (``view.time_base``); with simulation time the
server also broadcasts it, so the app's clock follows the simulator. Sensor topics are
taken newest-only: a slow link drops old clouds, never delays the newest. The latest
reference and model are sent again every ``LATCH_PERIOD_S``, so a client that connects
late still draws the reference path.

Known limitation of ``foxglove-sdk`` 0.30: its server sends a channel's advertisement
before it records the channel as advertised to that client, so a subscription that
arrives in between (a loaded machine) is refused with "Unknown channel ID" and that panel
stays empty. Reconnecting the app subscribes again; the test clients do so themselves.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

from dlfo.config import DlfoConfig
from dlfo.recording.views import RunClock, ViewConverter, ViewMessage, resolve_time_base
from dlfo.runtime.bus import Bus, payload_bytes
from dlfo.wire import codec, topics
from dlfo.wire import messages as m

log = logging.getLogger("dlfo.view")

#: Topics the view shows (the raw sweeps only with ``view.raw_clouds``).
VIEW_TOPICS = (topics.STATE_TRUTH, topics.STATE_LIDAR_ODOM, topics.LIDAR_SCAN, topics.CMD_WHEELS,
               topics.CONTROLLER_STATUS, topics.REFERENCE, topics.DIAGNOSTICS, topics.MODEL_WEIGHTS,
               topics.ROBOT_APPLIED, topics.WHEELS_ODOM, topics.REGISTRATION_PAIRS, topics.COLLECT_EVENTS,
               topics.RUN_PHASE, topics.SIM_CLOCK, topics.SIM_COMMAND, topics.CONTROLLER_COMMAND,
               topics.MODEL_CHANGE)
#: Seconds between repeats of the latest reference and model for late clients.
LATCH_PERIOD_S = 2.0
_LATCHED = (m.ReferenceTrajectory, m.ModelWeights, m.RunPhase)
#: Longest gap between time broadcasts to the app [ns of the run clock].
_TIME_EVERY_NS = 50_000_000


class ViewError(RuntimeError):
    """The live view cannot start (the text says why)."""


class LiveView:
    """Serves the bus of one robot to Foxglove clients (see module docstring)."""

    def __init__(self, bus: Bus, cfg: DlfoConfig) -> None:
        import foxglove
        from foxglove.websocket import Capability

        self.foxglove = foxglove
        self.bus, self.vc = bus, cfg.view
        self.clock = RunClock(resolve_time_base(self.vc.time_base, cfg.sim.clock))
        self.convert = ViewConverter(max_points=self.vc.cloud_max_points, path_every=self.vc.path_every,
                                     path_poses=self.vc.path_poses, path_emit_every=10)
        self.context = foxglove.Context()
        self._lock = threading.Lock()
        self._channels: dict[tuple[str, str], Any] = {}
        self._counts: dict[str, int] = {}
        self._latched: dict[str, tuple[str, m.Message]] = {}  # key -> (key, newest message)
        self._last_time_sent = -_TIME_EVERY_NS
        self.sent = 0
        self.errors = 0
        capabilities = [Capability.Time] if self.clock.base == "sim" else []
        try:
            self.server = foxglove.start_server(
                name=f"dlfo {bus.robot_id}", host=self.vc.host, port=self.vc.port, capabilities=capabilities,
                context=self.context, message_backlog_size=self.vc.backlog,
            )
        except RuntimeError as exc:  # FoxgloveError: the port is taken, the address is not ours
            raise ViewError(f"cannot serve Foxglove on {self.vc.host}:{self.vc.port}: {exc}; "
                            "choose another with --port or view.port") from None
        shown = list(VIEW_TOPICS) + ([topics.LIDAR_POINTS] if self.vc.raw_clouds else [])
        for topic in shown:
            key = topic.key(bus.robot_id)
            bus.subscribe(topic, lambda msg, key=key: self.on_message(key, msg))
        bus.subscribe_raw(f"dlfo/{bus.robot_id}/status/*", self._on_status_sample)

    @property
    def port(self) -> int:
        return int(self.server.port)

    def _on_status_sample(self, sample: Any) -> None:
        try:
            msg = codec.decode(payload_bytes(sample.payload), m.ServiceStatus)
        except codec.DecodeError:
            return  # the bus reports bad samples to the services that use them
        self.on_message(str(sample.key_expr), msg)

    def _channel(self, view: ViewMessage) -> Any:
        ident = (view.topic, view.schema.name)
        ch = self._channels.get(ident)
        if ch is None:
            s = view.schema
            ch = self.foxglove.Channel(
                view.topic, schema=self.foxglove.Schema(name=s.name, encoding=s.encoding, data=s.data),
                message_encoding=s.message_encoding, context=self.context, metadata={"clock": self.clock.base},
            )
            self._channels[ident] = ch
        return ch

    def _decimated(self, key: str, msg: m.Message) -> bool:
        """Whether a cloud is skipped (only every ``cloud_every``-th goes out)."""
        if not isinstance(msg, (m.PointCloud, m.Scan)):
            return False
        n = self._counts.get(key, 0)
        self._counts[key] = n + 1
        return n % self.vc.cloud_every != 0

    def on_message(self, key: str, msg: m.Message) -> None:
        """Send the views of one bus message to every connected client."""
        try:
            with self._lock:
                self.clock.observe(msg.stamp_ns)
                log_time = self.clock.log_time()
                stamp = self.clock.stamp_of(msg.stamp_ns, log_time)
                out = self.convert.frames(key, msg, stamp)
                if not self._decimated(key, msg):
                    out += self.convert.views(key, msg, stamp)
                if isinstance(msg, _LATCHED):
                    self._latched[key] = (key, msg)
                for view in out:
                    self._channel(view).log(view.data, log_time=log_time)
                    self.sent += 1
                if self.clock.base == "sim" and log_time - self._last_time_sent >= _TIME_EVERY_NS:
                    self.server.broadcast_time(log_time)
                    self._last_time_sent = log_time
        except Exception as exc:  # noqa: BLE001 - one bad message must not stop the view
            self.errors += 1
            self.bus.diagnostic("view_error", repr(exc), key=key)

    def repeat_latched(self) -> None:
        """Send the latest reference, model and phase again (for clients that joined late)."""
        with self._lock:
            for key, msg in list(self._latched.values()):
                log_time = self.clock.log_time()
                for view in self.convert.views(key, msg, log_time):
                    self._channel(view).log(view.data, log_time=log_time)

    def run(self, stop: threading.Event) -> None:
        log.info("Foxglove WebSocket server on ws://%s:%d (robot %s, clock: %s)", self.vc.host, self.port,
                 self.bus.robot_id, self.clock.description)
        self.bus.info.update(port=self.port, host=self.vc.host, clock=self.clock.base)
        self.bus.set_ready()
        next_latch = time.monotonic() + LATCH_PERIOD_S
        try:
            while not stop.wait(0.25):
                self.bus.info.update(sent=self.sent, errors=self.errors, channels=len(self._channels))
                if time.monotonic() >= next_latch:
                    self.repeat_latched()
                    next_latch = time.monotonic() + LATCH_PERIOD_S
        finally:
            self.server.stop()


def run_view(bus: Bus, cfg: DlfoConfig, stop: threading.Event) -> int:
    """Serve until ``stop``; 1 when the server cannot start."""
    try:
        view = LiveView(bus, cfg)
    except ViewError as exc:
        log.error("%s", exc)
        bus.diagnostic("view_failed", str(exc), level="error")
        time.sleep(0.2)  # let the diagnostic leave before the session closes
        return 1
    view.run(stop)
    return 0
