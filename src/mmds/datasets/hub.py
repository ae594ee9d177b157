"""``hf://datasets/<owner>/<name>``: publish through huggingface_hub's ``upload_folder`` (one
commit, the manifest after it) and pull with ``snapshot_download``, checked against the same
manifest as any other store (:mod:`mmds.datasets.manifest`) and pruned to exactly its files."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

from mmds.datasets import manifest as mf
from mmds.datasets.manifest import LOCAL_STATE, MANIFEST
from mmds.datasets.store_errors import first_line, local_error, secrets_of
from mmds.errors import MmdsError, MmdsRuntimeError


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


def publish_hub(src: Path, url: str, man: dict) -> dict:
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
        raise MmdsRuntimeError(f"{url}: {type(exc).__name__}: "
                               f"{first_line(exc, secrets_of(url, None, (token,)))}") from None
    return {"url": url, "files": len(man["files"]), "uploaded_files": len(man["files"]), "bytes": man["bytes"],
            "uploaded_bytes": man["bytes"], "fingerprint": man["fingerprint"],
            "seconds": round(time.perf_counter() - t0, 2)}


def pull_hub(url: str, part: Path, dst: Path) -> dict:
    from huggingface_hub import snapshot_download

    repo = _hub_repo(url)
    try:
        snapshot_download(repo_id=repo, repo_type="dataset", local_dir=str(part))
    except Exception as exc:  # noqa: BLE001
        local = local_error(exc, part, dst)
        if local is not None:
            raise local from None
        raise MmdsRuntimeError(f"{url}: {type(exc).__name__}: {first_line(exc, secrets_of(url, None))}") from None
    return checked_snapshot(part, url)


def checked_snapshot(part: Path, url: str) -> dict:
    """The manifest of a Hub snapshot downloaded into ``part``, checked like any other; ``part`` is then
    pruned to exactly the listed regular files (huggingface_hub's ``.cache/``, any ``.mmds/``, unlisted
    files and symlinks go). A hostile manifest deletes the whole snapshot."""
    mp = part / MANIFEST
    if not mp.is_file() or mp.is_symlink():
        raise MmdsError(f"{url} holds no {MANIFEST}: it was not published with `mmds publish`")
    with open(mp, "rb") as fh:
        data = fh.read(mf.MAX_MANIFEST_BYTES + 1)
    try:
        man = mf.parse(data, f"{url}/{MANIFEST}")
    except MmdsRuntimeError:
        shutil.rmtree(part, ignore_errors=True)  # nothing of it may be used (rmtree never follows symlinks)
        raise
    mf.prune(part, man["files"])  # the manifest itself goes too
    return man
