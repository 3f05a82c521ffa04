"""The soak's memory figures: shared memory told apart, growth from the steady state on, the
learner's worker counted at rest; the resident-size readings they rest on."""

from __future__ import annotations

import mmap
import os
import subprocess
import sys

import pytest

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


def _touch_and_unmap(mb: int) -> None:
    """Map ``mb`` MiB of private anonymous memory, write every page, unmap it. Straight
    through mmap(2), so that what malloc keeps or reuses (the process may have tuned it, as
    the ROS 2 bridge does, or hold freed heap from earlier work) cannot hide the peak."""
    size = mb << 20
    buf = mmap.mmap(-1, size, flags=mmap.MAP_PRIVATE)
    try:
        for off in range(0, size, mmap.PAGESIZE):
            buf[off] = 1
    finally:
        buf.close()


def test_the_peak_resets_to_the_current_resident_size():
    _touch_and_unmap(64)  # the resident size drops again, its peak does not
    before = status_mb()
    assert before["VmHWM"] - before["VmRSS"] >= 60.0
    assert reset_peak()
    after = status_mb()
    assert after["VmHWM"] - after["VmRSS"] < 8.0
    assert after["VmRSS"] > 0.0


def test_the_worker_reports_its_memory_at_rest_and_its_round_peak():
    reset_peak()
    _touch_and_unmap(48)
    mem = round_memory()
    assert mem.pid == os.getpid() and mem.peak_mb is not None and mem.rss_mb is not None
    assert mem.peak_mb - mem.rss_mb >= 44.0  # the round's peak, well above what is left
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


_FAULTS_PER_BUFFER = """
import resource, sys
from dlfo.runtime import procmem
if sys.argv[1] == "keep":
    assert procmem.keep_heap(32.0)
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(50):
    buf = bytearray(400_000)  # a cloud-sized buffer, written, then freed
    buf[::4096] = b"x" * len(buf[::4096])
    del buf
print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 50)
"""


@pytest.mark.parametrize("keep", [False, True])
def test_keep_heap_reuses_a_freed_cloud_buffer_instead_of_faulting_in_new_pages(keep):
    """With glibc told to map anything over 64 KB (its tunable, as some allocation patterns
    make it do by itself), each 400 KB buffer faults in about 98 fresh pages; after
    ``keep_heap`` the same buffer is reused from the heap."""
    env = dict(os.environ, MALLOC_MMAP_THRESHOLD_="65536", PYTHONPATH=os.pathsep.join(sys.path))
    out = subprocess.run([sys.executable, "-c", _FAULTS_PER_BUFFER, "keep" if keep else "plain"], env=env,
                         capture_output=True, text=True, timeout=60, check=True).stdout
    faults = float(out.strip().splitlines()[-1])
    if keep:
        assert faults < 5, faults
    else:
        assert faults > 50, faults  # the control: the pattern that keep_heap removes
