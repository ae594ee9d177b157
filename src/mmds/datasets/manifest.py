"""The publish manifest (``mmds-manifest.json``): built from a dataset folder, checked as untrusted input.

:func:`build_manifest` lists every file to publish (``.mmds/`` left out; a symlink only when it
leads to a regular file inside the dataset, any other symlink is refused).

A manifest comes from storage that many people write to, so ``pull`` checks all of it before it
downloads anything: every file name is a relative POSIX name that stays inside the dataset (no
absolute name, ``..``, backslash, empty component, control character, nothing under the local
state folder ``.mmds/`` and not the manifest itself), every ``sha256`` is 64 lowercase hex digits
(the object path is built from it), every ``size`` a non-negative int below :data:`MAX_FILE_BYTES`,
and ``bytes`` and ``fingerprint`` agree with the files. The manifest is read with a bound
(:data:`MAX_MANIFEST_BYTES`) before it is parsed and lists at most :data:`MAX_FILES` entries
(``publish`` refuses a bigger dataset). :func:`prune` then makes a download folder hold exactly
the listed files (regular files only: symlinks and anything unlisted are deleted).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import socket
import time
import unicodedata
import uuid
from pathlib import Path

from mmds.errors import MmdsError, MmdsRuntimeError
from mmds.fsio import write_bytes_atomic
from mmds.versions import versions

MANIFEST = "mmds-manifest.json"
FORMAT = "mmds-publish/1"
LOCAL_STATE = ".mmds"
MAX_FILE_BYTES = 1 << 40  # 1 TiB per file
MAX_FILES = 100_000  # entries per manifest: a folder-store pull of that many takes ~1.5-2 min (9-13 s / 10k)
MAX_MANIFEST_BYTES = 64 << 20  # 64 MiB: MAX_FILES entries of ~670 bytes each (a typical one is ~150)
_SHA256 = re.compile(r"[0-9a-f]{64}")
_BAD_CATEGORIES = {"Cc", "Cf", "Cs", "Zl", "Zp"}  # control, format, surrogate, line / paragraph separators
_CHUNK = 1 << 20


# ---- the publishing side: build a manifest ------------------------------------------------------
def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(_CHUNK):
            h.update(block)
    return h.hexdigest()


def fsync(path: str | Path, folder: bool = False) -> None:
    """fsync a file (or, best effort, a folder: some file systems refuse that)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        if folder:
            return
        raise
    try:
        os.fsync(fd)
    except OSError:
        if not folder:
            raise
    finally:
        os.close(fd)


def local_files(root: Path) -> list[Path]:
    """Every file to publish under ``root`` (``.mmds/`` left out), sorted. A symlink is published as
    the regular file it points to when that file is inside the dataset; a symlink to a folder, to
    anything outside the dataset or into ``.mmds/``, or a broken one is refused with its name."""
    root = Path(root)
    real_root = Path(os.path.realpath(root))
    out = []

    def refuse(rel: str, why: str, fix: str) -> MmdsError:
        return MmdsError(f"cannot publish {root}: {rel} {why}: {fix}")

    def fail(exc: OSError) -> None:
        raise exc  # an unreadable folder must not silently publish less

    for dirpath, dirnames, filenames in os.walk(root, onerror=fail):  # symlinked folders are listed, not entered
        d = Path(dirpath)
        if d == root:
            dirnames[:] = [n for n in dirnames if n != LOCAL_STATE]
            filenames = [n for n in filenames if n != LOCAL_STATE]
        for n in dirnames:
            if (d / n).is_symlink():
                rel = (d / n).relative_to(root).as_posix()
                raise refuse(rel, f"is a symlink to a folder ({os.path.realpath(d / n)})",
                             "replace it by a copy of the folder (or remove it)")
        for n in filenames:
            p = d / n
            rel = p.relative_to(root).as_posix()
            if p.is_symlink():
                target = Path(os.path.realpath(p))
                if not target.exists():
                    raise refuse(rel, "is a broken symlink", "remove it")
                if not inside(real_root, target) or target.relative_to(real_root).parts[0] == LOCAL_STATE:
                    raise refuse(rel, f"is a symlink to {target}, outside the dataset",
                                 "replace it by a copy of the file (or remove it) if it belongs to the dataset")
            if not p.is_file():
                continue  # fifos, sockets, devices
            why = name_problem(rel)
            if why:
                raise refuse(show(rel), why, "rename it (a pull would refuse it)")
            out.append(p)
    return sorted(out)


def _cached_sha(entry: object, key: list[int]) -> str | None:
    """The sha256 in a hash-cache entry ``[size, mtime_ns, sha256]`` when it matches ``key`` and is
    well-formed (the cache is local state: a damaged one is ignored, never trusted)."""
    if isinstance(entry, list) and len(entry) == 3 and entry[:2] == key and isinstance(entry[2], str) \
            and _SHA256.fullmatch(entry[2]):
        return entry[2]
    return None


def build_manifest(root: str | Path) -> dict:
    """Sizes and sha256 of every published file; hashes cached in ``DIR/.mmds/hashes.json`` by
    (size, mtime) so that publishing again re-reads only changed files."""
    root = Path(root)
    cache_p = root / LOCAL_STATE / "hashes.json"
    try:
        cache = json.loads(cache_p.read_text()) if cache_p.is_file() else {}
    except (OSError, ValueError):
        cache = {}
    cache = cache if isinstance(cache, dict) else {}
    files, new_cache = {}, {}
    paths = local_files(root)
    if len(paths) > MAX_FILES:
        raise MmdsError(f"cannot publish {root}: it has {len(paths)} files, more than the {MAX_FILES} `mmds pull` "
                        "takes: split it into several datasets (or merge small files)")
    for p in paths:
        rel = p.relative_to(root).as_posix()
        st = p.stat()
        key = [st.st_size, st.st_mtime_ns]
        sha = _cached_sha(cache.get(rel), key) or sha256_file(p)
        new_cache[rel] = [*key, sha]
        files[rel] = {"size": st.st_size, "sha256": sha}
    if cache_p.parent.is_dir():
        write_bytes_atomic(cache_p, json.dumps(new_cache).encode())
    return {"format": FORMAT, "files": files, "fingerprint": fingerprint(files),
            "bytes": sum(v["size"] for v in files.values()),
            "versions": {k: v for k, v in versions().items() if k in ("mmds-toolkit", "lerobot", "python")},
            "published_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "publisher": f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"}


# ---- the pulling side: check a manifest ---------------------------------------------------------
def show(value: object, limit: int = 80) -> str:
    """``value`` for a one-line message: repr'd (control characters escaped), at most ``limit`` chars."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 1] + "…"


def name_problem(name: object) -> str | None:
    """Why ``name`` cannot be a published file name, or None when it is fine."""
    if not isinstance(name, str):
        return "is not a string"
    if not name:
        return "is empty"
    if any(unicodedata.category(c) in _BAD_CATEGORIES for c in name):
        return "contains a control character"
    try:
        encoded = name.encode("utf-8")
    except UnicodeEncodeError:
        return "is not valid UTF-8"
    if len(encoded) > 4096:
        return "is longer than 4096 bytes"
    if name.startswith("/"):
        return "is an absolute path"
    if "\\" in name:
        return "contains a backslash"
    parts = name.split("/")
    if any(p in ("", ".") for p in parts):
        return "has an empty or '.' component"
    if ".." in parts:
        return "has a '..' component (it would leave the dataset)"
    if any(len(p.encode("utf-8")) > 255 for p in parts):
        return "has a component longer than 255 bytes"
    if parts[0].casefold() == LOCAL_STATE:
        return f"is under {LOCAL_STATE}/ (local working state, never published)"
    if name.casefold() == MANIFEST:
        return f"is the manifest's own name {MANIFEST}"
    return None


def fingerprint(files: dict) -> str:
    """The dataset fingerprint: a hash of every name and sha256, in manifest order."""
    return hashlib.sha256("".join(f"{k}:{v['sha256']}\n" for k, v in files.items()).encode()).hexdigest()


def _no_duplicates(pairs: list[tuple[str, object]]) -> dict:
    out = {}
    for k, v in pairs:
        if k in out:
            raise ValueError(f"duplicate key {show(k)}")
        out[k] = v
    return out


def parse(data: bytes, where: str) -> dict:
    """The manifest in ``data`` (read from ``where``), checked by :func:`check`."""
    if len(data) > MAX_MANIFEST_BYTES:
        raise MmdsRuntimeError(f"{where} is larger than {MAX_MANIFEST_BYTES >> 20} MiB: refusing it (damaged or "
                               "hostile store)")
    try:
        man = json.loads(data, object_pairs_hook=_no_duplicates)
    except (ValueError, RecursionError) as exc:  # JSONDecodeError, huge ints, duplicates, deep nesting
        detail = str(exc).splitlines()[0][:120] if str(exc) else type(exc).__name__
        raise MmdsRuntimeError(f"{where} is not a valid manifest ({detail}): the store is damaged") from None
    return check(man, where)


def check(man: object, where: str) -> dict:
    """Raise :class:`MmdsRuntimeError` naming the first bad entry of ``man``; return it when all is well."""

    def bad(what: str) -> MmdsRuntimeError:
        return MmdsRuntimeError(f"{where}: {what}: the manifest is damaged or hostile; nothing was pulled "
                                "(ask the publisher to publish again)")

    if not isinstance(man, dict):
        raise bad(f"expected a JSON object, got {type(man).__name__}")
    if man.get("format") != FORMAT:
        raise bad(f"unknown format {show(man.get('format'))} (expected {FORMAT}; a newer mmds may read it)")
    files = man.get("files")
    if not isinstance(files, dict):
        raise bad(f"'files' is {type(files).__name__}, expected an object of name -> {{size, sha256}}")
    if len(files) > MAX_FILES:  # before any per-entry work
        raise MmdsRuntimeError(f"{where} lists {len(files)} files, more than the {MAX_FILES} `mmds pull` takes: "
                               "nothing was pulled (a damaged or hostile store, or a dataset to split into parts)")
    dirs: set[str] = set()
    total = 0
    for name, f in files.items():
        why = name_problem(name)
        if why:
            raise bad(f"file name {show(name)} {why}")
        if not isinstance(f, dict):
            raise bad(f"entry {show(name)} is {type(f).__name__}, expected {{size, sha256}}")
        sha, size = f.get("sha256"), f.get("size")
        if not isinstance(sha, str) or not _SHA256.fullmatch(sha):
            raise bad(f"entry {show(name)}: sha256 {show(sha, 40)} is not 64 lowercase hex digits")
        if type(size) is not int or not 0 <= size <= MAX_FILE_BYTES:
            raise bad(f"entry {show(name)}: size {show(size, 40)} is not an integer from 0 to {MAX_FILE_BYTES}")
        total += size
        parts = name.split("/")
        dirs.update("/".join(parts[:i]) for i in range(1, len(parts)))
    clash = next((n for n in files if n in dirs), None)
    if clash is not None:
        raise bad(f"{show(clash)} is listed both as a file and as a folder")
    if type(man.get("bytes")) is not int or man["bytes"] != total:
        raise bad(f"'bytes' is {show(man.get('bytes'), 40)}, the files add up to {total}")
    if man.get("fingerprint") != fingerprint(files):
        raise bad(f"fingerprint {show(man.get('fingerprint'), 40)} does not match the listed files")
    return man


def inside(folder: Path, path: Path) -> bool:
    """True when ``path`` (symlinks resolved) lies inside ``folder`` (symlinks resolved)."""
    base = os.path.realpath(folder)
    return os.path.realpath(path).startswith(base.rstrip(os.sep) + os.sep)


def prune(folder: Path, names: dict | set) -> list[str]:
    """Delete everything under ``folder`` that is not a listed regular file (unlisted files, symlinks
    (never followed), special files, unneeded folders, ``.mmds/``); returns what was removed."""
    keep = set(names)
    dirs = {"/".join(n.split("/")[:i]) for n in keep for i in range(1, n.count("/") + 1)}
    removed: list[str] = []

    def walk(path: str, rel: str) -> None:
        with os.scandir(path) as it:
            entries = list(it)
        for e in entries:
            r = rel + e.name
            if e.is_dir(follow_symlinks=False):
                if r in dirs:
                    walk(e.path, r + "/")
                    continue
                shutil.rmtree(e.path)  # never follows the symlinks inside
                removed.append(r + "/")
            elif not (e.is_file(follow_symlinks=False) and r in keep):
                os.unlink(e.path)  # a symlink is removed itself, never its target
                removed.append(r)

    if os.path.isdir(folder) and not os.path.islink(folder):
        walk(str(folder), "")
    return removed
