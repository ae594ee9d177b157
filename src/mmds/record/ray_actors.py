"""``mmds collect --backend ray``: episodes as Ray tasks on long-lived recorder actors.

Each actor holds one :class:`~mmds.record.recorder.EpisodeRecorder` (one environment, one
renderer, started once) and records the episode indices the driver sends it, each with seed
``seed + index`` exactly as local workers do. Where the actor sees the output folder (a shared
filesystem: it finds the driver's token file in ``DIR/.mmds/staging``) it stages episodes there
itself; otherwise it stages them in a private temporary folder and returns the finished episode's
files through Ray's object store, and the driver writes them into staging (``--ray-staging``
forces either). The driver then commits in episode order with the same code as local
collection, so the dataset is the same, byte for byte.

Faults: an actor whose node dies is restarted elsewhere (``max_restarts``) and its in-flight
episodes re-run there (``max_task_retries``): a staged episode is whole or absent, so a re-run
only repeats work. An interrupted driver leaves finished episodes in staging for ``--resume``.
"""

from __future__ import annotations

import contextlib
import os
import re
import secrets
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

from mmds import fsio
from mmds.cluster import Throttled, connected, counter, drain, worker_environment
from mmds.config import from_dict
from mmds.datasets import layout
from mmds.errors import MmdsError, MmdsRuntimeError
from mmds.record.config import CollectConfig

#: restarts of a recorder actor (a lost node) and re-runs of its episodes, before collection fails
RETRIES = 4
_TOKEN = ".ray-driver"
_MAX_FILES = 10_000
_MAX_BYTES = 16 * 2**30


def _recorder_class(ray):
    @ray.remote(max_restarts=RETRIES, max_task_retries=RETRIES)
    class Recorder:
        """One environment on one Ray worker; ``record(i)`` stages episode ``i``."""

        def __init__(self, cfg_dict: dict, root: str, token: str, staging: str, counter: str, num_gpus: float):
            worker_environment(num_gpus)  # the GPU's EGL device is chosen before MuJoCo loads: imports after it
            from mmds.record.recorder import EpisodeRecorder

            marker = Path(root) / ".mmds" / "staging" / _TOKEN
            shared = marker.is_file() and marker.read_text() == token
            if staging == "shared" and not shared:
                raise MmdsRuntimeError(f"--ray-staging shared: {root} is not visible on this node "
                                       f"({os.uname().nodename}): put --out on a filesystem every node mounts")
            self.shared = shared and staging != "object-store"
            self.root = Path(root) if self.shared else Path(tempfile.mkdtemp(prefix="mmds-ray-"))
            self.progress = Throttled(ray.get_actor(counter))
            self.rec = EpisodeRecorder(from_dict(CollectConfig, cfg_dict, check=False), self.root)

        def record(self, index: int) -> dict:
            try:
                record = self.rec.record(index, progress=self.progress)
            finally:
                self.progress.flush()
            node = ray.get_runtime_context().get_node_id()
            if self.shared:
                return {"record": record, "node": node}
            folder = layout.staging_dir(self.root) / layout.episode_name(index)
            files = [(str(p.relative_to(folder)), p.read_bytes()) for p in sorted(folder.rglob("*")) if p.is_file()]
            shutil.rmtree(folder, ignore_errors=True)
            return {"record": record, "node": node, "files": files}

        def close(self) -> None:
            self.rec.env.close()
            if not self.shared:
                shutil.rmtree(self.root, ignore_errors=True)

    return Recorder


def _safe_relative(rel: object) -> Path:
    """A returned file name as a path inside the episode folder, or an error (never ``..``, absolute)."""
    if not isinstance(rel, str) or not rel or "\\" in rel or "\x00" in rel:
        raise MmdsRuntimeError(f"a Ray worker returned a bad file name {rel!r}")
    parts = Path(rel).parts
    if not parts or Path(rel).is_absolute() or any(p in ("", ".", "..") for p in parts) or len(parts) > 8:
        raise MmdsRuntimeError(f"a Ray worker returned a file name outside its episode: {rel!r}")
    return Path(*parts)


def write_returned(root: Path, index: int, files: list) -> None:
    """Stage episode ``index`` from files returned through the object store (every name checked;
    the same staging step as a local recorder: fsynced, one rename)."""
    if not isinstance(files, list) or len(files) > _MAX_FILES or \
            not all(isinstance(f, tuple | list) and len(f) == 2 for f in files) or \
            sum(len(b) for _, b in files if isinstance(b, bytes)) > _MAX_BYTES:
        raise MmdsRuntimeError(f"a Ray worker returned an implausible episode {index}")
    with layout.stage_episode(root, index) as stage:
        for rel, data in files:
            path = stage.path / _safe_relative(rel)
            if not isinstance(data, bytes):
                raise MmdsRuntimeError(f"a Ray worker returned non-bytes for {rel!r}")
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(data)
        if not (stage.path / "episode.json").is_file():
            raise MmdsRuntimeError(f"a Ray worker returned episode {index} without its episode.json")
        stage.publish()


def run_ray(cfg, root: Path, todo: list[int], progress: Callable[[int], None] | None,
            on_episode: Callable[[dict], None]) -> int:
    """Record ``todo`` on ``cfg.workers`` Ray actors; every episode ends staged under ``root``.
    Returns the number of Ray nodes that recorded episodes."""
    token = secrets.token_hex(16)
    marker = layout.staging_dir(root) / _TOKEN
    fsio.write_bytes_atomic(marker, token.encode())
    with connected(cfg.ray_address) as ray:  # collect() connected already (sized there): this reuses it
        ray_errors = (ray.exceptions.RayActorError, ray.exceptions.ActorUnavailableError)
        progress_name = f"mmds-progress-{token}"
        progress_actor = counter(progress_name)
        Recorder = _recorder_class(ray)  # noqa: N806
        n = min(cfg.workers, len(todo))
        actors = [Recorder.options(num_cpus=cfg.ray_num_cpus, num_gpus=cfg.ray_num_gpus, scheduling_strategy="SPREAD")
                  .remote(cfg.to_dict(), str(root.resolve()), token, cfg.ray_staging, progress_name, cfg.ray_num_gpus)
                  for _ in range(n)]
        pending, queue, nodes = {}, list(todo), set()
        try:
            for a in actors:  # two episodes in flight per actor: no idle gap between episodes
                for _ in range(2):
                    if queue:
                        i = queue.pop(0)
                        pending[a.record.remote(i)] = (a, i)
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1, timeout=0.5)
                drain(progress_actor, progress)
                for ref in done:
                    actor, index = pending.pop(ref)
                    try:
                        result = ray.get(ref)
                    except ray.exceptions.RayTaskError as exc:
                        raise MmdsRuntimeError(f"collection failed on episode {index}: {_cause(exc)}") from None
                    except ray_errors as exc:
                        if getattr(exc, "actor_init_failed", False):  # its __init__ raised: no retry helps
                            raise MmdsRuntimeError(f"a collection worker could not start: {init_cause(exc)}") from None
                        raise MmdsRuntimeError(f"a collection worker was lost {RETRIES} times (episode {index}, "
                                               f"{type(exc).__name__}): run again with --resume") from None
                    if "files" in result:
                        write_returned(root, index, result["files"])
                    on_episode(result["record"])
                    nodes.add(result["node"])
                    if queue:
                        i = queue.pop(0)
                        pending[actor.record.remote(i)] = (actor, i)
            drain(progress_actor, progress)
            for a in actors:
                with contextlib.suppress(Exception):
                    ray.get(a.close.remote(), timeout=30)
            return len(nodes)
        finally:
            for a in actors:
                with contextlib.suppress(Exception):
                    ray.kill(a)
            with contextlib.suppress(OSError):
                marker.unlink()


def init_cause(exc) -> str:
    """The exception an actor's ``__init__`` raised, from Ray's text of it (the last line naming it)."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    for ln in reversed(lines):
        m = re.match(r"(?:[\w.]+\.)?(\w+(?:Error|Exception)): (.+)", ln)
        if m:
            return m.group(2) if m.group(1).startswith("Mmds") else f"{m.group(1)}: {m.group(2)}"
    return lines[-1] if lines else type(exc).__name__


def _cause(exc) -> str:
    """The worker's own exception as one line (Ray wraps it with a remote traceback)."""
    inner = getattr(exc, "cause", None)
    if isinstance(inner, MmdsError):
        return str(inner)
    if inner is not None:
        return f"{type(inner).__name__}: {inner}".splitlines()[0]
    return str(exc).strip().splitlines()[-1]
