"""The soak's memory figures: shared memory told apart, growth from the steady state on."""

from __future__ import annotations

import mmap
import os

from dlfo.apps.bench_faults import _growth, _rss_mb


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
