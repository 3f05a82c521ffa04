"""Resident memory of Linux processes, read from ``/proc/<pid>/status``, and glibc malloc's
thresholds for a process that cycles large buffers (:func:`keep_heap`).

Sizes are in MiB (the file gives kB, i.e. KiB). ``VmRSS`` is the resident size now, ``VmHWM``
its peak since the process started or since :func:`reset_peak`, and ``RssShmem`` the part of
``VmRSS`` that is shared memory (for dlfo: the Zenoh shared-memory pools a process has
mapped or written to). See proc(5).
"""

from __future__ import annotations

#: The fields :func:`status_mb` reads.
FIELDS = ("VmRSS", "VmHWM", "RssShmem")
_KIB_PER_MIB = 1024.0


def status_mb(pid: int | str = "self") -> dict[str, float]:
    """``{field: MiB}`` of :data:`FIELDS` for process ``pid``; raises OSError when it is
    gone. A field the kernel does not report is left out."""
    out: dict[str, float] = {}
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            key, _, rest = line.partition(":")
            if key in FIELDS:
                out[key] = float(rest.split()[0]) / _KIB_PER_MIB
                if len(out) == len(FIELDS):
                    break
    return out


def reset_peak() -> bool:
    """Start this process's ``VmHWM`` again from its current resident size (Linux 4.0+:
    ``5`` written to ``/proc/self/clear_refs``). False where the kernel does not allow it."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


# glibc's mallopt(3) parameters
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3


def keep_heap(mb: float) -> bool:
    """Have glibc's malloc serve allocations below ``mb`` MiB from the heap and keep up to
    ``mb`` MiB of freed heap (``mallopt`` ``M_MMAP_THRESHOLD`` and ``M_TRIM_THRESHOLD``).

    A process that allocates and frees the same large buffers at a steady rate (a 360 KB
    cloud at 10 Hz) otherwise may get each one as fresh pages, mapped and faulted in every
    time: measured in the ROS 2 bridge, about 230 page faults per cloud in some runs and none
    in others. Fixed thresholds also end glibc's own adjustment of them. Returns False
    where there is no glibc (the call then changes nothing)."""
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    size = int(mb * (1 << 20))
    return bool(mallopt(_M_MMAP_THRESHOLD, size)) and bool(mallopt(_M_TRIM_THRESHOLD, size))
