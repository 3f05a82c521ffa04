"""A spinning multi-beam LiDAR ray-cast with ``mujoco.mj_multiRay``.

Beam b (0 = lowest) has elevation evenly spaced over ``vfov_deg``; azimuth step a covers
[0, 2 pi) counter-clockwise from the sensor x axis. Ray (b, a) has the sensor-frame unit
direction (cos e_b cos az_a, cos e_b sin az_a, sin e_b) and flat index b * n_azimuth + a.
All rays of one scan are cast from the sensor pose at the scan stamp (no motion skew).

MuJoCo details handled here: ``mj_multiRay`` needs a flat direction array, an int32
``geomid`` and float64 ``dist`` output, and ``normal=None`` passed positionally; its
``cutoff`` only culls geoms by bounding volume, so returns are range-gated here; the robot
is excluded by geom group; geom poses must be current (``mj_kinematics`` / ``mj_forward``
after the last ``mj_step``), which the caller guarantees.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import mujoco
import numpy as np

from dlfo.geometry import rpy_to_matrix
from dlfo.sim.mjcf import ROBOT_GEOM_GROUP
from dlfo.sim.params import LidarParams

#: Number of MuJoCo geom groups (mjNGROUP).
_N_GEOM_GROUPS = 6


@dataclass(frozen=True)
class LidarScan:
    """One LiDAR revolution.

    Attributes:
        stamp_s: simulation time of the scan [s].
        points: (N, 3) float32 returns in the SENSOR frame [m] (valid returns only).
        ring: (N,) uint16 beam index of each point (0 = lowest elevation).
        azimuth_index: (N,) uint16 azimuth step of each point.
        geom_id: (N,) int32 MuJoCo geom each ray hit (ground truth, for tests and labels).
        ranges: (n_beams, n_azimuth) float32 measured range [m]; NaN where no valid return.
        T_body_sensor: (4, 4) float64 extrinsic, sensor frame -> body frame.
        T_world_sensor: (4, 4) float64 true sensor pose at ``stamp_s``, sensor -> world.
        time_offset_s: (N,) float32 firing time of each point minus ``stamp_s`` [s] (zero for
            an instantaneous scan; in [-1/rate, 0] for a motion-skewed sweep).
    """

    stamp_s: float
    points: np.ndarray
    ring: np.ndarray
    azimuth_index: np.ndarray
    geom_id: np.ndarray
    ranges: np.ndarray
    T_body_sensor: np.ndarray
    T_world_sensor: np.ndarray
    time_offset_s: np.ndarray


def extrinsic_matrix(params: LidarParams) -> np.ndarray:
    """(4, 4) float64 transform sensor -> body from ``translation_m`` and ``rpy_rad``."""
    t = np.eye(4)
    t[:3, :3] = rpy_to_matrix(*params.rpy_rad)
    t[:3, 3] = params.translation_m
    return t


def beam_directions(params: LidarParams) -> np.ndarray:
    """(n_beams * n_azimuth, 3) float64 unit ray directions in the sensor frame (beam-major)."""
    lo, hi = np.deg2rad(params.vfov_deg)
    elev = (
        np.linspace(lo, hi, params.n_beams) if params.n_beams > 1 else np.array([0.5 * (lo + hi)])
    )
    azim = 2.0 * np.pi * np.arange(params.n_azimuth) / params.n_azimuth
    ce, se = np.cos(elev)[:, None], np.sin(elev)[:, None]  # (B, 1)
    dirs = np.stack(
        [
            ce * np.cos(azim)[None, :],
            ce * np.sin(azim)[None, :],
            np.broadcast_to(se, (elev.size, azim.size)),
        ],
        axis=-1,
    )  # (B, A, 3)
    return np.ascontiguousarray(dirs.reshape(-1, 3))


class SpinningLidar:
    """Ray-casting LiDAR attached to a body of a MuJoCo model.

    Args:
        model: compiled model holding the world and the robot.
        params: beam pattern, range gate, noise, extrinsic.
        body_id: id of the body the sensor is bolted to (extrinsic is relative to it).
        rng: generator for range noise and dropout (owned by the caller; seeded).
        exclude_group: geom group that is invisible to the sensor (the robot's own).
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        params: LidarParams,
        body_id: int,
        rng: np.random.Generator,
        *,
        exclude_group: int = ROBOT_GEOM_GROUP,
    ) -> None:
        self.model = model
        self.params = params
        self.body_id = int(body_id)
        self.rng = rng
        self.T_body_sensor = extrinsic_matrix(params)  # (4, 4)
        self.directions = beam_directions(params)  # (N, 3) sensor frame
        self.n_rays = self.directions.shape[0]
        mask = np.ones(_N_GEOM_GROUPS, dtype=np.uint8)
        mask[exclude_group] = 0
        self._geomgroup = mask
        self._dist = np.empty(self.n_rays, dtype=np.float64)
        self._geomid = np.empty(self.n_rays, dtype=np.int32)
        self._world_dirs = np.empty((self.n_rays, 3), dtype=np.float64)
        self._split = self.n_rays // 2 if params.n_threads > 1 else self.n_rays
        self._aux_data = mujoco.MjData(model) if params.n_threads > 1 else None
        self._pool = ThreadPoolExecutor(max_workers=1) if params.n_threads > 1 else None

    def close(self) -> None:
        """Stop the helper thread (idempotent)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None

    def sensor_pose(self, data: mujoco.MjData) -> np.ndarray:
        """(4, 4) sensor -> world pose from the body pose in ``data`` (current kinematics)."""
        t_wb = np.eye(4)
        t_wb[:3, :3] = data.xmat[self.body_id].reshape(3, 3)
        t_wb[:3, 3] = data.xpos[self.body_id]
        return t_wb @ self.T_body_sensor

    def _cast(self, data: mujoco.MjData, origin: np.ndarray, lo: int, hi: int) -> None:
        """Cast rays [lo, hi) into the preallocated outputs."""
        n = hi - lo
        if n <= 0:
            return
        mujoco.mj_multiRay(
            self.model,
            data,
            origin,
            self._world_dirs[lo:hi].reshape(-1),
            self._geomgroup,
            1,
            -1,
            self._geomid[lo:hi],
            self._dist[lo:hi],
            None,
            n,
            self.params.max_range_m,
        )

    def cast(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Noise-free ray cast from the current sensor pose.

        Returns:
            (dist (N,) float64 [m], -1 where nothing was hit; geomid (N,) int32, -1 for no hit;
            T_world_sensor (4, 4)). Arrays are internal buffers: copy to keep them.
        """
        t_ws = self.sensor_pose(data)
        np.matmul(self.directions, t_ws[:3, :3].T, out=self._world_dirs)  # (N, 3) world frame
        origin = np.ascontiguousarray(t_ws[:3, 3])
        if self._pool is not None and self._aux_data is not None:
            aux = self._aux_data
            aux.qpos[:] = data.qpos
            aux.mocap_pos[:] = data.mocap_pos
            aux.mocap_quat[:] = data.mocap_quat
            mujoco.mj_kinematics(self.model, aux)
            job = self._pool.submit(self._cast, aux, origin, self._split, self.n_rays)
            self._cast(data, origin, 0, self._split)
            job.result()
        else:
            self._cast(data, origin, 0, self.n_rays)
        return self._dist, self._geomid, t_ws

    def scan(self, data: mujoco.MjData, stamp_s: float) -> LidarScan:
        """One instantaneous revolution with range gating, Gaussian range noise and dropout."""
        dist, geomid, t_ws = self.cast(data)
        return self.finish(dist, geomid, t_ws, stamp_s, np.zeros(self.n_rays))

    def finish(
        self,
        dist: np.ndarray,
        geomid: np.ndarray,
        t_ws: np.ndarray,
        stamp_s: float,
        time_offset_s: np.ndarray,
    ) -> LidarScan:
        """Range-gate, add noise and dropout to raw beam-major hits (N,) and build the scan."""
        p = self.params
        noise = self.rng.standard_normal(self.n_rays) * p.range_noise_std_m  # (N,)
        keep = self.rng.random(self.n_rays) >= p.dropout_prob  # (N,) bool
        valid = (geomid >= 0) & (dist >= p.min_range_m) & (dist <= p.max_range_m) & keep
        measured = dist + noise
        valid &= measured > 0.0
        ranges = np.full(self.n_rays, np.nan, dtype=np.float32)
        ranges[valid] = measured[valid]
        idx = np.flatnonzero(valid)
        points = (self.directions[idx] * measured[idx, None]).astype(np.float32)  # (N_valid, 3)
        return LidarScan(
            stamp_s=float(stamp_s),
            points=points,
            ring=(idx // p.n_azimuth).astype(np.uint16),
            azimuth_index=(idx % p.n_azimuth).astype(np.uint16),
            geom_id=geomid[idx].astype(np.int32),
            ranges=ranges.reshape(p.n_beams, p.n_azimuth),
            T_body_sensor=self.T_body_sensor.copy(),
            T_world_sensor=t_ws,
            time_offset_s=np.asarray(time_offset_s)[idx].astype(np.float32),
        )


class SweepRecorder:
    """Builds motion-skewed revolutions: azimuth column a fires at t0 + (a + 1) / (A rate).

    Call :meth:`advance` after every physics step with current kinematics; each call fires
    the columns that are due from the sensor pose at that instant. A finished revolution is
    stamped at its last column, with ``T_world_sensor`` the pose then, and points left in the
    sensor frame of their own firing instant (raw, not de-skewed).
    """

    def __init__(self, lidar: SpinningLidar, t0: float) -> None:
        self.lidar = lidar
        p = lidar.params
        self.period_s = 1.0 / p.rate_hz
        # Column-major copies so that a block of columns is one contiguous ray range.
        dirs = lidar.directions.reshape(p.n_beams, p.n_azimuth, 3)
        self._dirs_col = np.ascontiguousarray(dirs.transpose(1, 0, 2).reshape(-1, 3))  # (A*B, 3)
        self._world = np.empty_like(self._dirs_col)
        self._dist = np.empty(lidar.n_rays, dtype=np.float64)
        self._geomid = np.empty(lidar.n_rays, dtype=np.int32)
        self._fired_at = np.empty(p.n_azimuth, dtype=np.float64)
        self.restart(t0)

    def restart(self, t0: float) -> None:
        """Start a new revolution at time ``t0`` [s], dropping a partial one."""
        self.t_start = float(t0)
        self.next_col = 0

    def _fire(self, data: mujoco.MjData, t: float, a0: int, a1: int) -> None:
        lid, nb = self.lidar, self.lidar.params.n_beams
        t_ws = lid.sensor_pose(data)
        lo, hi = a0 * nb, a1 * nb
        np.matmul(self._dirs_col[lo:hi], t_ws[:3, :3].T, out=self._world[lo:hi])
        mujoco.mj_multiRay(
            lid.model,
            data,
            np.ascontiguousarray(t_ws[:3, 3]),
            self._world[lo:hi].reshape(-1),
            lid._geomgroup,
            1,
            -1,
            self._geomid[lo:hi],
            self._dist[lo:hi],
            None,
            hi - lo,
            lid.params.max_range_m,
        )
        self._fired_at[a0:a1] = t

    def advance(self, data: mujoco.MjData, t: float) -> list[LidarScan]:
        """Fire all columns due by time ``t`` [s]; return the revolutions completed (0 or more)."""
        p, done = self.lidar.params, []
        while True:
            due = int(np.floor((t - self.t_start) / self.period_s * p.n_azimuth + 1e-6))
            due = min(max(due, 0), p.n_azimuth)
            if due > self.next_col:
                self._fire(data, t, self.next_col, due)
                self.next_col = due
            if self.next_col < p.n_azimuth:
                return done
            done.append(self._complete(data, t))
            self.restart(self.t_start + self.period_s)

    def _complete(self, data: mujoco.MjData, t: float) -> LidarScan:
        p = self.lidar.params
        dist = self._dist.reshape(p.n_azimuth, p.n_beams).T.reshape(-1).copy()  # (B*A,)
        geomid = self._geomid.reshape(p.n_azimuth, p.n_beams).T.reshape(-1).copy()
        offsets = np.broadcast_to(self._fired_at[None, :] - t, (p.n_beams, p.n_azimuth)).reshape(-1)
        return self.lidar.finish(dist, geomid, self.lidar.sensor_pose(data), t, offsets)
