"""One scan pipeline: raw sweeps -> filtered body-frame scans -> registered pairs.

The live services and offline registration of recordings (``dlfo train``) run the same
two stages, with parameters given as plain objects (no config, no transport):

1. :class:`ScanFilter` (the LiDAR ingest): a sensor-frame sweep ``(N, 3)`` and its
   extrinsic ``T_body_sensor`` (4, 4) -> filtered body-frame points ``(K, 3)`` float32 [m]
   (:func:`~dlfo.registration.filtering.preprocess_scan`);
2. :class:`ScanRegistration` (the registration service): consecutive filtered scans ->
   ``T_n_next`` (maps body(n+1) into body(n)) and up to M correspondences
   (:class:`ScanPair`).

:class:`ScanPipeline` chains both over a stream of ``(stamp [ns], points, extrinsic)``
sweeps (:meth:`ScanPipeline.pairs`), as offline registration does.

**Stamp rule for clouds** (:func:`cloud_stamp_ns`): a cloud's stamp is the stamp of its
message header (the sensor's acquisition time) when the header has one that is > 0, else
the time the message was logged or received. The ingest of ROS 2 recordings and the
reader of ROS 2 bags for training both follow it.

**Unusable scans.** A sweep that is empty or too small after filtering, or after the
registration's downsampling, raises :class:`~dlfo.registration.errors.RegistrationError`
and is skipped: the chain goes on from the previous scan (the pair then spans the gap and
carries both scans' stamps).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np

from dlfo.registration.correspondences import PointPairs, sample_correspondences
from dlfo.registration.deskew import ConstantVelocity, deskew_points, twist_of_motion
from dlfo.registration.errors import RegistrationError
from dlfo.registration.filtering import FilterParams, filter_scan, preprocess_scan
from dlfo.registration.params import CorrespondenceParams, RegistrationParams
from dlfo.registration.prepare import PreparedScan
from dlfo.registration.quality import RegistrationResult
from dlfo.registration.registrar import Registrar
from dlfo.registration.transforms import transform_error

#: De-skew modes of :class:`ScanRegistration`.
DESKEW_MODES = ("refine", "constant_velocity", "none")
#: A refined motion further than this from the first registration is not taken [m], [deg].
REFINE_MAX_STEP_M = 0.03
REFINE_MAX_STEP_DEG = 1.5


def cloud_stamp_ns(ros_msg: object, log_time_ns: int) -> int:
    """The stamp [ns] of a decoded ROS 2 cloud message (the module's stamp rule): its
    ``header.stamp`` when present and > 0, else ``log_time_ns``."""
    st = getattr(getattr(ros_msg, "header", None), "stamp", None)
    if st is None:
        return int(log_time_ns)
    try:
        ns = int(st.sec) * 1_000_000_000 + int(st.nanosec)
    except (AttributeError, TypeError, ValueError):
        return int(log_time_ns)
    return ns if ns > 0 else int(log_time_ns)


def iter_ros2_messages(path: str, topics: list[str]) -> Iterator[tuple[str, int, object]]:
    """(topic, log time [ns], decoded message) of the given topics of a ROS 2 MCAP file."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, channel, message, ros_msg in reader.iter_decoded_messages(topics=topics):
            yield channel.topic, message.log_time, ros_msg


class ScanFilter:
    """Stage 1: sensor-frame sweeps -> filtered body-frame points.

    ``default_extrinsic`` (4, 4) ``T_body_sensor`` is used for a sweep given without an
    extrinsic of its own, or with the identity (a sensor that does not know where it sits).
    """

    def __init__(self, params: FilterParams, default_extrinsic: np.ndarray | None = None) -> None:
        self.params = params
        self.default_extrinsic = np.eye(4) if default_extrinsic is None else np.asarray(default_extrinsic, float)

    def extrinsic_for(self, extrinsic: np.ndarray | None) -> np.ndarray:
        """(4, 4) ``T_body_sensor`` a sweep is moved to the body frame with."""
        if extrinsic is None or np.allclose(extrinsic, np.eye(4)):
            return self.default_extrinsic
        return np.asarray(extrinsic, float)

    def __call__(self, points_sensor: np.ndarray, extrinsic: np.ndarray | None = None) -> np.ndarray:
        """(N, 3) sensor-frame sweep -> (K, 3) float32 body-frame points [m].

        Raises:
            RegistrationError: the sweep is unusable (empty, too few points, malformed).
        """
        return preprocess_scan(points_sensor, self.extrinsic_for(extrinsic), self.params)

    def timed(self, points_sensor: np.ndarray, extrinsic: np.ndarray | None = None,
              time_offset_s: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """(K, 3) float32 body-frame points and, for a sweep with per-point times
        ``time_offset_s`` (N,) [s], their (K,) times (each point still in the body frame of
        its own instant: the registration stage de-skews); else None.

        Raises:
            RegistrationError: the sweep is unusable (empty, too few points, malformed).
        """
        return filter_scan(points_sensor, self.extrinsic_for(extrinsic), self.params, time_offset_s)


@dataclass
class ScanPair:
    """One registered pair of consecutive scans n, n+1.

    Attributes:
        stamps_ns: (scan n, scan n+1) stamps [ns].
        result: the registration (``result.T_n_next`` (4, 4) maps body(n+1) into body(n));
            check ``result.ok``.
        correspondences: up to M correspondences when the result is usable and scan n+1 is
            after scan n, else None.
    """

    stamps_ns: tuple[int, int]
    result: RegistrationResult
    correspondences: PointPairs | None

    @property
    def dt_s(self) -> float:
        """Time between the two scans [s] (<= 0: scan n+1 is not after scan n)."""
        return (self.stamps_ns[1] - self.stamps_ns[0]) / 1e9


class ScanRegistration:
    """Stage 2: consecutive filtered body-frame scans -> :class:`ScanPair`, de-skewing scans
    that carry per-point times.

    De-skew (``deskew``, :mod:`dlfo.registration.deskew`): a scan's points are moved to the
    body frame at its stamp with a constant twist over the sweep:

    - ``constant_velocity``: the previous pair's motion (KISS-ICP's model), one registration;
    - ``refine``: that first, then the scan is de-skewed again with the motion just
      registered for its own interval (the twist over exactly its sweep) and registered
      once more from that result (a few ICP iterations more);
    - ``none``: scans are taken as they are.

    At the start of a chain no motion is known: the first two scans go in as they are; once
    their pair gives a motion the second is de-skewed with it, so that no pair mixes a
    de-skewed scan with one taken as it came. A motion older than ``deskew_max_age_s`` is
    not used.

    ``params.sensor_origin_m`` None is filled in from the first extrinsic given to
    :meth:`set_sensor_origin` (the translation of ``T_body_sensor``).
    """

    def __init__(self, method: str, params: RegistrationParams, correspondences: int,
                 rng: np.random.Generator, pairing: CorrespondenceParams | None = None, *,
                 deskew: str = "refine", deskew_max_age_s: float = 0.5) -> None:
        if deskew not in DESKEW_MODES:
            raise ValueError(f"deskew must be one of {DESKEW_MODES}, got {deskew!r}")
        self.registrar = Registrar(method, params)
        self.correspondences = correspondences
        self.pairing = pairing
        self.rng = rng
        self.previous_stamp_ns: int | None = None
        self.deskew = deskew
        self.motion = ConstantVelocity(max_age_s=deskew_max_age_s)
        #: scans de-skewed / taken as they are although they had point times (no motion yet)
        self.deskewed = 0
        self.not_deskewed = 0

    @property
    def method(self) -> str:
        return self.registrar.method

    def set_sensor_origin(self, T_body_sensor: np.ndarray) -> None:
        """Orient normals towards this LiDAR position unless the parameters name one."""
        if self.registrar.params.sensor_origin_m is None:
            origin = tuple(float(x) for x in np.asarray(T_body_sensor)[:3, 3])
            self.registrar.params = self.registrar.params.model_copy(update={"sensor_origin_m": origin})

    def push(self, points_body: np.ndarray, stamp_ns: int, time_offset_s: np.ndarray | None = None
             ) -> ScanPair | None:
        """Register the next scan against the previous one.

        Args:
            points_body: (N, 3) filtered points, each in the body frame of its own instant.
            stamp_ns: the scan's stamp [ns] (its last point).
            time_offset_s: (N,) each point's time from the stamp [s]; None or empty: an
                instantaneous scan.

        Returns None for the first scan of a chain.

        Raises:
            RegistrationError: the scan is unusable; the previous scan is kept.
        """
        timed = self.deskew != "none" and time_offset_s is not None and np.size(time_offset_s) > 0
        twist = self.motion.twist_for(stamp_ns) if timed else None
        if timed:
            if twist is None:
                self.not_deskewed += 1
            else:
                self.deskewed += 1
        pts = deskew_points(points_body, time_offset_s, twist) if twist is not None else points_body
        prepared: PreparedScan = self.registrar.prepare(pts)
        scan_prev = self.registrar.previous
        result = self.registrar.push(prepared)
        prev_stamp, self.previous_stamp_ns = self.previous_stamp_ns, int(stamp_ns)
        if result is None or scan_prev is None or prev_stamp is None:
            return None
        dt = (int(stamp_ns) - prev_stamp) / 1e9
        if timed and result.ok and dt > 0:
            own = twist_of_motion(result.T_n_next, dt)  # the twist over this scan's own sweep
            if twist is None:
                # the chain's first motion: the next scan is registered against this one de-skewed
                self.registrar.previous = self.registrar.prepare(deskew_points(points_body, time_offset_s, own))
            elif self.deskew == "refine":
                again = self.registrar.prepare(deskew_points(points_body, time_offset_s, own))
                refined = self.registrar.register(scan_prev, again, result.T_n_next)
                # the de-skew moves points by at most the skew; a refined motion far from the
                # first is ICP gone to another minimum: the first is kept
                moved_m, turned_deg = transform_error(refined.T_n_next, result.T_n_next)
                if refined.ok and moved_m < REFINE_MAX_STEP_M and turned_deg < REFINE_MAX_STEP_DEG:
                    prepared, result = again, refined
                    self.registrar.previous, self.registrar.motion_prior = again, refined.T_n_next
        if result.ok and dt > 0:
            self.motion.update(result.T_n_next, dt, stamp_ns)
        pair = ScanPair(stamps_ns=(prev_stamp, int(stamp_ns)), result=result, correspondences=None)
        if result.ok and pair.dt_s > 0:
            pair.correspondences = sample_correspondences(scan_prev, prepared, result, self.correspondences,
                                                          self.rng, self.pairing)
        return pair

    def reset(self) -> None:
        """Restart the chain (trajectory boundary, out-of-order scan) and forget the motion."""
        self.registrar.reset()
        self.previous_stamp_ns = None
        self.motion.reset()


class ScanPipeline:
    """Both stages over a stream of sweeps (offline registration of recordings)."""

    def __init__(self, scan_filter: ScanFilter, registration: ScanRegistration) -> None:
        self.filter = scan_filter
        self.registration = registration

    def push(self, points_sensor: np.ndarray, stamp_ns: int, extrinsic: np.ndarray | None = None,
             time_offset_s: np.ndarray | None = None) -> ScanPair | None:
        """Filter one sweep and register it (see :meth:`ScanRegistration.push`)."""
        T = self.filter.extrinsic_for(extrinsic)
        self.registration.set_sensor_origin(T)
        points, times = self.filter.timed(points_sensor, T, time_offset_s)
        return self.registration.push(points, stamp_ns, times)

    def reset(self) -> None:
        """Restart the chain and forget the motion."""
        self.registration.reset()

    def pairs(self, sweeps: Iterable[tuple]) -> Iterator[ScanPair]:
        """Pairs with usable correspondences from ``(stamp [ns], (N, 3) sensor points,
        (4, 4) extrinsic or None[, (N,) point times [s]])`` sweeps in stamp order; unusable
        sweeps are skipped."""
        for stamp, points, extrinsic, *rest in sweeps:
            try:
                pair = self.push(points, stamp, extrinsic, rest[0] if rest else None)
            except RegistrationError:
                continue
            if pair is not None and pair.correspondences is not None:
                yield pair
