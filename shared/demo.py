"""``dlfo demo``: the pipeline in simulation, end to end, as separate processes.

Phases (each timed into ``report.json``):

1. ``launch``: a Zenoh router, the simulated robot (lockstep clock) and the recorder start
   as their own processes under the launcher;
2. ``collect``: D persistently exciting trajectories are driven over the bus;
3. ``summary``: the recording is closed and its contents are listed.

Outputs go to ``out/<run>/``: ``run.mcap`` (every topic, with Foxglove views),
``config.yaml`` (the effective configuration) and ``report.json``.
"""

from __future__ import annotations

import argparse
import json
import logging
import socket
import threading
import time
from datetime import datetime, timezone
from pathlib import Path

from dlfo import mcaplog
from dlfo.collect import PAPER_SHAPE, Collector, make_plans
from dlfo.bus import Bus
from dlfo.config import DlfoConfig, dump_config, load_config, validate_tree
from dlfo.launcher import Launcher, Profile, RouterSpec, ServiceSpec
from dlfo.runtime import install_stop_handlers, setup_logging

log = logging.getLogger("dlfo.demo")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _run_dir(cfg: DlfoConfig) -> Path:
    name = cfg.demo.run_name or datetime.now(timezone.utc).strftime("%Y%m%d-%H%M%S")
    path = Path(cfg.demo.output_dir) / name
    path.mkdir(parents=True, exist_ok=True)
    return path


def _profile(run_dir: Path, endpoint: str) -> Profile:
    return Profile(
        router=RouterSpec(listen=[endpoint]),
        services=[
            ServiceSpec(name="recorder", service="recorder", set=[f"recorder.output={run_dir / 'run.mcap'}"]),
            ServiceSpec(name="sim_robot", service="sim_robot"),
        ],
    )


def _wait_services(cfg: DlfoConfig, names: list[str], timeout_s: float = 60.0) -> None:
    from dlfo.introspect import live_services

    deadline = time.monotonic() + timeout_s
    host, port = cfg.bus.connect[0].split("/", 1)[1].rsplit(":", 1)
    while True:
        try:
            socket.create_connection((host, int(port)), timeout=0.2).close()
            break
        except OSError:
            if time.monotonic() > deadline:
                raise TimeoutError("the router did not come up") from None
            time.sleep(0.1)
    with Bus(cfg.bus, "demo-probe", liveliness=False, status=False, mode="client") as bus:
        while time.monotonic() < deadline:
            alive = {k.rsplit("/", 1)[-1] for k in live_services(bus, 0.5)}
            if set(names) <= alive:
                return
            time.sleep(0.2)
    raise TimeoutError(f"services did not come up: {sorted(set(names))}")


def run_demo(cfg: DlfoConfig, args: argparse.Namespace) -> int:
    setup_logging("demo")
    stop = threading.Event()
    install_stop_handlers(stop)
    tree = cfg.model_dump(mode="json")
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    tree["bus"]["connect"] = [endpoint]
    tree["sim"]["clock"] = "lockstep"
    if getattr(args, "paper", False):
        tree["collect"].update(PAPER_SHAPE)
    cfg = validate_tree(tree)
    run_dir = _run_dir(cfg)
    (run_dir / "config.yaml").write_text(dump_config(cfg))
    report: dict = {"config": tree, "seed": cfg.seed, "wall_s": {}, "run_dir": str(run_dir)}
    t_start = time.monotonic()

    launcher = Launcher(_profile(run_dir, endpoint), cfg)
    thread = threading.Thread(target=launcher.run, name="launcher", daemon=True)
    t0 = time.monotonic()
    thread.start()
    try:
        _wait_services(cfg, ["sim_robot", "recorder"])
        report["wall_s"]["launch"] = time.monotonic() - t0
        print(f"[demo] phase 1/3 launch: router, sim_robot, recorder up in {report['wall_s']['launch']:.1f} s")

        t0 = time.monotonic()
        plans = make_plans(cfg)
        from tqdm import tqdm

        with Bus(cfg.bus, "demo") as bus:
            collector = Collector(bus, cfg)
            time.sleep(0.5)
            total = sum(p.excitation.n_steps for p in plans)
            with tqdm(total=total, unit="step", desc="[demo] phase 2/3 collect", dynamic_ncols=True) as bar:
                for i, plan in enumerate(plans):
                    if stop.is_set():
                        break
                    bar.set_postfix_str(f"trajectory {i + 1}/{len(plans)}")
                    collector.drive(i, plan, bar)
            collector.stop_robot()
            time.sleep(1.0)
        report["wall_s"]["collect"] = time.monotonic() - t0
        report["collect"] = {"trajectories": len(plans), "steps": total}
    finally:
        launcher.stop.set()
        thread.join(15)
    mcap_path = run_dir / "run.mcap"
    counts = mcaplog.summary(mcap_path) if mcap_path.exists() else {}
    report["recording"] = {"path": str(mcap_path), "channels": counts}
    report["wall_s"]["total"] = time.monotonic() - t_start
    (run_dir / "report.json").write_text(json.dumps(report, indent=2, default=str))
    print("[demo] phase 3/3 summary: recorded")
    for topic, n in sorted(counts.items()):
        print(f"  {n:8d}  {topic}")
    print(f"[demo] done in {report['wall_s']['total']:.1f} s: {run_dir}/run.mcap, report.json")
    return 0 if counts else 1
