"""Durable file writes and folder walks, at the bottom of the package (imports nothing of mmds).

Every file that mmds reads back (configs, summaries, manifests, checkpoints, journals) is written
through :func:`write_bytes_atomic`: whole or not at all, even after kill -9 or a power cut.
"""

from __future__ import annotations

import json
import os
from pathlib import Path


def fsync_dir(path: Path) -> None:
    """fsync a folder so that a rename in it is durable (best effort: some file systems refuse)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def fsync_tree(path: Path) -> None:
    """fsync every file and folder under ``path`` (before an atomic rename commits it)."""
    for p in sorted(Path(path).rglob("*"), reverse=True) + [Path(path)]:
        fd = os.open(p, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def dir_size(path: Path) -> int:
    """Bytes of the regular files under ``path`` (0 for a missing folder)."""
    return sum(f.stat().st_size for f in Path(path).rglob("*") if f.is_file())


def write_bytes_atomic(path: Path, data: bytes | memoryview) -> None:
    """``path`` holds ``data`` whole or its old content: written under a name unique to this process,
    fsynced, renamed, its folder fsynced (a failure removes the temporary file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def write_json_atomic(path: Path, data: dict) -> None:
    """``path`` holds ``data`` (as indented JSON) whole or its old content."""
    write_bytes_atomic(path, json.dumps(data, indent=2, default=str).encode())


def publish_folder(partial: Path, final: Path) -> None:
    """Make the finished folder ``partial`` appear as ``final`` in one step: every file and folder
    in it fsynced, one rename, the parent folder fsynced (so the rename survives a power cut)."""
    fsync_tree(partial)
    os.replace(partial, final)
    fsync_dir(final.parent)


def free_bytes(path: Path) -> int:
    """Bytes free on the disk that holds ``path`` (its nearest existing parent: ``path`` may not exist yet)."""
    import shutil

    probe = Path(path)
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    return shutil.disk_usage(probe).free


def human_bytes(n: int) -> str:
    """``n`` bytes as ``1.5 GiB`` / ``12.0 MiB`` for messages."""
    return f"{n / 2**30:.1f} GiB" if n >= 2**30 else f"{n / 2**20:.1f} MiB"


def own_dir(root: Path, *parts: str) -> Path:
    """``root/parts...``, a folder mmds writes or deletes in: refused in one line when any part of it below
    ``root`` is a symbolic link or resolves outside ``root`` (a dataset from a tarball or a shared disk can
    carry a ``.mmds/cache`` link to anywhere, and mmds would write and delete there)."""
    from mmds.errors import MmdsError

    root = Path(root)
    p = root
    for part in parts:
        p = p / part
        if os.path.islink(p):
            raise MmdsError(f"{p} is a symbolic link: mmds writes and deletes only inside the dataset; "
                            "remove the link (a folder is made in its place)")
    if os.path.lexists(p) and root.resolve() not in p.resolve().parents:
        raise MmdsError(f"{p} resolves outside the dataset {root}: remove it")
    return p
