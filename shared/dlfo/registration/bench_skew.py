"""Motion-skew benchmark: LiDAR odometry drift and correspondence error of skewed sweeps.

``run_bench()`` drives a smooth path (forward speed 1 m/s +- 30 %, yaw rate up to
``yaw_rate_max``, both changing within seconds) through a random room of
:mod:`dlfo.registration.synthetic`, and casts the sweeps a spinning 16x1024 LiDAR takes on
it at each rate in ``rates_hz``: each column from the body pose of its own instant
(stamped at the last column, as :class:`dlfo.wire.messages.PointCloud` is). Each drive is
registered four ways through the scan pipeline's stages (filter, ICP, correspondences):

- ``deskewed``: the skewed sweeps de-skewed as the live registration and offline
  registration do by default (``registration.deskew=refine``, :mod:`dlfo.registration.deskew`);
- ``cv``: de-skewed with the previous pair's motion only (``constant_velocity``, KISS-ICP's);
- ``raw``: the same sweeps taken as if instantaneous;
- ``instantaneous``: sweeps cast all at once from the stamp's pose (no skew: the floor).

Measured for each:

- ``drift_pct``: the end position of the composed registration (LiDAR odometry) against the
  true end position, in percent of the distance driven;
- ``pair_err_cm``: the correspondences' point-to-plane residual under the TRUE relative
  motion (what the learner's observation loss sees at the true poses; 0 for perfect
  pairs), mean over all pairs [cm].

Each figure is the mean over ``drives`` drives (each its own room and path: one drive's
drift is a random walk and varies a lot). Keys ``drift_pct_<variant>`` and
``pair_err_cm_<variant>`` are the worse of the rates; the per-rate figures carry the rate
in the key (``drift_pct_deskewed_10hz``); ``drift_target_met`` / ``pair_err_target_met``
say whether the de-skewed figure is within 1.5 x the instantaneous one + 0.1.
"""

from __future__ import annotations

import time

import numpy as np

from dlfo.geometry import se3_exp
from dlfo.registration import synthetic as syn
from dlfo.registration.correspondences import CorrespondenceParams
from dlfo.registration.filtering import FilterParams
from dlfo.registration.params import RegistrationParams
from dlfo.registration.pipeline import ScanFilter, ScanPipeline, ScanRegistration

VARIANTS = ("deskewed", "cv", "raw", "instantaneous")
#: Fine integration step of the true path [s].
_FINE_S = 0.001


class _Path:
    """A smooth planar drive: body twist (v(t), 0, 0, 0, 0, omega(t)), poses on a fine grid."""

    def __init__(self, T0: np.ndarray, duration_s: float, speed: float, yaw_rate_max: float, seed: int) -> None:
        rng = np.random.default_rng(seed)
        ph = rng.uniform(0, 2 * np.pi, 3)
        self.t = np.arange(0.0, duration_s + 0.5, _FINE_S)
        v = speed * (1.0 + 0.3 * np.sin(2 * np.pi * self.t / 3.0 + ph[0]))
        w = yaw_rate_max * (0.6 * np.sin(2 * np.pi * self.t / 4.0 + ph[1]) + 0.4 * np.sin(2 * np.pi * self.t / 1.7
                                                                                               + ph[2]))
        self.twist = np.zeros((self.t.size, 6))
        self.twist[:, 0], self.twist[:, 5] = v, w
        poses = [T0]
        for k in range(self.t.size - 1):
            poses.append(poses[-1] @ se3_exp(self.twist[k] * _FINE_S))
        self.poses = np.stack(poses)
        self.distance = float(np.sum(v[:-1]) * _FINE_S)

    def at(self, t: float) -> np.ndarray:
        k = min(int(t / _FINE_S), self.t.size - 2)
        return self.poses[k] @ se3_exp(self.twist[k] * (t - self.t[k]))

    def distance_to(self, t: float) -> float:
        return float(np.sum(self.twist[: int(round(t / _FINE_S)), 0]) * _FINE_S)


def _run_variant(sweeps: list[tuple[int, np.ndarray, np.ndarray | None]], deskew: str, robot: syn.RobotGeometry,
                 truth: list[np.ndarray], seed: int) -> tuple[float, float, int]:
    """(end position error [m], mean point-to-plane residual under the true motion [m],
    pairs refused) of one registered drive."""
    filt = FilterParams(body_box_min=robot.body_box_min, body_box_max=robot.body_box_max, voxel_size_m=0.1,
                        max_range_m=30.0)
    params = RegistrationParams(sensor_origin_m=tuple(robot.T_body_sensor[:3, 3]))
    pipe = ScanPipeline(ScanFilter(filt, robot.T_body_sensor),
                        ScanRegistration("icp", params, 40, np.random.default_rng(seed), CorrespondenceParams(),
                                         deskew=deskew))
    T_est = truth[0].copy()
    residuals: list[np.ndarray] = []
    refused = 0
    for k, (stamp, pts, tau) in enumerate(sweeps):
        pair = pipe.push(pts, stamp, None, tau)
        if pair is None:
            continue
        if not pair.result.ok:
            refused += 1
        T_est = T_est @ pair.result.T_n_next  # a refused pair still moves the odometry by its guess
        c = pair.correspondences
        if c is not None and len(c.src):
            T_true = np.linalg.inv(truth[k - 1]) @ truth[k]  # body(k) -> body(k-1)
            R, t = T_true[:3, :3], T_true[:3, 3]
            moved = c.dst.astype(np.float64) @ R.T + t  # targets in frame n under the truth
            n = c.dst_normals.astype(np.float64) @ R.T
            residuals.append(np.abs(np.einsum("ij,ij->i", moved - c.src, n)))
    err = float(np.linalg.norm(T_est[:2, 3] - truth[-1][:2, 3]))
    return err, float(np.mean(np.concatenate(residuals))) if residuals else float("nan"), refused


def run_bench(rates_hz: tuple[float, ...] = (10.0, 20.0), drives: int = 3, duration_s: float = 6.0,
              speed: float = 1.0, yaw_rate_max: float = 0.8, noise_m: float = 0.01, seed: int = 0) -> dict:
    """Measure every variant at every rate over ``drives`` drives (each its own room and
    path; figures are means over them, see the module docstring); one flat dict."""
    t_start = time.perf_counter()
    robot = syn.RobotGeometry()
    lidar = syn.LidarModel(range_noise_m=noise_m)
    sums: dict[str, list[float]] = {}
    for drive in range(drives):
        rng = np.random.default_rng([seed, drive])
        scene = syn.random_room(rng, size_xy=(30.0, 24.0), clear_radius=7.0)
        # start on the left of the cleared disk, heading +x: the path winds within it
        path = _Path(syn.pose_xyz_yaw(-3.0, 0.0, 0.0, 0.0), duration_s, speed, yaw_rate_max, seed * 1000 + drive)
        for rate in rates_hz:
            period = 1.0 / rate
            stamps_s = [(k + 1) * period for k in range(int(duration_s * rate))]
            truth = [path.at(t) for t in stamps_s]
            skewed, instant = [], []
            for k, t in enumerate(stamps_s):
                pts, tau = syn.simulate_sweep(scene, lambda dt, t=t, path=path: path.at(t + dt), rng, period_s=period,
                                              lidar=lidar, robot=robot)
                stamp = int(round(t * 1e9))
                skewed.append((stamp, pts, tau))
                instant.append((stamp, syn.simulate_scan(scene, truth[k], rng, lidar, robot), None))
            distance = path.distance_to(stamps_s[-1]) - path.distance_to(stamps_s[0])
            tag = f"{int(round(rate))}hz"
            for variant, sweeps, deskew in (("deskewed", skewed, "refine"), ("cv", skewed, "constant_velocity"),
                                            ("raw", skewed, "none"), ("instantaneous", instant, "none")):
                err, pair_err, refused = _run_variant(sweeps, deskew, robot, truth, seed)
                for key, value in ((f"drift_pct_{variant}_{tag}", 100.0 * err / distance),
                                   (f"pair_err_cm_{variant}_{tag}", 100.0 * pair_err),
                                   (f"pairs_refused_{variant}_{tag}", refused)):
                    sums.setdefault(key, []).append(value)
            sums.setdefault(f"distance_m_{tag}", []).append(distance)
    out: dict = {k: round(float(np.mean(v)), 4) if not k.startswith("pairs_refused") else int(np.sum(v))
                 for k, v in sums.items()}
    for variant in VARIANTS:
        for what in ("drift_pct", "pair_err_cm"):
            out[f"{what}_{variant}"] = max(out[f"{what}_{variant}_{int(round(r))}hz"] for r in rates_hz)
    d, i = out["drift_pct_deskewed"], out["drift_pct_instantaneous"]
    pd, pi = out["pair_err_cm_deskewed"], out["pair_err_cm_instantaneous"]
    out["drift_target_met"] = bool(d <= 1.5 * i + 0.1)
    out["pair_err_target_met"] = bool(pd <= 1.5 * pi + 0.1)
    out.update(rates_hz=",".join(f"{r:g}" for r in rates_hz), drives=drives, duration_s=duration_s,
               speed_mps=speed, yaw_rate_max_radps=yaw_rate_max, noise_m=noise_m, seed=seed,
               wall_s=round(time.perf_counter() - t_start, 1))
    return out
