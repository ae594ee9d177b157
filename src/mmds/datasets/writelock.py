"""One dataset folder, one writer: the per-dataset lock of ``collect``, ``import`` and
``validate --repair``, and the per-cache lock of cache builds.

The writer lock is a ``filelock`` lock file beside the folder, ``PARENT/.NAME.mmds-lock`` (beside,
not inside: a new dataset does not exist yet, and a failed import removes its folder), with the
holder (pid, host, command, start time) in ``PARENT/.NAME.mmds-lock.json`` for the message a second
writer gets. The OS releases the lock when its process dies, so a crash never leaves a dataset
locked; a stale holder file is only text.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import filelock

from mmds.errors import MmdsRuntimeError


def lock_path(root: str | Path) -> Path:
    root = Path(os.path.realpath(root))  # one lock however the folder is named (symlinks, .., relative)
    return root.with_name(f".{root.name}.mmds-lock")


def _holder_text(info: Path) -> str:
    try:
        h = json.loads(info.read_text())
        return (f"pid {int(h['pid'])} on {str(h['host'])[:64]} ({str(h['command'])[:60]}, since "
                f"{str(h['since'])[:20]})")
    except (OSError, ValueError, KeyError, TypeError):
        return "another process"


@contextlib.contextmanager
def dataset_writer(root: str | Path, command: str) -> Iterator[None]:
    """Hold ``root``'s writer lock for the block, or raise (exit 1) naming the holder."""
    path = lock_path(root)
    info = path.with_name(path.name + ".json")
    lock = filelock.FileLock(str(path), timeout=0)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        lock.acquire()
    except PermissionError:
        raise MmdsRuntimeError(f"cannot write to {path.parent}: permission denied: choose a folder you can write to "
                               "(or fix its permissions)") from None
    except filelock.Timeout:
        raise MmdsRuntimeError(f"{root} is being written by {_holder_text(info)}: wait for it to finish (or stop "
                               "it); one dataset folder takes one writer at a time") from None
    try:
        tmp = info.with_name(f"{info.name}.{os.getpid()}.tmp")
        with open(tmp, "w") as fh:  # every rename of ours follows an fsync
            fh.write(json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "command": command,
                                 "argv": sys.argv[:8], "since": time.strftime("%Y-%m-%dT%H:%M:%S")}))
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, info)
        yield
    finally:
        with contextlib.suppress(OSError):
            info.unlink()
        lock.release()


@contextlib.contextmanager
def shared_build(path: str | Path, timeout_s: float = 3600.0) -> Iterator[None]:
    """Serialise builders of one derived artefact (a decoded cache): the second waits for the
    first, then finds its result. ``path`` is the lock file."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    lock = filelock.FileLock(str(path), timeout=timeout_s)
    try:
        lock.acquire()
    except filelock.Timeout:
        raise MmdsRuntimeError(f"waited {timeout_s:.0f} s for another process building {Path(path).parent}: "
                               "is it stuck? stop it and run again") from None
    try:
        yield
    finally:
        lock.release()
