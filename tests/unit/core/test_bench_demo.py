"""``dlfo bench demo``: aggregation of demo reports, the busy-loop load, the run loop."""

from __future__ import annotations

import copy
import json
import os
import signal
import time
from pathlib import Path

import pytest

from dlfo.apps import bench_demo
from dlfo.apps.bench_demo import aggregate, busy_load, run_bench, run_line
from dlfo.apps.cli import build_parser
from dlfo.apps.demo import evaluate_checks
from tests.unit.core.test_demo_checks import passing_report


def checked(report: dict) -> dict:
    report = copy.deepcopy(report)
    report.update(evaluate_checks(report).model_dump(mode="json"))
    report["wall_s"] = {"total": 200.0}
    return report


def test_aggregate_worst_over_runs() -> None:
    a = checked(passing_report())
    b = passing_report()
    b["tracking"]["lemniscate"]["learned"]["rmse_pos_m"] = 0.08  # 0.4 of nominal: fails
    b["stabilization"]["learned"]["runs"][1].update(final_dist_m=0.012, final_yaw_deg=-2.5)
    b["model"]["metrics"]["heldout_pos_err_m"] = 0.07  # fails
    b = checked(b)
    out = aggregate([{"seed": 0, "report": a, "exit_code": 0, "wall_s": 210.0},
                     {"seed": 1, "report": b, "exit_code": 1, "wall_s": 250.5},
                     {"seed": 2, "report": None, "exit_code": 1, "wall_s": 3.0}], load=2)
    assert out["runs"] == 3 and out["runs_passed"] == 1 and out["load"] == 2
    assert out["learned_over_nominal_max"] == pytest.approx(0.4)
    assert out["stab_final_dist_cm_max"] == pytest.approx(1.2)
    assert out["stab_final_yaw_deg_max"] == pytest.approx(2.5)
    assert out["heldout_err_cm_max"] == pytest.approx(7.0)
    assert out["demo_wall_s_max"] == pytest.approx(250.5)
    assert out["failed_runs"] == "1:lemniscate_learned_over_nominal,heldout_pos_err_m;2:report_missing"
    assert all(not isinstance(v, (dict, list)) for v in out.values())  # flat
    json.dumps(out, allow_nan=False)


def test_aggregate_all_pass_and_exit_code() -> None:
    r = checked(passing_report())
    out = aggregate([{"seed": 0, "report": r, "exit_code": 0}, {"seed": 1, "report": r, "exit_code": 0}], load=0)
    assert out["runs_passed"] == 2 and out["failed_runs"] == ""
    assert out["demo_wall_s_max"] == 200.0  # from the reports when the bench measured none
    out = aggregate([{"seed": 0, "report": r, "exit_code": -9}], load=0)
    assert out["runs_passed"] == 0 and out["failed_runs"] == "0:exit_code_-9"


def test_aggregate_without_metres_and_unchecked_reports() -> None:
    r = passing_report()  # no checks recorded: the bench evaluates them
    r["model"]["metrics"] = {"heldout_obs_loss": 0.001}
    out = aggregate([{"seed": 4, "report": r, "exit_code": 1}], load=0)
    assert out["heldout_err_cm_max"] is None
    assert out["failed_runs"] == "4:heldout_pos_err_m"
    empty = aggregate([], load=0)
    assert empty["runs"] == 0 and empty["learned_over_nominal_max"] is None


def test_run_line() -> None:
    line = run_line(3, {"report": None, "exit_code": 1, "wall_s": 2.0})
    assert line.startswith("demo seed 3: FAIL") and "report_missing" in line
    assert "PASS" in run_line(0, {"report": checked(passing_report()), "exit_code": 0, "wall_s": 200.0})


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def test_busy_load_starts_and_kills() -> None:
    with busy_load(2) as procs:
        assert len(procs) == 2
        time.sleep(0.3)
        assert all(p.poll() is None for p in procs)
        pids = [p.pid for p in procs]
    assert all(p.poll() is not None for p in procs)
    assert not any(_alive(pid) for pid in pids)


def test_busy_load_cleans_up_on_error() -> None:
    with pytest.raises(KeyboardInterrupt):
        with busy_load(1) as procs:
            raise KeyboardInterrupt
    assert procs[0].poll() is not None
    with busy_load(0) as none:
        assert none == []


def test_run_bench_seeds_overrides_and_mcap(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[list[str]] = []

    def fake_demo(cmd: list[str], log_path: Path, timeout_s: float) -> int:
        calls.append(cmd)
        sets = [cmd[i + 1] for i, a in enumerate(cmd) if a == "--set"]
        seed = int(next(s for s in sets if s.startswith("seed=")).split("=")[1])
        run_dir = log_path.parent
        (run_dir / "run.mcap").write_bytes(b"x")
        if seed == 1:
            return 1  # crashed before writing a report
        (run_dir / "report.json").write_text(json.dumps(checked(passing_report())))
        return 0

    monkeypatch.setattr(bench_demo, "_demo", fake_demo)
    out = run_bench(runs=3, load=1, overrides=["collect.steps=40"], output_dir=str(tmp_path))
    assert out["runs"] == 3 and out["runs_passed"] == 2 and out["load"] == 1
    assert out["failed_runs"] == "1:report_missing"
    for seed, cmd in enumerate(calls):
        assert cmd[1:4] == ["-m", "dlfo.apps.cli", "demo"]
        sets = [cmd[i + 1] for i, a in enumerate(cmd) if a == "--set"]
        assert sets[0] == "collect.steps=40"
        assert f"seed={seed}" in sets and f"demo.run_name=seed-{seed}" in sets
        assert f"demo.output_dir={tmp_path}" in sets
        assert not (tmp_path / f"seed-{seed}" / "run.mcap").exists()
    run_bench(runs=1, keep=True, output_dir=str(tmp_path / "kept"))
    assert (tmp_path / "kept" / "seed-0" / "run.mcap").exists()


def test_run_bench_stops_the_load_on_interrupt(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    started: list = []
    real = bench_demo.busy_load

    def spy(k: int):  # type: ignore[no-untyped-def]
        cm = real(k)
        procs = cm.__enter__()
        started.extend(procs)

        class _Wrap:
            def __enter__(self):  # type: ignore[no-untyped-def]
                return procs

            def __exit__(self, *exc):  # type: ignore[no-untyped-def]
                return cm.__exit__(*exc)

        return _Wrap()

    def interrupted(cmd: list[str], log_path: Path, timeout_s: float) -> int:
        os.kill(os.getpid(), signal.SIGTERM)  # becomes KeyboardInterrupt inside the bench
        time.sleep(1.0)
        return 0

    before = signal.getsignal(signal.SIGTERM)
    monkeypatch.setattr(bench_demo, "busy_load", spy)
    monkeypatch.setattr(bench_demo, "_demo", interrupted)
    with pytest.raises(KeyboardInterrupt):
        run_bench(runs=2, load=2, output_dir=str(tmp_path))
    assert len(started) == 2 and all(p.poll() is not None for p in started)
    assert signal.getsignal(signal.SIGTERM) == before


def test_busy_loop_ends_when_its_parent_dies() -> None:
    import subprocess
    import sys

    code = ("import os, subprocess, sys; from dlfo.apps.bench_demo import BUSY_LOOP; "
            "p = subprocess.Popen([sys.executable, '-c', BUSY_LOOP, str(os.getpid())], stdout=subprocess.DEVNULL); "
            "print(p.pid, flush=True)")
    pid = int(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30).stdout)
    deadline = time.monotonic() + 5.0
    while _alive(pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(pid)


def test_cli_parses_demo_bench() -> None:
    args = build_parser().parse_args(["bench", "demo", "--runs", "4", "--load", "2", "--keep", "--json",
                                      "--set", "collect.steps=40"])
    assert (args.name, args.runs, args.load, args.keep, args.json, args.overrides) == \
        ("demo", 4, 2, True, True, ["collect.steps=40"])


def test_a_report_that_is_not_a_demo_report_fails() -> None:
    bad = checked(passing_report())
    bad["tracking"]["circle"]["learned"] = {"rmse": 0.01}  # no rmse_pos_m, path, ...
    out = aggregate([{"seed": 0, "report": bad, "exit_code": 0}], load=0)
    assert out["runs_passed"] == 0 and out["failed_runs"] == "0:report_invalid"


def test_timing_is_averaged_per_stretch_and_printed() -> None:
    a, b = checked(passing_report()), checked(passing_report())
    a["timing"] = [{"name": "collect", "wall_s": 20.0, "cpu_s": {"registration": 8.0, "sim_robot": 4.0},
                    "sim_s": {"lidar": 3.0, "physics": 1.0}},
                   {"name": "evaluate_learned", "wall_s": 10.0, "cpu_s": {"controller": 2.0}, "sim_s": {}}]
    b["timing"] = [{"name": "collect", "wall_s": 30.0, "cpu_s": {"registration": 12.0}, "sim_s": {"lidar": 5.0}}]
    out = aggregate([{"seed": 0, "report": a, "exit_code": 0}, {"seed": 1, "report": b, "exit_code": 0},
                     {"seed": 2, "report": None, "exit_code": 1}], load=0)
    assert out["time_collect_s"] == 25.0 and out["cpu_collect_registration_s"] == 10.0
    assert out["cpu_collect_sim_robot_s"] == 4.0  # averaged over the runs that report it
    assert out["sim_collect_lidar_s"] == 4.0 and out["time_evaluate_learned_s"] == 10.0
    assert all(isinstance(v, (int, float, str)) for v in out.values())  # still one flat object
    table = bench_demo.timing_table(a)
    assert "collect" in table and "registration 8.0" in table and "lidar 3.0" in table
    assert table.index("registration 8.0") < table.index("sim_robot 4.0")  # the biggest first
