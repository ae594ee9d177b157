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
manifest wins. ``pull`` downloads into ``DIR.partial``, checks every sha256 and size, refuses
(and deletes) a mismatching file, and renames to ``DIR`` only when all of them match.

``hf://datasets/<owner>/<name>`` goes through huggingface_hub's own ``upload_folder`` (one commit,
the manifest included) and ``snapshot_download``, checked against the same manifest.

Local working state (``DIR/.mmds``: decoded cache, staging, hash cache) is not published.
Credentials come from each backend's usual environment / config files (AWS_* variables or
profiles for S3, ``HF_TOKEN`` or ``hf auth login`` for the Hub) and are never printed.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import socket
import time
import uuid
from pathlib import Path

from mmds.errors import MmdsError

MANIFEST = "mmds-manifest.json"
FORMAT = "mmds-publish/1"
OBJECTS = "objects"
LOCAL_STATE = ".mmds"
_CHUNK = 1 << 20


# ---- local side ---------------------------------------------------------------------------------
def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(_CHUNK):
            h.update(block)
    return h.hexdigest()


def local_files(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.is_file() and p.relative_to(root).parts[0] != LOCAL_STATE)


def build_manifest(root: str | Path) -> dict:
    """Sizes and sha256 of every published file; hashes cached in ``DIR/.mmds/hashes.json`` by
    (size, mtime) so that publishing again re-reads only changed files."""
    from mmds.versions import versions

    root = Path(root)
    cache_p = root / LOCAL_STATE / "hashes.json"
    cache = json.loads(cache_p.read_text()) if cache_p.is_file() else {}
    files, new_cache = {}, {}
    for p in local_files(root):
        rel = p.relative_to(root).as_posix()
        st = p.stat()
        key = [st.st_size, st.st_mtime_ns]
        sha = cache[rel][2] if rel in cache and cache[rel][:2] == key else sha256_file(p)
        new_cache[rel] = [*key, sha]
        files[rel] = {"size": st.st_size, "sha256": sha}
    if cache_p.parent.is_dir():
        tmp = cache_p.with_suffix(".tmp")
        tmp.write_text(json.dumps(new_cache))
        tmp.replace(cache_p)
    fp = hashlib.sha256("".join(f"{k}:{v['sha256']}\n" for k, v in files.items()).encode()).hexdigest()
    return {"format": FORMAT, "files": files, "fingerprint": fp, "bytes": sum(v["size"] for v in files.values()),
            "versions": {k: v for k, v in versions().items() if k in ("mmds-toolkit", "lerobot", "python")},
            "published_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "publisher": f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"}


# ---- remote side --------------------------------------------------------------------------------
def _safe(url: str) -> str:
    """A URL without credentials (user:password@ or a query string) for messages."""
    if "://" in url:
        scheme, rest = url.split("://", 1)
        rest = rest.split("@", 1)[-1] if "@" in rest.split("/", 1)[0] else rest
        return f"{scheme}://{rest.split('?', 1)[0]}"
    return url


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
            raise MmdsError(f"unsupported URL scheme {scheme!r} in {_safe(url)}: use a folder, s3://, gs://, "
                            "hf://datasets/... or another fsspec protocol") from None
        raise MmdsError(f"{_safe(url)}: {exc}") from None
    except ImportError as exc:
        raise MmdsError(f"{_safe(url)}: the backend for this scheme is not installed ({exc.name})") from None
    protocol = fs.protocol if isinstance(fs.protocol, tuple | list) else (fs.protocol,)
    opts = storage_options or {}
    if ("s3" in protocol or "s3a" in protocol) and not opts.get("anon") and not opts.get("key"):
        import botocore.session

        if botocore.session.get_session().get_credentials() is None:
            raise MmdsError(f"{_safe(url)}: no S3 credentials found: set AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY "
                            "(or AWS_PROFILE), or pass --storage-option anon=true for a public bucket")
    return fs, root.rstrip("/")


def _store_error(exc: BaseException, url: str) -> MmdsError:
    """Backend exceptions -> one line without secrets."""
    name = type(exc).__name__
    text = str(exc)
    for var in ("AWS_SECRET_ACCESS_KEY", "AWS_SESSION_TOKEN", "HF_TOKEN", "AWS_ACCESS_KEY_ID"):
        if os.environ.get(var):
            text = text.replace(os.environ[var], "***")
    if name in ("NoCredentialsError", "PartialCredentialsError") or "Unable to locate credentials" in text:
        return MmdsError(f"{_safe(url)}: no S3 credentials found: set AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY "
                         "(or AWS_PROFILE)")
    if "InvalidAccessKeyId" in text or "SignatureDoesNotMatch" in text or isinstance(exc, PermissionError):
        return MmdsError(f"{_safe(url)}: access denied: check the credentials and the bucket's permissions")
    if "NoSuchBucket" in text or (isinstance(exc, FileNotFoundError) and "bucket" in text.lower()):
        return MmdsError(f"{_safe(url)}: the bucket does not exist: create it first")
    if isinstance(exc, OSError | ConnectionError) or "Could not connect" in text or "EndpointConnection" in name:
        return MmdsError(f"{_safe(url)}: storage unreachable ({name}: {text.splitlines()[0] if text else ''})")
    return MmdsError(f"{_safe(url)}: {name}: {text.splitlines()[0] if text else ''}")


def _is_local(fs) -> bool:
    protocol = fs.protocol if isinstance(fs.protocol, tuple | list) else (fs.protocol,)
    return "file" in protocol or "local" in protocol


def _object(root: str, sha: str) -> str:
    return f"{root}/{OBJECTS}/{sha[:2]}/{sha}"


def _atomic_write(fs, rpath: str, write) -> None:
    """``write(path)`` so that ``rpath`` holds the whole file or nothing: object stores write a PUT
    atomically; on file systems a temporary file is renamed."""
    if not _is_local(fs):
        write(rpath)
        return
    tmp = f"{rpath}.tmp-{uuid.uuid4().hex[:8]}"
    fs.makedirs(rpath.rsplit("/", 1)[0], exist_ok=True)
    write(tmp)
    fs.mv(tmp, rpath)


def publish(src: str | Path, url: str, check: bool = True, storage_options: dict | None = None,
            progress=None, workers: int | None = None) -> dict:
    """Validate ``src``, upload the objects the store lacks, then the manifest. ``progress(bytes)``."""
    src = Path(src)
    if not (src / "meta" / "info.json").is_file():
        raise MmdsError(f"{src} is not a dataset folder (no meta/info.json): publish the --out of `mmds collect`")
    if check:
        from mmds.datasets.validate import validate

        rep = validate(src)
        if not rep.ok:
            raise MmdsError(f"{src} does not validate ({rep.errors[0]}): run `mmds validate {src}` "
                            "(and --repair) before publishing")
    man = build_manifest(src)
    if url.startswith("hf://"):
        return _publish_hub(src, url, man)
    fs, root = open_store(url, storage_options)
    t0 = time.perf_counter()
    try:
        if not _is_local(fs) and not fs.exists(root.split("/", 1)[0]):
            raise MmdsError(f"{_safe(url)}: the bucket does not exist: create it first")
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
    except Exception as exc:  # noqa: BLE001 - backend errors become one line
        raise _store_error(exc, url) from None
    sent = sum(man["files"][rel]["size"] for rel in todo.values())
    return {"url": _safe(url), "files": len(man["files"]), "uploaded_files": len(todo), "uploaded_bytes": sent,
            "bytes": man["bytes"], "fingerprint": man["fingerprint"], "seconds": round(time.perf_counter() - t0, 2)}


def _upload(fs, src: Path, root: str, todo: dict[str, str], progress, workers: int | None) -> None:
    if not todo:
        return
    if _is_local(fs):
        for sha, rel in todo.items():
            _atomic_write(fs, _object(root, sha), lambda p, rel=rel: fs.put_file(str(src / rel), p))
            if progress:
                progress((src / rel).stat().st_size)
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
    fs, root = open_store(url, storage_options)
    try:
        if not fs.exists(f"{root}/{MANIFEST}"):
            raise MmdsError(f"{_safe(url)} holds no {MANIFEST}: nothing was published there (or the first publish "
                            "was interrupted: run `mmds publish` again)")
        man = json.loads(fs.cat_file(f"{root}/{MANIFEST}"))
    except MmdsError:
        raise
    except json.JSONDecodeError:
        raise MmdsError(f"{_safe(url)}/{MANIFEST} is not valid JSON: the store is damaged") from None
    except Exception as exc:  # noqa: BLE001
        raise _store_error(exc, url) from None
    if man.get("format") != FORMAT:
        raise MmdsError(f"{_safe(url)}/{MANIFEST}: unknown format {man.get('format')!r} (expected {FORMAT})")
    return man


def pull(url: str, dst: str | Path, storage_options: dict | None = None, progress=None) -> dict:
    """Download the published dataset at ``url`` into ``dst`` (new or empty), every file verified."""
    dst = Path(dst)
    if dst.exists() and any(dst.iterdir()):
        raise MmdsError(f"{dst} is not empty: pull into a new folder")
    part = dst.with_name(dst.name + ".partial")
    t0 = time.perf_counter()
    if url.startswith("hf://"):
        man = _pull_hub(url, part)
    else:
        man = read_manifest(url, storage_options)
        fs, root = open_store(url, storage_options)
        try:
            for rel, f in man["files"].items():
                target = part / rel
                if target.is_file() and target.stat().st_size == f["size"] and sha256_file(target) == f["sha256"]:
                    continue  # an earlier, interrupted pull got it
                target.parent.mkdir(parents=True, exist_ok=True)
                tmp = target.with_name(target.name + ".tmp")
                fs.get_file(_object(root, f["sha256"]), str(tmp))
                tmp.replace(target)
                if progress:
                    progress(f["size"])
        except FileNotFoundError:
            raise MmdsError(f"{_safe(url)}: an object listed in the manifest is missing: the store is incomplete; "
                            "publish again from the source") from None
        except MmdsError:
            raise
        except Exception as exc:  # noqa: BLE001
            raise _store_error(exc, url) from None
    _verify(part, man, url)
    if dst.exists():
        dst.rmdir()
    part.replace(dst)
    return {"url": _safe(url), "out": str(dst.resolve()), "files": len(man["files"]), "bytes": man["bytes"],
            "fingerprint": man["fingerprint"], "seconds": round(time.perf_counter() - t0, 2)}


def _verify(folder: Path, man: dict, url: str) -> None:
    for rel, f in man["files"].items():
        p = folder / rel
        got = sha256_file(p) if p.is_file() else None
        if got != f["sha256"] or p.stat().st_size != f["size"]:
            if p.is_file():
                p.unlink()  # never keep a file that does not match
            raise MmdsError(f"{_safe(url)}: {rel} does not match the manifest (sha256 {str(got)[:12]}…, expected "
                            f"{f['sha256'][:12]}…): the published copy is corrupt or was changed; nothing was "
                            "written to the output folder")


# ---- Hugging Face Hub ---------------------------------------------------------------------------
def _hub_repo(url: str) -> str:
    rest = url.removeprefix("hf://")
    if not rest.startswith("datasets/") or rest.count("/") < 2:
        raise MmdsError(f"{url}: expected hf://datasets/<owner>/<name>")
    return "/".join(rest.split("/")[1:3])


def _hub_token() -> str:
    from huggingface_hub import get_token

    token = get_token()
    if not token:
        raise MmdsError("no Hugging Face token: set HF_TOKEN or run `hf auth login`")
    return token


def _publish_hub(src: Path, url: str, man: dict) -> dict:
    from huggingface_hub import HfApi

    repo, token = _hub_repo(url), _hub_token()
    t0 = time.perf_counter()
    staged = src / LOCAL_STATE / MANIFEST
    staged.write_text(json.dumps(man, indent=1))
    try:
        api = HfApi(token=token)
        api.create_repo(repo, repo_type="dataset", exist_ok=True)
        api.upload_folder(repo_id=repo, repo_type="dataset", folder_path=str(src), ignore_patterns=[f"{LOCAL_STATE}/*"],
                          commit_message=f"mmds publish {man['fingerprint'][:12]}")
        api.upload_file(path_or_fileobj=str(staged), path_in_repo=MANIFEST, repo_id=repo, repo_type="dataset",
                        commit_message=f"mmds manifest {man['fingerprint'][:12]}")
    except Exception as exc:  # noqa: BLE001
        raise MmdsError(f"{url}: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}") from None
    return {"url": url, "files": len(man["files"]), "uploaded_files": len(man["files"]), "bytes": man["bytes"],
            "uploaded_bytes": man["bytes"], "fingerprint": man["fingerprint"],
            "seconds": round(time.perf_counter() - t0, 2)}


def _pull_hub(url: str, part: Path) -> dict:
    from huggingface_hub import snapshot_download

    repo = _hub_repo(url)
    try:
        snapshot_download(repo_id=repo, repo_type="dataset", local_dir=str(part))
    except Exception as exc:  # noqa: BLE001
        raise MmdsError(f"{url}: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}") from None
    mp = part / MANIFEST
    if not mp.is_file():
        raise MmdsError(f"{url} holds no {MANIFEST}: it was not published with `mmds publish`")
    man = json.loads(mp.read_text())
    mp.unlink()
    shutil.rmtree(part / ".cache", ignore_errors=True)  # huggingface_hub's download metadata
    return man
