"""Shared fixtures: a real Zenoh router process on a free loopback port, and helpers to
run ``dlfo`` commands as separate processes.

Tests run in parallel (``pytest -n N --dist loadgroup``, pytest-xdist; ``make test`` does).
Each test has its own router port and robot id; the tests of a module that share one
launched system (:func:`module_bus_sets`) are one ``xdist_group``, run by one worker. A
test marked ``exclusive`` (wall-clock bounds and rates, recovery times) runs while no other
test runs: every test holds a shared lock on a file of the run, an exclusive one an
exclusive lock; a turnstile lets a waiting exclusive test in before tests that arrive after
it.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import signal
import subprocess
import sys
import uuid
from pathlib import Path

import pytest

from dlfo.runtime.netutil import free_port, wait_endpoint, wait_until  # noqa: F401 - re-exported for tests

REPO = Path(__file__).resolve().parents[1]

if os.environ.get("PYTEST_XDIST_WORKER"):
    # Tests in parallel on a small machine: one thread for each one's numerical libraries
    # (torch, OpenMP in open3d), inherited by the services it starts. Two tests with two
    # threads each on two cores make torch up to 20x slower, not 2x.
    for _var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(_var, "1")


@contextlib.contextmanager
def _run_lock(run_id: str, exclusive: bool):
    """Hold this run's test lock: shared, or ``exclusive`` (see the module docstring)."""
    base = Path(os.environ.get("TMPDIR", "/tmp")) / f"dlfo-tests-{run_id}"
    with open(f"{base}.turnstile", "a+") as gate, open(f"{base}.lock", "a+") as lock:
        fcntl.flock(gate, fcntl.LOCK_EX)
        try:
            fcntl.flock(lock, fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH)
        finally:
            fcntl.flock(gate, fcntl.LOCK_UN)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


@pytest.hookimpl(hookwrapper=True, tryfirst=True)
def pytest_runtest_protocol(item, nextitem):
    # outermost: the wait for the lock is not part of the test's time-out (pytest-timeout)
    run_id = getattr(item.config, "workerinput", {}).get("testrunuid")
    if run_id is None:  # not under pytest-xdist: one test at a time anyway
        yield
        return
    with _run_lock(run_id, item.get_closest_marker("exclusive") is not None):
        yield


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


@contextlib.contextmanager
def router_process():
    """A `dlfo router` process on a free loopback port; yields its endpoint. A port taken
    between the choice and the router's bind (by a test running beside this one) gets
    another try."""
    for attempt in range(3):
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
            if proc.poll() is not None:  # it did not bind: someone else listens there
                raise OSError(f"the router on port {port} exited with {proc.returncode}")
        except (OSError, TimeoutError):
            stop_process(proc)
            if attempt == 2:
                raise
            continue
        try:
            yield endpoint
        finally:
            stop_process(proc)
        return


def robot_sets(endpoint: str) -> list[str]:
    """`--set` overrides that put a process on the router at ``endpoint``, with a unique robot id."""
    robot = "t" + uuid.uuid4().hex[:8]
    return [f"bus.connect=[{endpoint}]", f"bus.robot_id={robot}", "bus.status_period_s=0.2"]


@pytest.fixture
def router():
    """A `dlfo router` process (:func:`router_process`); yields its endpoint."""
    with router_process() as endpoint:
        yield endpoint


@pytest.fixture
def bus_sets(router):
    """`--set` overrides that put a process on the test router, with a unique robot id."""
    return robot_sets(router)


@pytest.fixture(scope="module")
def module_bus_sets():
    """:func:`bus_sets` shared by the tests of one module: for a system launched once that
    several tests only drive and observe."""
    with router_process() as endpoint:
        yield robot_sets(endpoint)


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
