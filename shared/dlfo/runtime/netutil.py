"""Small helpers: a free loopback port, waiting for an endpoint to listen, and waiting for
a condition."""

from __future__ import annotations

import socket
import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nobody listens on right now (the OS picks it)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def endpoint_address(endpoint: str) -> tuple[str, int]:
    """``"tcp/127.0.0.1:7447"`` (or ``tls/...``, ``[::1]`` hosts) -> ``("127.0.0.1", 7447)``."""
    host, _, port = endpoint.split("/", 1)[-1].split("#", 1)[0].rpartition(":")
    return host.strip("[]"), int(port)


def wait_endpoint(endpoint: str, timeout_s: float = 10.0, period_s: float = 0.05) -> bool:
    """Poll until something accepts TCP connections at ``endpoint``; False on time-out."""
    host, port = endpoint_address(endpoint)
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with socket.create_connection((host, port), timeout=0.2):
                return True
        except OSError:
            if time.monotonic() >= deadline:
                return False
            time.sleep(period_s)


def wait_until(predicate: Callable[[], T], timeout_s: float, what: str, period_s: float = 0.05,
               error: type[Exception] = TimeoutError) -> T:
    """Poll ``predicate`` every ``period_s`` until it returns something true, and return
    that; ``error`` naming ``what`` after ``timeout_s`` seconds."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(period_s)
    raise error(f"timed out after {timeout_s:g} s waiting for {what}")
