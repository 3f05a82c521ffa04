"""System benchmarks over the bus: ``dlfo bench controller`` and ``dlfo bench e2e``.

Both start real processes (a router and services under the launcher, on loopback and
free ports) and measure with the wall clock of this host, which every process shares.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from dlfo.config import DlfoConfig, load_config
from dlfo.runtime.bus import Bus
from dlfo.runtime.launcher import Launcher, Profile, RouterSpec, ServiceSpec
from dlfo.runtime.netutil import free_port, wait_endpoint
from dlfo.wire import messages as m
from dlfo.wire import topics


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


class _Stack:
    """A router and some services in a background launcher."""

    def __init__(self, services: list[str], sets: list[str]) -> None:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.cfg: DlfoConfig = load_config(None, [f"bus.connect=[{endpoint}]", "bus.robot_id=bench", *sets])
        profile = Profile(router=RouterSpec(listen=[endpoint]),
                          services=[ServiceSpec(name=s, service=s) for s in services])
        self._log = tempfile.TemporaryFile("w+")
        self.launcher = Launcher(profile, self.cfg, out=self._log)
        self.thread = threading.Thread(target=self.launcher.run, daemon=True)

    def __enter__(self) -> _Stack:
        self.thread.start()
        wait_endpoint(self.cfg.bus.connect[0], 30.0)
        return self

    def __exit__(self, *exc: object) -> None:
        self.launcher.stop.set()
        self.thread.join(15)


def _weights(version: int) -> m.ModelWeights:
    from dlfo.model import PortHamiltonianSE3, fingerprint, make_nominal, save_weights

    model = PortHamiltonianSE3(make_nominal())
    blob = save_weights(model)
    return m.ModelWeights(version=version, sha256=hashlib.sha256(blob).hexdigest(), architecture=fingerprint(model),
                          blob=np.frombuffer(blob, np.uint8))


def _latencies(cfg: DlfoConfig, duration_s: float, pushes: int) -> dict[str, Any]:
    """Command latency vs its source stamp, and push-to-use of weights, on a live stack."""
    lat: list[float] = []
    status: list[tuple[float, str]] = []
    with Bus(cfg.bus, "bench") as bus:
        def on_cmd(c: m.WheelCommand) -> None:
            lat.append((time.time_ns() - c.stamp_ns) / 1e6)

        bus.subscribe(topics.CMD_WHEELS, on_cmd)
        bus.subscribe(topics.CONTROLLER_STATUS, lambda s: status.append((time.monotonic(), s.model_version)))
        deadline = time.monotonic() + 60
        while not lat and time.monotonic() < deadline:
            time.sleep(0.1)
        lat.clear()
        time.sleep(duration_s)
        pub = bus.publisher(topics.MODEL_WEIGHTS)
        push_ms = []
        for k in range(1, pushes + 1):
            t0 = time.monotonic()
            pub.put(_weights(k))
            want = f"v{k}"
            while time.monotonic() - t0 < 10 and not any(v == want and t >= t0 for t, v in status[-50:]):
                time.sleep(0.001)
            hit = [t for t, v in status if v == want and t >= t0]
            if hit:
                push_ms.append((hit[0] - t0) * 1e3)
            time.sleep(0.3)
    lat = lat[5:]
    return {"cmd_latency_ms": lat, "push_ms": push_ms}


def run_controller_bench(duration_s: float = 8.0) -> dict[str, Any]:
    """Compute time per step (nominal, learned network model) and state-to-command over the bus."""
    import torch

    from dlfo.control.bench import run_bench as core_bench
    from dlfo.model import HamiltonianAdapter, ModelOptions, PortHamiltonianSE3, make_nominal

    torch.set_num_threads(1)
    learned = HamiltonianAdapter(PortHamiltonianSE3(make_nominal(), ModelOptions(mass="state", damping="state")),
                                 version="state-dependent")
    result = dict(core_bench(learned_model=learned))
    result["learned_model"] = "dlfo.model state-dependent M and D networks"
    # The learner's default architecture (constant residual terms) costs what nominal does.
    default = HamiltonianAdapter(PortHamiltonianSE3(make_nominal()), version="default")
    plain = core_bench(learned_model=default)
    result["step_ms_p50_learned_default"] = plain["step_ms_p50_learned"]
    result["step_ms_p99_learned_default"] = plain["step_ms_p99_learned"]
    sets = ["sim.world=empty", "controller.reference.kind=circle", "controller.model=nominal",
            "controller.trigger=state"]
    with _Stack(["sim_robot", "controller"], sets) as stack:
        lat = _latencies(stack.cfg, duration_s, pushes=0)["cmd_latency_ms"]
    result["state_to_cmd_ms_p50"] = _pct(lat, 50)
    result["state_to_cmd_ms_p99"] = _pct(lat, 99)
    result["state_to_cmd_samples"] = len(lat)
    return result


def run_e2e_bench(duration_s: float = 8.0, pushes: int = 5, demo: bool = True) -> dict[str, Any]:
    """Scan-to-command latency (LiDAR odometry as the controller's state), push-to-use, and
    the wall time of a reduced demo (3 trajectories of 60 steps, learned model only)."""
    result: dict[str, Any] = {}
    sets = ["sim.world=room", "controller.state_source=lidar_odom", "controller.trigger=state",
            "controller.model=latest", "controller.reference.kind=pose", "controller.reference.goal=[1.0, 0.0, 0.0]"]
    with _Stack(["sim_robot", "lidar_ingest", "registration", "controller"], sets) as stack:
        out = _latencies(stack.cfg, duration_s, pushes)
    result["scan_to_cmd_ms_p50"] = _pct(out["cmd_latency_ms"], 50)
    result["scan_to_cmd_ms_p99"] = _pct(out["cmd_latency_ms"], 99)
    result["scan_to_cmd_samples"] = len(out["cmd_latency_ms"])
    result["push_to_use_ms"] = _pct(out["push_ms"], 50)
    result["push_to_use_ms_max"] = max(out["push_ms"]) if out["push_ms"] else float("nan")
    result["pushes_used"] = len(out["push_ms"])
    if demo:
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.monotonic()
            subprocess.run([sys.executable, "-m", "dlfo.apps.cli", "demo", "--set", f"demo.output_dir={tmp}",
                            "--set", "demo.run_name=bench", "--set", "collect.trajectories=3",
                            "--set", "collect.steps=60", "--set", "demo.models=[learned]"],
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=1800)
            result["demo_wall_s"] = time.monotonic() - t0
            report = Path(tmp) / "bench" / "report.json"
            if report.exists():
                for phase, secs in json.loads(report.read_text()).get("wall_s", {}).items():
                    result[f"demo_{phase}_s"] = secs
        result["demo_config"] = "3 trajectories x 60 steps, learned model only"
    return result
