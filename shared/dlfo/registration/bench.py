"""Registration benchmark on synthetic LiDAR drives with exact ground truth.

``run_bench()`` simulates short constant-twist drives (about 1 m/s, yaw rate up to
0.6 rad/s, scans 0.05 s apart, 1 cm range noise) through random rooms with
:mod:`dlfo.registration.synthetic`, then streams each drive through a
:class:`~dlfo.registration.registrar.Registrar` per method, as a registration service would
(each scan filtered and prepared once, the previous scan's preparation reused, the previous
motion as initial guess; the first pair of each drive starts from identity).

Measured per method and scan size (16x1024, 32x1024):
- ``pair_ms``: preparation of the new scan + registration against the previous one, wall
  time; ``pair_cpu_ms`` the process CPU time of the same (all threads), which is less
  sensitive to other load on a shared machine (``load_avg_1min_*`` records that load);
  ``prepare_ms`` and ``register_ms`` its two stages (voxel grid, normals and local shape of
  the new scan; the back-end and the quality checks); the sweep's filter (``filter_ms``) and
  the drawing of the correspondences (``corr_ms``, headline only) are timed apart from it;
- transform error against the truth (translation [cm], rotation [deg]);
- inlier ratio (registration fitness) and the number of flagged pairs.
For the default method at 16x1024 also the correspondences (M per pair): the fraction within
5 cm of their true match, and the speed bias, i.e. the signed difference between the forward
motion a robust rigid fit to the pairs implies and the true motion, projected on the true
translation, in percent, averaged over pairs. The same bias for nearest-point pairs is
reported for comparison (``nn_corr_speed_bias_pct``).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

import numpy as np

from dlfo.geometry import invert_transform
from dlfo.registration import synthetic as syn
from dlfo.registration.correspondences import (
    CorrespondenceParams,
    implied_transform,
    sample_correspondences,
)
from dlfo.registration.filtering import FilterParams, preprocess_scan
from dlfo.registration.methods import DEFAULT_METHOD, REGISTRATION_METHODS, method_available
from dlfo.registration.params import RegistrationParams
from dlfo.registration.prepare import PreparedScan
from dlfo.registration.quality import RegistrationResult
from dlfo.registration.registrar import Registrar
from dlfo.registration.transforms import transform_error

#: Scan sizes benchmarked: name -> LiDAR model.
SIZES = {"16x1024": syn.LIDAR_16, "32x1024": syn.LIDAR_32}
#: A correspondence within this distance of its true match counts as an inlier [m].
CORR_INLIER_M = 0.05


@dataclass(frozen=True)
class _Drive:
    scans: list[np.ndarray]  # sensor-frame sweeps
    poses: np.ndarray  # (S, 4, 4) T_world_body


def _simulate(lidar: syn.LidarModel, n_drives: int, steps: int, seed: int) -> list[_Drive]:
    rng = np.random.default_rng(seed)
    drives = []
    for _ in range(n_drives):
        scene = syn.random_room(rng)
        poses = syn.random_drive(scene, rng, steps)
        drives.append(_Drive([syn.simulate_scan(scene, T, rng, lidar) for T in poses], poses))
    return drives


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def _speed_bias_pct(T_est: np.ndarray, T_true: np.ndarray) -> float:
    """Signed forward-motion bias of ``T_est`` [%]: ``t_est . t_true / |t_true|^2 - 1``."""
    t = T_true[:3, 3]
    return float((T_est[:3, 3] @ t / (t @ t) - 1.0) * 100.0)


def _bench_method(
    method: str,
    drives: list[_Drive],
    reg_params: RegistrationParams,
    filt: FilterParams,
    robot: syn.RobotGeometry,
    m_corr: int,
    with_corr: bool,
    seed: int,
) -> dict[str, list[float]]:
    """Stream every drive through one method; per-pair measurements."""
    out: dict[str, list[float]] = {
        k: []
        for k in (
            "pair_ms",
            "pair_cpu_ms",
            "prepare_ms",
            "register_ms",
            "filter_ms",
            "trans_cm",
            "rot_deg",
            "fitness",
            "flagged",
            "corr_ms",
            "corr_inlier",
            "corr_bias",
            "nn_bias",
            "corr_count",
        )
    }
    rng = np.random.default_rng(seed)
    for drive in drives:
        registrar = Registrar(method, reg_params)
        for k, pts in enumerate(drive.scans):
            t0 = time.perf_counter()
            body = preprocess_scan(pts, robot.T_body_sensor, filt)
            t1 = time.perf_counter()
            previous = registrar.previous
            c1 = time.process_time()
            prepared = registrar.prepare(body)
            t_prep = time.perf_counter()
            result = registrar.push(prepared)
            t2, c2 = time.perf_counter(), time.process_time()
            if result is None or previous is None or registrar.previous is None:
                continue
            T_true = invert_transform(drive.poses[k - 1]) @ drive.poses[k]
            e_t, e_r = transform_error(result.T_n_next, T_true)
            out["filter_ms"].append((t1 - t0) * 1e3)
            out["pair_ms"].append((t2 - t1) * 1e3)
            out["prepare_ms"].append((t_prep - t1) * 1e3)
            out["register_ms"].append((t2 - t_prep) * 1e3)
            out["pair_cpu_ms"].append((c2 - c1) * 1e3)
            out["trans_cm"].append(e_t * 100.0)
            out["rot_deg"].append(e_r)
            out["fitness"].append(result.fitness)
            out["flagged"].append(float(not result.ok))
            if with_corr:
                _bench_corr(out, previous, registrar.previous, result, T_true, m_corr, rng)
    return out


def _bench_corr(
    out: dict[str, list[float]],
    scan_n: PreparedScan,
    scan_next: PreparedScan,
    result: RegistrationResult,
    T_true: np.ndarray,
    m_corr: int,
    rng: np.random.Generator,
) -> None:
    """Correspondence quality of one pair (plane projection, and nearest point for contrast)."""
    t0 = time.perf_counter()
    c = sample_correspondences(scan_n, scan_next, result, m_corr, rng)
    out["corr_ms"].append((time.perf_counter() - t0) * 1e3)
    T_next_n = invert_transform(T_true)
    true_next = c.src.astype(np.float64) @ T_next_n[:3, :3].T + T_next_n[:3, 3]
    out["corr_inlier"].append(
        float(np.mean(np.linalg.norm(c.dst - true_next, axis=1) < CORR_INLIER_M))
    )
    out["corr_count"].append(float(c.count))
    out["corr_bias"].append(_speed_bias_pct(implied_transform(c.src, c.dst), T_true))
    nn = sample_correspondences(
        scan_n, scan_next, result, m_corr, rng, CorrespondenceParams(pairing="nearest_point")
    )
    out["nn_bias"].append(_speed_bias_pct(implied_transform(nn.src, nn.dst), T_true))


def _bench_kiss(
    drives: list[_Drive], robot: syn.RobotGeometry, filt: FilterParams
) -> dict[str, float]:
    """KISS-ICP 1.3 per-frame time and pair error, if the package is importable."""
    try:
        from kiss_icp.config import KISSConfig
        from kiss_icp.kiss_icp import KissICP
    except ImportError:
        return {}
    times, errs = [], []
    for drive in drives:
        cfg = KISSConfig()
        cfg.data.deskew = False
        cfg.data.max_range = 60.0
        cfg.mapping.voxel_size = 0.5
        cfg.registration.max_num_threads = 2
        odo = KissICP(config=cfg)
        for k, pts in enumerate(drive.scans):
            body = preprocess_scan(pts, robot.T_body_sensor, filt).astype(np.float64)
            prev_pose = odo.last_pose.copy()
            t0 = time.perf_counter()
            odo.register_frame(body, np.zeros(len(body)))
            if k > 0:
                times.append((time.perf_counter() - t0) * 1e3)
                T_true = invert_transform(drive.poses[k - 1]) @ drive.poses[k]
                errs.append(transform_error(invert_transform(prev_pose) @ odo.last_pose, T_true)[0] * 100.0)
    return {"kiss_icp_frame_ms_p50": _pct(times, 50), "kiss_icp_trans_err_cm_p95": _pct(errs, 95)}


def run_bench(
    n_drives: int = 6,
    steps_per_drive: int = 5,
    methods: tuple[str, ...] | None = None,
    m_corr: int = 256,
    seed: int = 0,
    include_kiss_icp: bool = True,
) -> dict[str, float | int | str]:
    """Run the benchmark; returns one flat dict of measured numbers (see module docstring).

    Args:
        n_drives: drives (each in a new random room) per scan size.
        steps_per_drive: registered pairs per drive.
        methods: back-ends; ``None`` = all registered (``gicp`` only if installed).
        m_corr: correspondences per pair (M).
        seed: seed of scenes, poses, noise and sampling.
        include_kiss_icp: also time KISS-ICP if it is importable.
    """
    available = [m for m in REGISTRATION_METHODS if method_available(m)]
    # the default (headline) method first, so the slow global methods cannot disturb it
    names = methods or tuple(sorted(available, key=lambda m: m != DEFAULT_METHOD))
    robot = syn.RobotGeometry()
    reg_params = RegistrationParams(sensor_origin_m=tuple(robot.T_body_sensor[:3, 3]))
    filt = FilterParams(body_box_min=robot.body_box_min, body_box_max=robot.body_box_max)
    res: dict[str, float | int | str] = {
        "default_method": DEFAULT_METHOD,
        "m_corr": m_corr,
        "load_avg_1min_start": _load_average(),
    }
    for size, lidar in SIZES.items():
        drives = _simulate(lidar, n_drives, steps_per_drive, seed)
        for method in names:
            headline = method == DEFAULT_METHOD and size == "16x1024"
            r = _bench_method(method, drives, reg_params, filt, robot, m_corr, headline, seed)
            key = f"{method}_{size}"
            res[f"{key}_pair_ms_p50"] = _pct(r["pair_ms"], 50)
            res[f"{key}_pair_ms_p99"] = _pct(r["pair_ms"], 99)
            res[f"{key}_pair_cpu_ms_p50"] = _pct(r["pair_cpu_ms"], 50)
            res[f"{key}_prepare_ms_p50"] = _pct(r["prepare_ms"], 50)
            res[f"{key}_register_ms_p50"] = _pct(r["register_ms"], 50)
            res[f"{key}_trans_err_cm_p95"] = _pct(r["trans_cm"], 95)
            res[f"{key}_rot_err_deg_p95"] = _pct(r["rot_deg"], 95)
            res[f"{key}_inlier_ratio"] = float(np.mean(r["fitness"]))
            res[f"{key}_flagged"] = int(sum(r["flagged"]))
            res[f"{key}_pairs"] = len(r["pair_ms"])
            if headline:
                res.update(_headline(r))
            if method == "fgr" and size == "16x1024":
                res["fgr_pair_ms_p50"] = _pct(r["pair_ms"], 50)
        if include_kiss_icp and size == "16x1024":
            res.update(_bench_kiss(drives, robot, filt))
    res["load_avg_1min_end"] = _load_average()
    return res


def _load_average() -> float:
    """1-minute system load average (timings on a shared machine depend on it); NaN if unknown."""
    try:
        return float(os.getloadavg()[0])
    except OSError:
        return float("nan")


def _headline(r: dict[str, list[float]]) -> dict[str, float | int | str]:
    return {
        "pair_ms_p50": _pct(r["pair_ms"], 50),
        "pair_ms_p99": _pct(r["pair_ms"], 99),
        "pair_cpu_ms_p50": _pct(r["pair_cpu_ms"], 50),
        "prepare_ms_p50": _pct(r["prepare_ms"], 50),
        "register_ms_p50": _pct(r["register_ms"], 50),
        "filter_ms_p50": _pct(r["filter_ms"], 50),
        "corr_ms_p50": _pct(r["corr_ms"], 50),
        "trans_err_cm_p95": _pct(r["trans_cm"], 95),
        "rot_err_deg_p95": _pct(r["rot_deg"], 95),
        "corr_inlier_ratio": float(np.mean(r["corr_inlier"])),
        "corr_count_min": int(min(r["corr_count"])),
        "corr_speed_bias_pct": float(np.mean(r["corr_bias"])),
        "corr_speed_bias_abs_p95_pct": _pct(np.abs(r["corr_bias"]).tolist(), 95),
        "nn_corr_speed_bias_pct": float(np.mean(r["nn_bias"])),
    }
