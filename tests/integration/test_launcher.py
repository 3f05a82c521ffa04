"""The launcher restarts crashed services and leaves nothing behind on SIGTERM."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest
import yaml

from tests.conftest import REPO, dlfo_argv, free_port, wait_for

pytestmark = [pytest.mark.integration, pytest.mark.timeout(90)]
CRASHY = str(REPO / "tests" / "fixtures" / "crashy.py")


def _pids(path: Path) -> list[int]:
    return [int(x) for x in path.read_text().split()] if path.exists() else []


def _profile(tmp_path: Path, services: list[dict], router: bool = False) -> Path:
    prof = {"services": services}
    if router:
        prof["router"] = {"listen": [f"tcp/127.0.0.1:{free_port()}"]}
    path = tmp_path / "profile.yaml"
    path.write_text(yaml.safe_dump(prof))
    return path


def _launch(profile: Path, *sets: str) -> subprocess.Popen:
    args = dlfo_argv("launch", str(profile))
    for s in sets:
        args += ["--set", s]
    return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)


def test_crashed_service_is_restarted_with_backoff(tmp_path):
    pidfile = tmp_path / "pids"
    profile = _profile(tmp_path, [{"name": "crashy", "command": [sys.executable, CRASHY, str(pidfile)],
                                   "restart": "on-failure", "max_restarts": 2, "backoff_s": 0.2}])
    proc = _launch(profile)
    try:
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    # one start plus exactly two restarts, then the launcher gives up and exits
    assert len(_pids(pidfile)) == 3, out
    assert "[crashy]" in out or "restarted crashy" in out
    assert "gave up after 2 restarts" in out
    # what each crashed run left in its process group was killed with it
    time.sleep(0.3)
    grandchildren = _pids(Path(str(pidfile) + ".grandchildren"))
    assert len(grandchildren) == 3
    assert not [p for p in grandchildren if psutil.pid_exists(p) and psutil.Process(p).status() != psutil.STATUS_ZOMBIE]


@pytest.mark.exclusive  # a bound on the wall time
def test_sigterm_stops_everything_within_5_s(tmp_path):
    pidfile = tmp_path / "pids"
    services = [
        {"name": f"svc{i}", "command": [sys.executable, CRASHY, str(pidfile), "--forever"], "restart": "always"}
        for i in range(2)
    ]
    services.append({"name": "recorder", "service": "recorder", "set": [f"recorder.output={tmp_path / 'r.mcap'}"]})
    profile = _profile(tmp_path, services, router=True)
    port = yaml.safe_load(profile.read_text())["router"]["listen"][0].rsplit(":", 1)[1]
    proc = _launch(profile, f"bus.connect=[tcp/127.0.0.1:{port}]")
    try:
        wait_for(lambda: len(_pids(pidfile)) == 2 and len(_pids(Path(str(pidfile) + ".grandchildren"))) == 2, 30,
                 what="services up")
        launcher = psutil.Process(proc.pid)
        wait_for(lambda: len(launcher.children(recursive=True)) >= 6, 30, what="router and recorder up")
        # a recorder stopped while it still imports has recorded nothing and leaves no file; wait until it records
        wait_for(lambda: (tmp_path / "r.mcap").exists(), 60, what="recorder writing")
        everything = [p.pid for p in launcher.children(recursive=True)]
        time.sleep(1.0)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=10)
        elapsed = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert elapsed < 5.0
    time.sleep(0.3)
    left = [pid for pid in everything
            if psutil.pid_exists(pid) and psutil.Process(pid).status() != psutil.STATUS_ZOMBIE]
    assert left == [], f"processes left behind: {left}"
    assert (tmp_path / "r.mcap").stat().st_size > 0


def test_profile_errors_are_clear(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"services": [{"name": "x"}]}))
    out = subprocess.run(dlfo_argv("launch", str(bad)), capture_output=True, text=True, timeout=30)
    assert out.returncode == 2 and "exactly one of 'service' or 'command'" in out.stderr


def test_launcher_says_when_every_service_is_ready(tmp_path):
    services = [{"name": "recorder", "service": "recorder", "set": [f"recorder.output={tmp_path / 'r.mcap'}"]},
                {"name": "sim", "service": "sim_robot"}]
    profile = _profile(tmp_path, services, router=True)
    port = yaml.safe_load(profile.read_text())["router"]["listen"][0].rsplit(":", 1)[1]
    proc = _launch(profile, f"bus.connect=[tcp/127.0.0.1:{port}]")
    lines: list[str] = []
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if "services ready" in line:
                break
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=10)
    ready = [ln for ln in lines if "services ready" in ln]
    assert ready and "recorder" in ready[0] and "sim_robot" in ready[0], "".join(lines[-20:])
    # each service said so itself, after its subscriptions
    assert any("recorder ready" in ln for ln in lines) and any("sim_robot ready" in ln for ln in lines)
