"""One store object into one local file, bounded and verified in a single pass.

The manifest says how big each object is; the store may disagree (a replaced object, an endless
one, a server that lies about lengths). :func:`fetch_object` therefore reads at most the declared
size plus one byte (in :data:`LOCAL_CHUNK` / :data:`REMOTE_CHUNK` reads, each a plain read or one
ranged GET, no read-ahead), hashes while it writes, and refuses the object as soon as it is longer,
or at its end when it is shorter or its sha256 differs. Nothing beyond the limit is ever read or
written, and a refused file is deleted (the caller writes into a temporary name).

:func:`check_free_space` compares what is still to be downloaded with the free space of the
download folder's disk before the first byte is copied.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

from mmds.errors import MmdsRuntimeError
from mmds.fsio import free_bytes, human_bytes

LOCAL_CHUNK = 4 << 20  # bytes per read from a folder store (4 MiB)
REMOTE_CHUNK = 8 << 20  # bytes per ranged GET from an object store (8 MiB)


class ObjectMismatch(Exception):
    """The object differs from its manifest entry; ``str()`` says how (caller adds names and the fix)."""


def fetch_object(fs, rpath: str, dest: Path, size: int, sha256: str, local: bool) -> None:
    """Copy the object ``rpath`` of ``fs`` to the new file ``dest``, fsynced, reading at most
    ``size + 1`` bytes; raise :class:`ObjectMismatch` (``dest`` then holds at most ``size`` bytes,
    for the caller to delete) when it is longer or shorter than ``size`` bytes or its sha256
    is not ``sha256``."""
    chunk = LOCAL_CHUNK if local else REMOTE_CHUNK
    kw = {} if local else {"cache_type": "none"}  # each read one ranged GET: no read-ahead past the limit
    h = hashlib.sha256()
    buf = memoryview(bytearray(chunk))
    got = 0
    with fs.open(rpath, "rb", block_size=chunk, **kw) as src, open(dest, "xb") as out:
        while got <= size:
            n = src.readinto(buf[:min(chunk, size + 1 - got)])
            if not n:
                break
            got += n
            if got > size:
                raise ObjectMismatch(f"is larger than the {size} bytes the manifest lists")
            h.update(buf[:n])
            _local(out.write, buf[:n], dest)
        _local(out.flush, None, dest)
        _local(os.fsync, out.fileno(), dest)
    if got < size:
        raise ObjectMismatch(f"is {got} bytes, the manifest lists {size}")
    digest = h.hexdigest()
    if digest != sha256:
        raise ObjectMismatch(f"has sha256 {digest[:12]}…, the manifest lists {sha256[:12]}…")


def _local(call, arg, dest: Path) -> None:
    """``call(arg)`` (or ``call()``) on the local file: its OSError carries ``dest``'s name, so it is
    told apart from the store's errors (a read error of the store has no local file name)."""
    try:
        call() if arg is None else call(arg)
    except OSError as exc:
        if exc.filename is not None:
            raise
        raise OSError(exc.errno, exc.strerror, str(dest)) from exc


def check_free_space(folder: Path, need: int, dst: Path) -> None:
    """Raise when ``need`` bytes do not fit on the disk of ``folder`` (its nearest existing parent)."""
    free = free_bytes(folder)
    if need > free:
        raise MmdsRuntimeError(f"cannot pull into {dst}: the dataset needs {human_bytes(need)} more and its disk has "
                               f"{human_bytes(free)} free: free some space or pull into a folder on a larger disk")
