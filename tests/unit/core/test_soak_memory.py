"""The soak's memory figures: shared memory told apart, growth from the steady state on, the
learner's worker counted at rest; the resident-size readings they rest on."""

from __future__ import annotations

import mmap
import os

import numpy as np

from dlfo.apps.bench_faults import _growth, _rss_mb, _worker_at_rest
from dlfo.runtime.procmem import reset_peak, status_mb
from dlfo_services.learner.worker import round_memory


def test_shared_pages_count_in_the_resident_memory_and_in_its_shared_part():
    total0, shared0 = _rss_mb(os.getpid())[os.getpid()]
    size = 8 << 20
    buf = mmap.mmap(-1, size, flags=mmap.MAP_SHARED)  # shared anonymous memory, as a shm pool's pages
    try:
        for off in range(0, size, mmap.PAGESIZE):  # touch every page
            buf[off] = 1
        total1, shared1 = _rss_mb(os.getpid())[os.getpid()]
    finally:
        buf.close()
    assert shared1 - shared0 >= 7.5
    assert total1 - total0 >= 7.5
    assert total1 >= shared1


def test_growth_counts_from_the_first_sample_of_the_steady_state_to_the_median_of_the_last_three():
    series = [(0.0, 100.0), (5.0, 110.0), (10.0, 111.0), (15.0, 140.0), (20.0, 112.0)]
    assert _growth(series, 4.0) == 2.0  # 110 -> median(111, 140, 112)
    assert _growth(series, 30.0) == 12.0  # nothing after: the whole series, 100 -> 112
    assert _growth([(0.0, 1.0)], 0.0) is None


def _touch(mb: int) -> np.ndarray:
    return np.ones(mb << 20, np.uint8)  # every page written


def test_the_peak_resets_to_the_current_resident_size():
    a = _touch(64)
    del a  # a large array is unmapped at once: the resident size drops, its peak does not
    before = status_mb()
    assert before["VmHWM"] - before["VmRSS"] >= 60.0
    assert reset_peak()
    after = status_mb()
    assert after["VmHWM"] - after["VmRSS"] < 8.0
    assert after["VmRSS"] > 0.0


def test_the_worker_reports_its_memory_at_rest_and_its_round_peak():
    reset_peak()
    a = _touch(48)
    del a
    mem = round_memory()
    assert mem["pid"] == os.getpid()
    assert mem["peak_mb"] - mem["rss_mb"] >= 44.0  # the round's peak, well above what is left
    now = status_mb()
    assert now["VmHWM"] - now["VmRSS"] < 8.0  # the next round starts a new peak


def test_the_soak_counts_the_learner_worker_at_rest():
    tree = {10: (250.0, 16.0), 11: (410.0, 0.0), 12: (12.0, 0.0)}  # service, worker mid-round, tracker
    info = {"worker_pid": 11, "worker_rss_mb": 380.5, "worker_round_peak_mb": 412.0}
    assert _worker_at_rest(tree, info)
    assert tree == {10: (250.0, 16.0), 11: (380.5, 0.0), 12: (12.0, 0.0)}
    gone = {10: (250.0, 16.0), 13: (300.0, 0.0)}  # the worker was replaced: the sample stays
    assert not _worker_at_rest(gone, info)
    assert gone == {10: (250.0, 16.0), 13: (300.0, 0.0)}
    assert not _worker_at_rest(dict(tree), {"rounds": 0})  # before the first round
