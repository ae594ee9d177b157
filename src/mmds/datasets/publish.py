"""``mmds publish DIR URL`` / ``mmds pull URL DIR``: datasets on shared storage, verified.

Remote layout (any fsspec URL: a local or network path, ``s3://bucket/prefix``, ``gs://``, ...)::

    URL/mmds-manifest.json      {"format": "mmds-publish/1", "files": {path: {size, sha256}},
                                 "fingerprint", "versions", "published_at", "publisher"}
    URL/objects/ab/ab12...ef    every file's bytes, named by their sha256

Files are stored by content and the manifest is written last, in one atomic write (an object PUT;
on file systems a temporary file renamed). So a reader sees either no dataset or a complete one;
publishing again uploads only objects the store lacks (changed files); an interrupted publish
resumes by skipping what is there (an object appears only when whole); and two publishers to one
URL cannot mix files: each uploads immutable objects and a self-consistent manifest, the last
manifest wins. ``pull`` downloads into ``DIR.partial``, each object read only up to the size its
manifest entry declares and hashed while it is copied (:mod:`mmds.datasets.fetch`), refuses (and
deletes) a mismatching file as soon as it differs, and renames to ``DIR`` only when all match.

The store is shared, so ``pull`` trusts nothing in it: the manifest is checked whole before any
download (:mod:`mmds.datasets.manifest`: names stay inside the dataset and out of ``.mmds/``, sha256
and sizes well-formed), the download folder keeps only the listed regular files, and nothing is
written or deleted outside ``DIR`` / ``DIR.partial``. Every file is fsynced before its rename.

``hf://datasets/<owner>/<name>`` goes through huggingface_hub's own ``upload_folder`` (one commit,
the manifest included) and ``snapshot_download``, checked against the same manifest.

Local working state (``DIR/.mmds``: decoded cache, staging, hash cache) is not published, nor is
anything a symlink leads to outside the dataset (refused). Credentials come from each backend's
usual environment / config files (AWS_* variables or profiles for S3, ``HF_TOKEN`` or
``hf auth login`` for the Hub) or ``--storage-option``, and are never printed.
"""

from __future__ import annotations

import json
import re
import time
import uuid
from pathlib import Path

from mmds.datasets import manifest as mf
from mmds.datasets.fetch import ObjectMismatch, check_free_space, fetch_object
from mmds.datasets.hub import publish_hub, pull_hub
from mmds.datasets.manifest import MANIFEST, build_manifest, sha256_file
from mmds.datasets.store_errors import first_line, local_error, safe_url, scrub, secrets_of
from mmds.datasets.validate import validate
from mmds.datasets.writelock import dataset_writer
from mmds.errors import MmdsError, MmdsRuntimeError, disk_full

OBJECTS = "objects"
_SHA256 = re.compile(r"[0-9a-f]{64}")


def open_store(url: str, storage_options: dict | None = None):
    """(filesystem, root path) for ``url``; clear errors for unknown schemes and missing backends."""
    import fsspec

    if not url:
        raise MmdsError("no URL given: use a folder, s3://bucket/prefix, hf://datasets/owner/name or another "
                        "fsspec URL")
    try:
        fs, root = fsspec.core.url_to_fs(url, **(storage_options or {}))
    except ValueError as exc:
        if "Protocol not known" in str(exc) or "not known" in str(exc):
            scheme = url.split("://", 1)[0]
            raise MmdsError(f"unsupported URL scheme {scheme!r} in {safe_url(url)}: use a folder, s3://, gs://, "
                            "hf://datasets/... or another fsspec protocol") from None
        raise MmdsError(f"{safe_url(url)}: {first_line(exc, secrets_of(url, storage_options))}") from None
    except TypeError as exc:  # an option the backend does not take
        raise MmdsError(f"{safe_url(url)}: unsupported --storage-option "
                        f"({first_line(exc, secrets_of(url, storage_options))})") from None
    except ImportError as exc:
        raise MmdsError(f"{safe_url(url)}: the backend for this scheme is not installed ({exc.name})") from None
    protocol = fs.protocol if isinstance(fs.protocol, tuple | list) else (fs.protocol,)
    opts = storage_options or {}
    if ("s3" in protocol or "s3a" in protocol) and not opts.get("anon") and not opts.get("key"):
        import botocore.session

        if botocore.session.get_session().get_credentials() is None:
            raise MmdsRuntimeError(f"{safe_url(url)}: no S3 credentials found: set AWS_ACCESS_KEY_ID and "
                                   "AWS_SECRET_ACCESS_KEY (or AWS_PROFILE), or pass --storage-option anon=true for a "
                                   "public bucket")
    return fs, root.rstrip("/")


def _store_error(exc: BaseException, url: str, storage_options: dict | None = None) -> MmdsError:
    """Backend exceptions -> one line without secrets (see :func:`_secrets`)."""
    name = type(exc).__name__
    text = scrub(str(exc), secrets_of(url, storage_options))
    first = text.splitlines()[0][:300] if text.strip() else ""
    full = disk_full(exc, safe_url(url), "publish again (it uploads only what is missing)")  # a full folder store
    if full is not None:
        return full
    if name in ("NoCredentialsError", "PartialCredentialsError") or "Unable to locate credentials" in text:
        return MmdsRuntimeError(f"{safe_url(url)}: no S3 credentials found: set AWS_ACCESS_KEY_ID and "
                                "AWS_SECRET_ACCESS_KEY (or AWS_PROFILE)")
    if "InvalidAccessKeyId" in text or "SignatureDoesNotMatch" in text or isinstance(exc, PermissionError):
        return MmdsRuntimeError(f"{safe_url(url)}: access denied: check the credentials and the bucket's permissions")
    if "NoSuchBucket" in text or (isinstance(exc, FileNotFoundError) and "bucket" in text.lower()):
        return MmdsRuntimeError(f"{safe_url(url)}: the bucket does not exist: create it first")
    if isinstance(exc, OSError | ConnectionError) or "Could not connect" in text or "EndpointConnection" in name:
        return MmdsRuntimeError(f"{safe_url(url)}: storage unreachable ({name}: {first})")
    return MmdsRuntimeError(f"{safe_url(url)}: {name}: {first}")


def _is_local(fs) -> bool:
    protocol = fs.protocol if isinstance(fs.protocol, tuple | list) else (fs.protocol,)
    return "file" in protocol or "local" in protocol


def _object(root: str, sha: str) -> str:
    if not _SHA256.fullmatch(sha):  # the manifest was checked; this is the last line of defence
        raise MmdsRuntimeError(f"refusing object name {mf.show(sha, 40)}: not a sha256")
    return f"{root}/{OBJECTS}/{sha[:2]}/{sha}"


def _atomic_write(fs, rpath: str, write, sync_folder: bool = True) -> None:
    """``write(path)`` so that ``rpath`` holds the whole file or nothing: object stores write a PUT
    atomically; on file systems a temporary file is fsynced and renamed (then its folder fsynced)."""
    if not _is_local(fs):
        write(rpath)
        return
    tmp = f"{rpath}.tmp-{uuid.uuid4().hex[:8]}"
    folder = rpath.rsplit("/", 1)[0]
    fs.makedirs(folder, exist_ok=True)
    write(tmp)
    mf.fsync(tmp)
    fs.mv(tmp, rpath)
    if sync_folder:
        mf.fsync(folder, folder=True)


def publish(src: str | Path, url: str, check: bool = True, storage_options: dict | None = None,
            progress=None, workers: int | None = None) -> dict:
    """Validate ``src``, upload the objects the store lacks, then the manifest. ``progress(bytes)``."""
    src = Path(src)
    if not (src / "meta" / "info.json").is_file():
        raise MmdsError(f"{src} is not a dataset folder (no meta/info.json): publish the --out of `mmds collect`")
    if check:
        rep = validate(src)
        if not rep.ok:
            raise MmdsRuntimeError(f"{src} does not validate ({rep.errors[0]}): run `mmds validate {src}` "
                            "(and --repair) before publishing")
    man = build_manifest(src)
    if url.startswith("hf://"):
        return publish_hub(src, url, man)
    fs, root = open_store(url, storage_options)
    t0 = time.perf_counter()
    try:
        if not _is_local(fs) and not fs.exists(root.split("/", 1)[0]):
            raise MmdsRuntimeError(f"{safe_url(url)}: the bucket does not exist: create it first")
        have = {p.rsplit("/", 1)[-1]: int(info.get("size", -1))
                for p, info in fs.find(f"{root}/{OBJECTS}", detail=True).items()} if fs.exists(root) else {}
        todo = {}
        for rel, f in man["files"].items():
            if have.get(f["sha256"]) != f["size"]:
                todo.setdefault(f["sha256"], rel)  # identical files upload once
        _upload(fs, src, root, todo, progress, workers)
        data = json.dumps(man, indent=1).encode()
        _atomic_write(fs, f"{root}/{MANIFEST}", lambda p: fs.pipe_file(p, data))
    except MmdsError:
        raise
    except PermissionError as exc:
        if _is_local(fs):  # a folder store: a file mode, not credentials
            raise MmdsRuntimeError(f"cannot write to {exc.filename or safe_url(url)}: permission denied: choose a "
                                   "folder you can write to (or fix its permissions)") from None
        raise _store_error(exc, url, storage_options) from None
    except Exception as exc:  # noqa: BLE001 - backend errors become one line
        raise _store_error(exc, url, storage_options) from None
    sent = sum(man["files"][rel]["size"] for rel in todo.values())
    return {"url": safe_url(url), "files": len(man["files"]), "uploaded_files": len(todo), "uploaded_bytes": sent,
            "bytes": man["bytes"], "fingerprint": man["fingerprint"], "seconds": round(time.perf_counter() - t0, 2)}


def _upload(fs, src: Path, root: str, todo: dict[str, str], progress, workers: int | None) -> None:
    if not todo:
        return
    if _is_local(fs):
        folders = set()
        for sha, rel in todo.items():
            _atomic_write(fs, _object(root, sha), lambda p, rel=rel: fs.put_file(str(src / rel), p),
                          sync_folder=False)
            folders.add(_object(root, sha).rsplit("/", 1)[0])
            if progress:
                progress((src / rel).stat().st_size)
        for folder in [*sorted(folders), f"{root}/{OBJECTS}", root]:  # the objects' names, before the manifest
            mf.fsync(folder, folder=True)
        return
    # object stores: one batched put (the backend runs the transfers concurrently); each PUT is atomic
    items = list(todo.items())
    for lo in range(0, len(items), 256):
        part = items[lo:lo + 256]
        kw = {"batch_size": workers} if workers else {}  # default: the backend's own concurrency
        fs.put([str(src / rel) for _, rel in part], [_object(root, sha) for sha, _ in part], **kw)
        if progress:
            progress(sum((src / rel).stat().st_size for _, rel in part))


def read_manifest(url: str, storage_options: dict | None = None) -> dict:
    """The manifest at ``url``, checked whole (:func:`mmds.datasets.manifest.check`) before any download."""
    fs, root = open_store(url, storage_options)
    try:
        if not fs.exists(f"{root}/{MANIFEST}"):
            raise MmdsError(f"{safe_url(url)} holds no {MANIFEST}: nothing was published there (or the first publish "
                            "was interrupted: run `mmds publish` again)")
        data = fs.cat_file(f"{root}/{MANIFEST}", start=0, end=mf.MAX_MANIFEST_BYTES + 1)
    except MmdsError:
        raise
    except Exception as exc:  # noqa: BLE001
        raise _store_error(exc, url, storage_options) from None
    return mf.parse(data, f"{safe_url(url)}/{MANIFEST}")


def pull(url: str, dst: str | Path, storage_options: dict | None = None, progress=None) -> dict:
    """Download the published dataset at ``url`` into ``dst`` (new or empty), every file verified."""
    dst = Path(dst)
    if dst.is_symlink() or (dst.exists() and (not dst.is_dir() or any(dst.iterdir()))):
        raise MmdsError(f"{dst} is not empty: pull into a new folder")
    with dataset_writer(dst, "mmds pull"):  # two pulls into one folder would share DIR.partial
        return _pull_locked(url, dst, storage_options, progress)


def _pull_locked(url: str, dst: Path, storage_options: dict | None, progress) -> dict:
    part = dst.with_name(dst.name + ".partial")
    t0 = time.perf_counter()
    try:
        hub = url.startswith("hf://")
        if hub:
            man = pull_hub(url, part, dst)
        else:
            man = read_manifest(url, storage_options)  # all of it checked before anything is downloaded
            _download(url, storage_options, man, part, dst, progress)
        _verify(part, man, url, rehash=hub)  # fsspec stores: hashed while copied
        if dst.exists():
            dst.rmdir()
        part.replace(dst)
        mf.fsync(dst.parent, folder=True)
    except MmdsError:
        raise
    except OSError as exc:  # the local side: the store's errors were translated in _download
        raise local_error(exc, part, dst) or MmdsRuntimeError(
            f"cannot write to {dst}: {exc.strerror or type(exc).__name__}") from None
    return {"url": safe_url(url), "out": str(dst.resolve()), "files": len(man["files"]), "bytes": man["bytes"],
            "fingerprint": man["fingerprint"], "seconds": round(time.perf_counter() - t0, 2)}


def _download(url: str, storage_options: dict | None, man: dict, part: Path, dst: Path, progress) -> None:
    """Every listed object into ``part`` (kept: verified files of an earlier, interrupted pull), each
    read up to its declared size only and hashed while copied (:func:`mmds.datasets.fetch.fetch_object`),
    so ``part`` only ever holds verified files; the free space is checked first."""
    fs, root = open_store(url, storage_options)
    local = _is_local(fs)
    if part.is_symlink():
        raise MmdsRuntimeError(f"{part} is a symlink: remove it and pull again")
    if part.exists():
        mf.prune(part, man["files"])  # only listed regular files stay (no symlinks, no .mmds/)
    check_free_space(part, sum(f["size"] for rel, f in man["files"].items() if not _sized(part / rel, f)), dst)
    folders: set[Path] = set()
    try:
        for rel, f in man["files"].items():
            target = part / rel
            if _sized(target, f) and sha256_file(target) == f["sha256"]:
                continue  # an earlier, interrupted pull got it
            target.parent.mkdir(parents=True, exist_ok=True)
            if not mf.inside(part, target):
                raise MmdsRuntimeError(f"{mf.show(rel)} would be written outside {part}: refusing it")
            tmp = target.with_name(f"{target.name}.{uuid.uuid4().hex[:8]}.tmp")
            obj = _object(root, f["sha256"])
            try:
                fetch_object(fs, obj, tmp, f["size"], f["sha256"], local)
                tmp.replace(target)
            except ObjectMismatch as why:
                raise MmdsRuntimeError(f"{safe_url(url)}: {rel} does not match the manifest: its object "
                                       f"{OBJECTS}/{f['sha256'][:2]}/{f['sha256']} {why}: the store was changed "
                                       f"after publishing (or is hostile); nothing was written to {dst}: ask the "
                                       "publisher to publish again") from None
            finally:
                tmp.unlink(missing_ok=True)  # a failed download leaves no half file
            folders.update(p for p in target.parents if p == part or part in p.parents)
            if progress:
                progress(f["size"])
        for folder in sorted(folders, key=lambda p: -len(p.parts)):
            mf.fsync(folder, folder=True)
    except MmdsError:
        raise
    except Exception as exc:  # noqa: BLE001
        local_exc = local_error(exc, part, dst)
        if local_exc is not None:
            raise local_exc from None
        if isinstance(exc, FileNotFoundError):
            raise MmdsRuntimeError(f"{safe_url(url)}: an object listed in the manifest is missing: the store is "
                                   "incomplete; publish again from the source") from None
        raise _store_error(exc, url, storage_options) from None


def _sized(p: Path, f: dict) -> bool:
    """``p`` is a regular file (not a symlink) of the size the manifest lists."""
    return p.is_file() and not p.is_symlink() and p.stat().st_size == f["size"]


def _verify(folder: Path, man: dict, url: str, rehash: bool = True) -> None:
    """Every listed file in ``folder`` matches the manifest; ``rehash=False``: sizes only (the files
    were hashed as they were copied)."""
    for rel, f in man["files"].items():
        p = folder / rel
        if mf.name_problem(rel) or not mf.inside(folder, p):  # never read or delete outside the download folder
            raise MmdsRuntimeError(f"{safe_url(url)}: {mf.show(rel)} is not a name inside the dataset: refusing it")
        regular = p.is_file() and not p.is_symlink()
        got = (sha256_file(p) if rehash else f["sha256"]) if regular else None
        if got != f["sha256"] or p.stat().st_size != f["size"]:
            if regular:
                p.unlink()  # never keep a file that does not match
            raise MmdsRuntimeError(f"{safe_url(url)}: {rel} does not match the manifest (sha256 {str(got)[:12]}…, "
                                   f"expected {str(f['sha256'])[:12]}…): the published copy is corrupt or was changed; "
                                   "nothing was written to the output folder")
