"""The lock that lets ``exclusive`` tests run alone while the others run in parallel."""

from __future__ import annotations

import threading
import time
import uuid

from tests.conftest import _run_lock


def _hold(run_id: str, exclusive: bool, seconds: float, log: list, name: str, started: threading.Event | None = None):
    with _run_lock(run_id, exclusive):
        log.append((name, "in", time.monotonic()))
        if started is not None:
            started.set()
        time.sleep(seconds)
        log.append((name, "out", time.monotonic()))


def _interval(log: list, name: str) -> tuple[float, float]:
    return next(t for n, e, t in log if n == name and e == "in"), next(t for n, e, t in log if n == name and e == "out")


def test_shared_holders_overlap_and_an_exclusive_one_waits_for_them_and_goes_first(tmp_path, monkeypatch):
    monkeypatch.setenv("TMPDIR", str(tmp_path))
    run_id, log = uuid.uuid4().hex, []
    first = threading.Event()
    shared = [threading.Thread(target=_hold, args=(run_id, False, 0.4, log, f"s{i}", first if i == 0 else None))
              for i in range(2)]
    for t in shared:
        t.start()
    first.wait(5)
    time.sleep(0.05)
    excl = threading.Thread(target=_hold, args=(run_id, True, 0.3, log, "x"))
    excl.start()
    time.sleep(0.1)  # the exclusive one is waiting now; a shared one that comes later queues behind it
    late = threading.Thread(target=_hold, args=(run_id, False, 0.1, log, "late"))
    late.start()
    for t in [*shared, excl, late]:
        t.join(10)
    s0, s1, x, lt = (_interval(log, n) for n in ("s0", "s1", "x", "late"))
    assert s1[0] < s0[1]  # the shared holders ran together
    assert x[0] >= max(s0[1], s1[1])  # the exclusive one waited for both
    assert lt[0] >= x[1]  # and went before the shared one that came after it
