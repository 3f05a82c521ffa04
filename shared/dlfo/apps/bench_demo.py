"""``dlfo bench demo``: the whole demo N times (seeds 0..N-1), optionally under CPU load.

Each run is its own ``dlfo demo`` process writing ``<bench dir>/seed-<i>/``; its
``report.json`` gives the numbers, including where the time went (per stretch of the run:
wall time, CPU time of every process, the simulator's physics, LiDAR, publishing and
waiting for commands), printed per run and averaged in the JSON line. ``--load K`` runs K
busy-loop processes beside the demos (started before the first run, killed after the last,
also on Ctrl-C or an error).
``run.mcap`` is deleted after each run unless ``--keep``. Further ``--set`` overrides go to
every run. The last stdout line is one flat JSON object (:func:`aggregate`).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from dlfo.apps.report import DemoReport, as_report

#: A pure-Python busy loop: one process keeps one core busy; it ends by itself once its
#: parent (pid in argv[1]) is gone, so a bench killed with SIGKILL leaves no load behind.
BUSY_LOOP = """import os, sys
parent = int(sys.argv[1])
while True:
    for _ in range(200000):
        pass
    if os.getppid() != parent:
        break
"""
#: Longest wait for one demo run [s].
RUN_TIMEOUT_S = 3600.0


@contextlib.contextmanager
def busy_load(k: int) -> Iterator[list[subprocess.Popen]]:
    """K busy-loop processes while the block runs; always stopped and reaped afterwards."""
    procs: list[subprocess.Popen] = []
    try:
        for _ in range(max(0, int(k))):
            procs.append(subprocess.Popen([sys.executable, "-c", BUSY_LOOP, str(os.getpid())],
                                          stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                          stderr=subprocess.DEVNULL, start_new_session=True))
        yield procs
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        for p in procs:
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(10)


@contextlib.contextmanager
def _sigterm_unwinds() -> Iterator[None]:
    """SIGTERM raises KeyboardInterrupt here, so the cleanup of the runs and the load happens."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(_signum: int, _frame: object) -> None:
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def _max(values: list[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    if not vals:
        return None
    return float("nan") if any(math.isnan(v) for v in vals) else max(vals)


def _no_summary(reason: str) -> dict[str, Any]:
    return {"passed": False, "failed_checks": [reason], "learned_over_nominal": None,
            "stab_final_dist_cm": None, "stab_final_yaw_deg": None, "heldout_err_cm": None, "wall_s": None}


def run_summary(report: DemoReport | dict | None) -> dict[str, Any]:
    """The numbers of one demo report (or its ``report.json`` dict) the bench aggregates
    (None where absent); a report that is not a demo report fails as ``report_invalid``."""
    from dlfo.apps.demo import evaluate_checks, heldout_metres, scenario_of

    if report is None:
        return _no_summary("report_missing")
    try:
        report = as_report(report)
    except ValidationError:
        return _no_summary("report_invalid")
    ratios = []
    for kind in scenario_of(report)[0]:
        rows = (report.tracking or {}).get(kind) or {}
        if "learned" in rows and "nominal" in rows:
            ratios.append(rows["learned"].rmse_pos_m / max(rows["nominal"].rmse_pos_m, 1e-9))
    stab = (report.stabilization or {}).get("learned")
    runs = stab.runs if stab is not None else []
    learned_err, _ = heldout_metres(report.model.metrics if report.model else {})
    if report.failed_checks is not None and report.passed is not None:
        failed, passed = list(report.failed_checks), bool(report.passed)
    else:  # a report written before the checks were recorded
        checked = evaluate_checks(report)
        failed, passed = checked.failed_checks, checked.passed
    return {
        "passed": passed, "failed_checks": failed, "learned_over_nominal": _max(ratios),
        "stab_final_dist_cm": _max([100 * r.final_dist_m for r in runs]),
        "stab_final_yaw_deg": _max([abs(r.final_yaw_deg) for r in runs]),
        "heldout_err_cm": None if learned_err is None else 100 * learned_err,
        "wall_s": report.wall_s.total,
    }


def timing_summary(reports: list[DemoReport | dict | None]) -> dict[str, float]:
    """Where the runs' time went, as flat keys averaged over the runs that report it:
    ``time_<stretch>_s`` (wall), ``cpu_<stretch>_<process>_s`` and ``sim_<stretch>_<stage>_s``
    (see :class:`dlfo.apps.report.TimingSegment`)."""
    sums: dict[str, list[float]] = {}
    for report in reports:
        try:
            segments = as_report(report).timing if report is not None else None
        except ValidationError:
            segments = None
        for seg in segments or []:
            sums.setdefault(f"time_{seg.name}_s", []).append(seg.wall_s)
            for name, v in seg.cpu_s.items():
                sums.setdefault(f"cpu_{seg.name}_{name}_s", []).append(v)
            for name, v in seg.sim_s.items():
                sums.setdefault(f"sim_{seg.name}_{name}_s", []).append(v)
    return {k: round(sum(v) / len(v), 3) for k, v in sums.items()}


def timing_table(report: DemoReport | dict | None) -> str:
    """One run's stretches as text: wall time, then the processes by CPU time."""
    try:
        segments = as_report(report).timing if report is not None else None
    except ValidationError:
        segments = None
    lines = []
    for seg in segments or []:
        cpu = ", ".join(f"{k} {v:.1f}" for k, v in sorted(seg.cpu_s.items(), key=lambda kv: -kv[1]) if v >= 0.05)
        sim = ", ".join(f"{k} {v:.1f}" for k, v in seg.sim_s.items() if v >= 0.05)
        lines.append(f"  {seg.name:26s} {seg.wall_s:6.1f} s  cpu [s]: {cpu}" + (f"  | sim [s]: {sim}" if sim else ""))
    return "\n".join(lines)


def aggregate(runs: list[dict[str, Any]], load: int) -> dict[str, Any]:
    """One flat dict over runs; each run ``{"seed", "report" (DemoReport, dict or None), "exit_code",
    "wall_s"}``. A missing report, or a non-zero exit code, fails the run."""
    summaries = []
    failed_parts = []
    for run in runs:
        s = run_summary(run.get("report"))
        code = run.get("exit_code")
        failed = list(s["failed_checks"])
        if code not in (0, None) and not failed:
            failed.append(f"exit_code_{code}")
        s["passed"] = bool(s["passed"] and not failed)
        if run.get("wall_s") is not None:
            s["wall_s"] = run["wall_s"]
        summaries.append(s)
        if not s["passed"]:
            failed_parts.append(f"{run['seed']}:{','.join(failed)}")
    return {
        "runs": len(runs),
        "runs_passed": sum(1 for s in summaries if s["passed"]),
        "learned_over_nominal_max": _max([s["learned_over_nominal"] for s in summaries]),
        "stab_final_dist_cm_max": _max([s["stab_final_dist_cm"] for s in summaries]),
        "stab_final_yaw_deg_max": _max([s["stab_final_yaw_deg"] for s in summaries]),
        "heldout_err_cm_max": _max([s["heldout_err_cm"] for s in summaries]),
        "demo_wall_s_max": _max([s["wall_s"] for s in summaries]),
        "load": int(load),
        "failed_runs": ";".join(failed_parts),
        **timing_summary([run.get("report") for run in runs]),
    }


def _fmt(value: float | None, spec: str) -> str:
    return "-" if value is None else format(value, spec)


def run_line(seed: int, run: dict[str, Any]) -> str:
    """One human-readable line per run."""
    s = run_summary(run.get("report"))
    ok = s["passed"] and run.get("exit_code") == 0
    failed = ",".join(s["failed_checks"]) or (f"exit code {run.get('exit_code')}" if not ok else "")
    return (f"demo seed {seed}: {'PASS' if ok else 'FAIL'} exit {run.get('exit_code')}, "
            f"{_fmt(run.get('wall_s'), '.0f')} s, learned/nominal {_fmt(s['learned_over_nominal'], '.3f')}, "
            f"stabilisation {_fmt(s['stab_final_dist_cm'], '.2f')} cm {_fmt(s['stab_final_yaw_deg'], '.2f')} deg, "
            f"held-out {_fmt(s['heldout_err_cm'], '.2f')} cm" + (f", failed: {failed}" if failed else ""))


def _demo(cmd: list[str], log_path: Path, timeout_s: float) -> int:
    with open(log_path, "w") as log:
        # Its own session: Ctrl-C reaches the bench, which stops the demo with one SIGINT
        # (a second one would make the demo exit without stopping its services).
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True)
        try:
            return proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            return _stop(proc)
        except BaseException:
            _stop(proc)
            raise


def _stop(proc: subprocess.Popen) -> int:
    """SIGINT (the demo stops its services and writes its report), then SIGKILL."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
    return proc.returncode


def run_bench(runs: int = 3, load: int = 0, keep: bool = False, overrides: list[str] | None = None,
              config: str | None = None, output_dir: str | None = None,
              timeout_s: float = RUN_TIMEOUT_S) -> dict[str, Any]:
    """Run ``dlfo demo`` ``runs`` times (seed i, ``demo.run_name=seed-i``) beside ``load``
    busy loops; see the module docstring."""
    results, bench_dir = run_demos("demo", runs, load, keep, overrides, config, output_dir, timeout_s)
    out = aggregate(results, load)
    out["output_dir"] = str(bench_dir)
    return out


def run_demos(name: str, runs: int, load: int, keep: bool, overrides: list[str] | None, config: str | None,
              output_dir: str | None, timeout_s: float, demo_args: tuple[str, ...] = ()
              ) -> tuple[list[dict[str, Any]], Path]:
    """The runs of ``dlfo bench <name>``: ``dlfo demo <demo_args>`` ``runs`` times (seed i)
    beside ``load`` busy loops; each run's ``{seed, report, exit_code, wall_s}`` and the
    bench's directory."""
    from dlfo.config import load_config

    overrides = list(overrides or [])
    cfg = load_config(config, overrides)  # a bad override fails here, not N times
    stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    bench_dir = Path(output_dir) if output_dir else Path(cfg.demo.output_dir) / f"bench-{name}-{stamp}"
    bench_dir.mkdir(parents=True, exist_ok=True)
    print(f"bench {name}: {runs} runs, load {load}, output {bench_dir}", flush=True)
    results: list[dict[str, Any]] = []
    with _sigterm_unwinds(), busy_load(load):
        for seed in range(int(runs)):
            run_dir = bench_dir / f"seed-{seed}"
            run_dir.mkdir(parents=True, exist_ok=True)
            cmd = [sys.executable, "-m", "dlfo.apps.cli", "demo", *demo_args]
            if config:
                cmd += ["--config", str(config)]
            for item in [*overrides, f"demo.output_dir={bench_dir}", f"demo.run_name=seed-{seed}", f"seed={seed}"]:
                cmd += ["--set", item]
            t0 = time.monotonic()
            code = _demo(cmd, run_dir / "demo.log", timeout_s)
            wall = time.monotonic() - t0
            report_path = run_dir / "report.json"
            try:  # read as a DemoReport by run_summary
                report = json.loads(report_path.read_text())
            except (OSError, ValueError):
                report = None
            if not keep:
                (run_dir / "run.mcap").unlink(missing_ok=True)
            run = {"seed": seed, "report": report, "exit_code": code, "wall_s": wall}
            results.append(run)
            print(run_line(seed, run), flush=True)
            table = timing_table(report)
            if table:
                print(table, flush=True)
    return results, bench_dir
