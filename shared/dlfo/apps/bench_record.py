"""``dlfo bench record``: how big a recording is, and what recording costs.

Two parts, one flat JSON object on the last stdout line:

- the size of a default demo's ``run.mcap``: ``demo_mcap_mb`` and
  ``bytes_per_min_driving`` (file bytes per minute of simulated driving: control
  intervals the robot applied, ``robot/applied``, times the control period). By default a
  ``dlfo demo`` is run for it (about 4 minutes on 2 cores, under
  ``out/bench-record-<time>/``); ``--param mcap=PATH`` measures an existing demo's file
  instead, ``--param demo=false`` skips this part;
- the recorder under a sensor load: a router, ``dlfo record`` and a publisher process
  sending ``rate_hz`` LiDAR sweeps of ``beams`` x ``azimuth`` points with the state,
  command, applied input, filtered scan and controller status of each control period,
  for ``seconds``. ``recorder_cpu_pct`` is the recorder process's CPU time over that
  wall time (100 = one core); ``dropped`` is what was published but is missing from the
  file (payloads, or views where the policy keeps only those); ``recorder_mb_per_min``
  is the file's growth.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import textwrap
import time
import uuid
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from dlfo.recording.mcaplog import summary
from dlfo.runtime.netutil import free_port, wait_endpoint

#: Publishes the sensor load; prints the number of sends per key as JSON at the end.
PUBLISHER = textwrap.dedent(
    """
    import json, sys, time
    import numpy as np
    from dlfo.runtime.bus import Bus
    from dlfo.config import load_config
    from dlfo.wire import messages as m, topics
    rate, seconds, beams, azimuth = float(sys.argv[1]), float(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
    cfg = load_config(None, sys.argv[5:])
    rng = np.random.default_rng(0)
    # a sweep like the simulator's: unit directions times ranges, no-return rows as NaN
    az = np.linspace(-np.pi, np.pi, azimuth, endpoint=False)
    el = np.radians(np.linspace(-15, 15, beams))
    dirs = np.stack(np.broadcast_arrays(np.cos(el)[:, None] * np.cos(az), np.cos(el)[:, None] * np.sin(az),
                                        np.sin(el)[:, None]), -1).reshape(-1, 3)
    with Bus(cfg.bus, "bench_publisher", status=False) as bus:
        pubs = {t.name: bus.publisher(t, lossless=True) for t in (topics.LIDAR_POINTS, topics.LIDAR_SCAN,
                topics.STATE_TRUTH, topics.CMD_WHEELS, topics.ROBOT_APPLIED, topics.CONTROLLER_STATUS)}
        time.sleep(1.0)
        n, t0 = 0, time.monotonic()
        while time.monotonic() - t0 < seconds:
            stamp = int(n / rate * 1e9)
            ranges = rng.uniform(1.0, 20.0, len(dirs))[:, None]
            pts = (dirs * ranges).astype("<f4")
            pts[rng.random(len(pts)) < 0.3] = np.nan
            state = m.RobotState(stamp_ns=stamp, position=[0.01 * n, 0, 0], orientation=[1, 0, 0, 0])
            pubs["lidar/points"].put(m.PointCloud(stamp_ns=stamp, points=pts, scan_index=n))
            pubs["lidar/scan"].put(m.Scan(stamp_ns=stamp, points=pts[::6][np.isfinite(pts[::6]).all(1)]))
            pubs["state/truth"].put(state)
            pubs["cmd/wheels"].put(m.WheelCommand(stamp_ns=stamp, left=0.1, right=0.2))
            pubs["robot/applied"].put(m.AppliedInput(stamp_ns=stamp, left=0.1, right=0.2, state_after=state))
            pubs["controller/status"].put(m.ControllerStatus(stamp_ns=stamp, position_error_m=0.01))
            n += 1
            time.sleep(max(0.0, t0 + n / rate - time.monotonic()))
        time.sleep(1.0)
    print(json.dumps({name: p.sent for name, p in pubs.items()}))
    """
)


def _dlfo(*args: str) -> list[str]:
    return [sys.executable, "-m", "dlfo.apps.cli", *args]


def recording_figures(path: str | Path, control_period_s: float = 0.05) -> dict[str, Any]:
    """Size of a recording, and its bytes per minute of driving (see module docstring)."""
    size = Path(path).stat().st_size
    counts = summary(path)
    intervals = sum(n for key, n in counts.items() if key.startswith("dlfo/") and key.endswith("/robot/applied"))
    minutes = intervals * control_period_s / 60.0
    return {"mcap_mb": round(size / 1e6, 2), "driving_min": round(minutes, 2),
            "bytes_per_min_driving": int(size / minutes) if minutes else None}


def _demo_file(out_dir: Path) -> Path:
    out_dir.mkdir(parents=True, exist_ok=True)
    proc = subprocess.run(_dlfo("demo", "--set", f"demo.output_dir={out_dir}", "--set", "demo.run_name=demo"),
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=3600)
    path = out_dir / "demo" / "run.mcap"
    if not path.exists():
        raise RuntimeError(f"the demo (exit {proc.returncode}) wrote no {path}")
    return path


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def recorder_load(seconds: float = 10.0, rate_hz: float = 20.0, beams: int = 16, azimuth: int = 1024) -> dict:
    """The recorder's CPU and losses under the sensor load (see module docstring)."""
    import psutil

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    sets = [f"bus.connect=[{endpoint}]", f"bus.robot_id=bench{uuid.uuid4().hex[:6]}"]
    set_args = [a for s in sets for a in ("--set", s)]
    with tempfile.TemporaryDirectory(prefix="dlfo-bench-record-") as tmp:
        out = Path(tmp) / "load.mcap"
        router = subprocess.Popen(_dlfo("router", "--listen", endpoint), stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL)
        recorder = None
        try:
            if not wait_endpoint(endpoint, 15):
                raise RuntimeError("the router did not come up")
            recorder = subprocess.Popen(_dlfo("record", "-o", str(out), *set_args), stdout=subprocess.DEVNULL,
                                        stderr=subprocess.DEVNULL)
            time.sleep(2.0)  # subscribed before the load starts
            rp = psutil.Process(recorder.pid)
            cpu0, t0 = sum(rp.cpu_times()[:2]), time.monotonic()
            pub = subprocess.run([sys.executable, "-c", PUBLISHER, str(rate_hz), str(seconds), str(beams),
                                  str(azimuth), *sets], capture_output=True, text=True, timeout=seconds + 60)
            cpu1, t1 = sum(rp.cpu_times()[:2]), time.monotonic()
            if pub.returncode != 0:
                raise RuntimeError(f"the publisher failed: {pub.stderr[-400:]}")
            sent = json.loads(pub.stdout.strip().splitlines()[-1])
        finally:
            if recorder is not None:
                _stop(recorder)
            _stop(router)
        counts = summary(out)
        robot = sets[1].split("=", 1)[1]
        recorded = {name: counts.get(f"dlfo/{robot}/{name}", 0) for name in sent}
        return {
            "recorder_cpu_pct": round(100.0 * (cpu1 - cpu0) / (t1 - t0), 1),
            "dropped": int(sum(max(0, n - recorded[name]) for name, n in sent.items())),
            "recorder_mb_per_min": round(out.stat().st_size / 1e6 / (seconds / 60.0), 1),
            "load_sweeps": int(sent.get("lidar/points", 0)),
            "load_rate_hz": rate_hz,
            "load_points_per_sweep": beams * azimuth,
        }


def run_bench(mcap: str | None = None, demo: bool = True, seconds: float = 10.0, rate_hz: float = 20.0,
              beams: int = 16, azimuth: int = 1024, control_period_s: float = 0.05) -> dict[str, Any]:
    result: dict[str, Any] = {}
    if mcap or demo:
        path = Path(mcap) if mcap else _demo_file(
            Path("out") / f"bench-record-{datetime.now(UTC).strftime('%Y%m%d-%H%M%S')}")
        fig = recording_figures(path, control_period_s)
        result.update(demo_mcap_mb=fig["mcap_mb"], bytes_per_min_driving=fig["bytes_per_min_driving"],
                      demo_driving_min=fig["driving_min"], demo_mcap=str(path))
    result.update(recorder_load(seconds, rate_hz, beams, azimuth))
    result["cpu_count"] = os.cpu_count()
    return result
