"""Registration: consecutive scans -> relative transform, correspondences, LiDAR odometry.

Run it::

    dlfo run registration
    dlfo run registration --set registration.method=fgr+icp --set registration.correspondences=40

For each consecutive pair of ``lidar/scan`` messages it de-skews the newer scan when its
points carry times (``registration.deskew``), estimates the relative transform
(``registration.method``), draws M random inlier correspondences consistent with it
(never zero-filled; fewer than M are published with their count and a quality flag), and
publishes them on ``registration/pairs`` with the transform, its fitness and inlier RMSE,
both scans' stamps and sequence numbers, and the wheel command that drove the interval
between them (the rule data sets use: the newest sent by the end of the interval's first
quarter, if sent for this interval), which data sets built from the pairs take as the
input. The composed transforms go out as ``state/lidar_odom``. A failed registration
(low fitness, degenerate geometry, implausible motion) gives a diagnostic and no pairs.
A trajectory boundary (``collect/events``) or a reset of the simulator restarts the chain.
"""

from __future__ import annotations

import bisect
import logging
import queue
import threading

import numpy as np

from dlfo.config import DlfoConfig
from dlfo.config.factories import scan_registration
from dlfo.geometry import matrix_to_quat
from dlfo.learning.dataset import interval_command
from dlfo.registration.errors import RegistrationError
from dlfo.registration.odometry import LidarOdometry
from dlfo.runtime.bus import Bus
from dlfo.runtime.service import run_service
from dlfo.wire import messages as m
from dlfo.wire import topics

log = logging.getLogger("dlfo.registration")

#: Commands kept to look up the one active between two scans.
COMMAND_HISTORY = 400


class CommandHistory:
    """Wheel commands by stamp, to find the one active over a scan interval."""

    def __init__(self) -> None:
        self._stamps: list[int] = []
        self._cmds: list[m.WheelCommand] = []
        self._lock = threading.Lock()

    def add(self, cmd: m.WheelCommand) -> None:
        with self._lock:
            i = bisect.bisect_right(self._stamps, cmd.stamp_ns)
            self._stamps.insert(i, cmd.stamp_ns)
            self._cmds.insert(i, cmd)
            if len(self._stamps) > COMMAND_HISTORY:
                del self._stamps[0], self._cmds[0]

    def for_interval(self, start_ns: int, dt_s: float) -> m.WheelCommand | None:
        """The command that drove the interval starting at ``start_ns`` of ``dt_s``
        (:func:`dlfo.learning.dataset.interval_command`: the data sets' own rule), or None."""
        with self._lock:
            i = interval_command(np.asarray(self._stamps, dtype=np.int64), start_ns, dt_s)
            return self._cmds[i] if i is not None else None


class RegistrationService:
    def __init__(self, bus: Bus, cfg: DlfoConfig) -> None:
        self.bus, self.rc = bus, cfg.registration
        # the pipeline's registration stage, as offline registration runs it; an unset
        # sensor origin comes from the configured extrinsic (grazing-incidence test)
        self.stage = scan_registration(cfg)
        self.odometry = LidarOdometry()
        self.commands = CommandHistory()
        self.scans: queue.Queue[m.Scan] = queue.Queue(maxsize=0 if self.rc.lossless else self.rc.queue_size)
        self.previous: m.Scan | None = None
        self.pub_pairs = bus.publisher(topics.REGISTRATION_PAIRS)
        self.pub_odom = bus.publisher(topics.STATE_LIDAR_ODOM)
        self._restart = threading.Event()
        bus.subscribe(topics.LIDAR_SCAN, self._on_scan, newest_only=False)
        bus.subscribe(topics.CMD_WHEELS, self.commands.add)
        bus.subscribe(topics.COLLECT_EVENTS, self._on_event)
        bus.subscribe(topics.SIM_COMMAND, lambda c: self._restart.set() if c.action in ("reset", "set_world") else None)
        self.keeping_up = False  # in one of registration.keep_up_phases
        self._deskew = self.stage.deskew
        bus.subscribe(topics.RUN_PHASE, self._on_phase)

    def _on_phase(self, phase: m.RunPhase) -> None:
        self.keeping_up = phase.phase in self.rc.keep_up_phases
        self.stage.deskew = "constant_velocity" if self.keeping_up and self._deskew == "refine" else self._deskew
        self.bus.info.update(keeping_up=self.keeping_up)

    def _on_scan(self, scan: m.Scan) -> None:
        if self.keeping_up:
            while self.scans.qsize() >= self.rc.queue_size:  # only the newest wait
                try:
                    self.scans.get_nowait()
                except queue.Empty:
                    break
                self.bus.count("dropped_pairs")
        try:
            self.scans.put_nowait(scan)
        except queue.Full:
            self.scans.get_nowait()
            self.scans.put_nowait(scan)
            self.bus.count("dropped_pairs")

    def _on_event(self, ev: m.TrajectoryEvent) -> None:
        if ev.event == "start":
            self._restart.set()

    def restart_chain(self) -> None:
        self.stage.reset()
        self.odometry.reset()
        self.previous = None

    def handle(self, scan: m.Scan) -> None:
        if self._restart.is_set():
            self._restart.clear()
            self.restart_chain()
        prev = self.previous
        try:
            pair = self.stage.push(scan.points, scan.stamp_ns, scan.time_offset_s)
        except RegistrationError as exc:
            self.bus.diagnostic("scan_unusable", str(exc), key=topics.LIDAR_SCAN.name)
            return
        self.previous = scan
        if pair is None or prev is None:
            return
        result = pair.result
        if pair.dt_s <= 0:
            self.bus.diagnostic("scan_out_of_order", f"scan {scan.seq} is not after scan {prev.seq}",
                                key=topics.LIDAR_SCAN.name)
            self.restart_chain()
            return
        step = self.odometry.update(result.T_n_next, pair.dt_s, measured=result.ok)
        self._publish_odometry(scan.stamp_ns, step)
        if not result.ok or pair.correspondences is None:
            self.bus.diagnostic("registration_failed", f"{result.quality}: {result.detail}",
                                key=topics.REGISTRATION_PAIRS.name)
            return
        cmd = self.commands.for_interval(prev.stamp_ns, pair.dt_s)
        self.pub_pairs.put(m.Correspondences.from_pair(pair, method=self.stage.method,
                                                       scan_seqs=(prev.seq, scan.seq), command=cmd))
        self.bus.info.update(last_pair_ms=result.elapsed_ms, last_fitness=result.fitness,
                             scans_deskewed=self.stage.deskewed, scans_not_deskewed=self.stage.not_deskewed)

    def _publish_odometry(self, stamp_ns: int, step) -> None:  # type: ignore[no-untyped-def]
        T = step.T_odom_body
        self.pub_odom.put(m.RobotState(
            stamp_ns=stamp_ns, frame_id="odom", position=T[:3, 3], orientation=matrix_to_quat(T[:3, :3]),
            linear_velocity=step.twist[:3], angular_velocity=step.twist[3:],
        ))

    def run(self, stop: threading.Event) -> None:
        self.bus.set_ready()
        while not stop.is_set():
            try:
                scan = self.scans.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                self.handle(scan)
            except Exception as exc:  # noqa: BLE001 - one bad pair must not stop the service
                log.exception("pair failed")
                self.bus.diagnostic("registration_error", repr(exc), level="error")
                self.restart_chain()


def main(cfg: DlfoConfig) -> int:
    return run_service("registration", cfg, lambda bus, c, stop: RegistrationService(bus, c).run(stop))
