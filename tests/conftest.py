"""Shared fixtures: a real Zenoh router process on a free loopback port, and helpers to
run ``dlfo`` commands as separate processes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from dlfo.runtime.netutil import free_port, wait_endpoint, wait_until  # noqa: F401 - re-exported for tests

REPO = Path(__file__).resolve().parents[1]


def wait_port(port: int, timeout_s: float = 10.0) -> None:
    if not wait_endpoint(f"tcp/127.0.0.1:{port}", timeout_s):
        raise TimeoutError(f"nothing listens on 127.0.0.1:{port}")


def dlfo_argv(*args: str) -> list[str]:
    return [sys.executable, "-m", "dlfo.apps.cli", *args]


def stop_process(proc: subprocess.Popen, timeout_s: float = 5.0) -> None:
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)


@pytest.fixture
def router():
    """A `dlfo router` process; yields its endpoint."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    proc = subprocess.Popen(
        dlfo_argv("router", "--listen", endpoint),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        wait_port(port)
        yield endpoint
    finally:
        stop_process(proc)


@pytest.fixture
def bus_sets(router):
    """`--set` overrides that put a process on the test router, with a unique robot id."""
    robot = "t" + uuid.uuid4().hex[:8]
    return [f"bus.connect=[{router}]", f"bus.robot_id={robot}", "bus.status_period_s=0.2"]


@pytest.fixture
def bus_cfg(bus_sets):
    from dlfo.config import load_config

    return load_config(None, bus_sets)


def set_args(sets: list[str]) -> list[str]:
    out: list[str] = []
    for s in sets:
        out += ["--set", s]
    return out


def wait_for(predicate, timeout_s: float = 10.0, period_s: float = 0.05, what: str = "condition"):
    return wait_until(predicate, timeout_s, what, period_s)
