"""Process-wide performance settings for training on CPU.

glibc serves allocations above ``M_MMAP_THRESHOLD`` (128 KiB, growing dynamically up to 32 MiB)
with fresh ``mmap`` pages and returns freed heap above ``M_TRIM_THRESHOLD`` to the system. A
conv encoder's activations (tens of MiB per batch) are allocated and freed every update, so each
update page-faults them in again. :func:`tune_malloc` keeps them: the mmap threshold at its 32 MiB
maximum and no trimming below 1 GiB (measured on the dev VM: conv4 forward + backward at batch
128, 84x84, about 1.5x faster). No-op where glibc's ``mallopt`` is missing or ``MMDS_MALLOC=default``.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
from pathlib import Path

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_done = False


def tune_malloc() -> bool:
    """Apply the settings once per process; True if glibc accepted them."""
    global _done
    if _done or os.environ.get("MMDS_MALLOC") == "default":
        return _done
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        ok = bool(libc.mallopt(_M_MMAP_THRESHOLD, 32 * 1024 * 1024)) and bool(libc.mallopt(_M_TRIM_THRESHOLD, 1 << 30))
    except (OSError, AttributeError):
        return False
    _done = ok
    return ok


def available_cpus() -> int:
    """CPUs this process may run on (its affinity mask, which containers and ``taskset`` narrow)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def available_memory() -> int | None:
    """Bytes of memory free for new work: ``MemAvailable`` of /proc/meminfo, lowered to the cgroup's
    ``memory.max`` headroom where one is set; None where neither can be read."""
    avail = None
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError, IndexError):
        pass
    try:
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        used = int(Path("/sys/fs/cgroup/memory.current").read_text().strip())
        if limit != "max":
            room = max(0, int(limit) - used)
            avail = room if avail is None else min(avail, room)
    except (OSError, ValueError):
        pass
    return avail


def worker_cap(asked: int, per_worker_bytes: int, option: str) -> tuple[int, str | None]:
    """``asked`` worker processes lowered to the CPUs available and to the memory free for
    ``per_worker_bytes`` each (never below 1); returns the count and a one-line note when lowered."""
    cpus, mem = available_cpus(), available_memory()
    by_mem = asked if mem is None else max(1, mem // max(1, per_worker_bytes))
    n = max(1, min(asked, cpus, by_mem))
    if n == asked:
        return n, None
    why = (f"{cpus} CPUs available" if n == cpus else
           f"{mem / 2**30:.1f} GiB of memory free for about {per_worker_bytes / 2**30:.1f} GiB per worker")
    return n, f"{option} {asked} lowered to {n} ({why})"
