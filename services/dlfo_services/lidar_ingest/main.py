"""LiDAR ingest: raw sweeps in, filtered body-frame scans out (``lidar/scan``).

Run it::

    dlfo run lidar_ingest                                        # from the bus (lidar/points)
    dlfo run lidar_ingest --set lidar_ingest.source=mcap \\
        --set lidar_ingest.path=robot.mcap --set lidar_ingest.pointcloud2_topic=/ouster/points
    dlfo run lidar_ingest --set lidar_ingest.source=folder --set lidar_ingest.path=scans/

Sources: the bus; an MCAP file recorded on a ROS 2 robot holding
``sensor_msgs/msg/PointCloud2`` (decoded with the mcap ROS 2 support library); a folder
of ``.pcd``/``.ply`` files named by their timestamp in nanoseconds (or, failing that, in
name order at ``lidar_ingest.folder_rate_hz``). Each sweep is cleaned (NaN/inf dropped,
range and self-body crop, voxel downsampling; a sweep's per-point times kept for the
registration's motion de-skew) and moved to the body frame with the
extrinsic the message carries, or the configured one (the filter stage of
:mod:`dlfo.registration.pipeline`, shared with offline registration). A ROS 2 cloud is
stamped by the pipeline's rule: its header stamp when > 0, else its log time. A cloud
that is empty, too small after filtering, or malformed gives a diagnostic and is skipped.

Registration grids the scan again, coarser (``registration.params.voxel_size_m``, 0.25 m
against this stage's 0.1 m): that grid is where normals and ICP work, while the points
published here, at the finer grid, are the ones correspondences are drawn from.
"""

from __future__ import annotations

import logging
import re
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from dlfo.config import DlfoConfig
from dlfo.config.factories import scan_filter
from dlfo.registration.errors import RegistrationError
from dlfo.registration.pipeline import cloud_stamp_ns, iter_ros2_messages
from dlfo.runtime.bus import Bus
from dlfo.runtime.service import run_service
from dlfo.wire import messages as m
from dlfo.wire import topics

log = logging.getLogger("dlfo.lidar_ingest")


class Ingest:
    """Filters sweeps and publishes scans; counts what it had to skip. A sweep's per-point
    times travel with its scan (a voxel's mean time each): registration de-skews."""

    def __init__(self, bus: Bus, cfg: DlfoConfig) -> None:
        self.bus, self.cfg = bus, cfg
        # the scan pipeline's filter stage, as offline registration runs it
        self.filter = scan_filter(cfg)
        self.pub = bus.publisher(topics.LIDAR_SCAN, lossless=cfg.lidar_ingest.lossless)
        self.published = 0

    def process(self, points: np.ndarray, stamp_ns: int, source_seq: int, extrinsic: np.ndarray | None,
                time_offset_s: np.ndarray | None = None) -> bool:
        try:
            body, times = self.filter.timed(points, extrinsic, time_offset_s)
        except RegistrationError as exc:
            self.bus.diagnostic("scan_skipped", str(exc), key=topics.LIDAR_POINTS.name)
            return False
        self.pub.put(m.Scan(stamp_ns=stamp_ns, points=body, source_seq=source_seq, source_stamp_ns=stamp_ns,
                            **({"time_offset_s": times} if times is not None else {})))
        self.published += 1
        return True

    def on_cloud(self, msg: m.PointCloud) -> None:
        self.process(msg.points, msg.stamp_ns, msg.seq, msg.extrinsic, msg.time_offset_s)


def iter_folder(path: str, rate_hz: float) -> Iterator[tuple[int, np.ndarray]]:
    """(stamp [ns], points (N, 3)) of each .pcd/.ply file, ordered by the number in its name."""
    import open3d as o3d

    files = sorted(p for p in Path(path).iterdir() if p.suffix.lower() in (".pcd", ".ply"))
    numbers = [re.findall(r"\d+", p.stem) for p in files]
    stamped = all(numbers) and len({int(n[-1]) for n in numbers}) == len(files)
    order = sorted(range(len(files)), key=lambda i: int(numbers[i][-1])) if stamped else range(len(files))
    for k, i in enumerate(order):
        stamp = int(numbers[i][-1]) if stamped else int(k * 1e9 / rate_hz)
        pcd = o3d.io.read_point_cloud(str(files[i]))
        yield stamp, np.asarray(pcd.points, dtype=np.float32)


def _paced(items: Iterator[tuple[int, object]], speed: float, stop: threading.Event) -> Iterator[tuple[int, object]]:
    t0_wall = time.monotonic()
    t0_data = None
    for stamp, item in items:
        if stop.is_set():
            return
        t0_data = stamp if t0_data is None else t0_data
        delay = t0_wall + (stamp - t0_data) / 1e9 / speed - time.monotonic()
        if delay > 0 and stop.wait(delay):
            return
        yield stamp, item


def run_ingest(bus: Bus, cfg: DlfoConfig, stop: threading.Event) -> None:
    from dlfo.config.factories import point_time_spec
    from dlfo.wire.ros2 import Ros2MessageError, cloud_from_recorded

    ic = cfg.lidar_ingest
    spec = point_time_spec(cfg)
    ingest = Ingest(bus, cfg)
    if ic.source == "bus":
        bus.subscribe(topics.LIDAR_POINTS, ingest.on_cloud, newest_only=not ic.lossless)
        bus.set_ready()
        stop.wait()
        return
    bus.set_ready()  # a file source publishes only: nothing to miss
    if ic.source == "mcap":
        clouds = ((cloud_stamp_ns(ros_msg, log_time), (log_time, ros_msg))
                  for _topic, log_time, ros_msg in iter_ros2_messages(ic.path, [ic.pointcloud2_topic]))
        for seq, (_stamp, (log_time, ros_msg)) in enumerate(_paced(clouds, ic.speed, stop)):
            try:
                cloud = cloud_from_recorded(ros_msg, log_time, np.eye(4), topic=ic.pointcloud2_topic, point_time=spec)
            except Ros2MessageError as exc:
                bus.diagnostic("pointcloud2_malformed", str(exc), key=ic.pointcloud2_topic)
                continue
            ingest.process(cloud.points, cloud.stamp_ns, seq, None, cloud.time_offset_s)
    else:
        for seq, (stamp, points) in enumerate(_paced(iter_folder(ic.path, ic.folder_rate_hz), ic.speed, stop)):
            ingest.process(points, stamp, seq, None)
    log.info("source exhausted after %d scans", ingest.published)
    stop.wait()


def main(cfg: DlfoConfig) -> int:
    return run_service("lidar_ingest", cfg, run_ingest)
