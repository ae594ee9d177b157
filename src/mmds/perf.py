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
