"""``mmds collect``: record episodes of a multi-modal task to LeRobot v3 and / or ROS 2 MCAP.

Episode ``i`` always uses seed ``seed + i`` (task, sensors, events, policy), so any number of
workers, and any resume, gives the same episodes. Each worker process owns one environment
(one renderer) and writes finished episodes into staging; the parent merges them in index
order (see :mod:`mmds.datasets.layout` for the crash-safe commit).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import sys
import time
from pathlib import Path

from mmds import fsio, perf
from mmds.cluster import check_fits, connected
from mmds.config import read_saved
from mmds.datasets import layout, lerobot_io
from mmds.datasets.writelock import dataset_writer
from mmds.envs import renderer
from mmds.errors import MmdsError, MmdsRuntimeError, is_disk_full
from mmds.policies import make_policy
from mmds.record.config import RESUME_FIXED, CollectConfig
from mmds.record.local_workers import os_error_message, run_parallel, warm_imports
from mmds.record.ray_actors import run_ray
from mmds.record.recorder import EpisodeRecorder, dataset_features, make_env
from mmds.versions import versions

#: Memory a local recording worker needs beyond the parent (forked: the imported libraries are shared;
#: its renderer, environment and encoders are its own). Measured about 0.4 GiB at 84x84; rounded up.
WORKER_BYTES = 512 * 2**20


# ---- the command ------------------------------------------------------------------------------
def _prepare(cfg: CollectConfig, root: Path) -> list[int]:
    """Check the output folder and return the episode indices still to record."""
    saved = layout.state_dir(root) / "collect.json"
    if root.exists() and any(root.iterdir()):
        if not saved.is_file():
            raise MmdsError(f"output folder {root} is not empty and holds no mmds collection: choose a new --out")
        if not cfg.resume:
            raise MmdsError(f"output folder {root} already holds a collection: add --resume to continue it, "
                            "or choose a new --out")
        old = read_saved(CollectConfig, saved).to_dict()
        new = cfg.to_dict()
        for key in RESUME_FIXED:
            if old.get(key) != new.get(key):
                raise MmdsError(f"--resume: option {key} was {old.get(key)!r} and is now {new.get(key)!r}; "
                                "resume with the original options")
        layout.clean_interrupted(root)
    done = {e["episode_index"] for e in layout.committed_episodes(root)} | set(layout.finished_staged(root))
    return [i for i in range(cfg.episodes) if i not in done]


def dataset_meta(cfg: CollectConfig, env) -> dict:
    """``meta/mmds.json`` of this collection (without its episodes)."""
    spec = env.describe()
    spec["lerobot_fps"] = lerobot_io.lerobot_fps(env.fps)
    spec["depth_encoding"] = lerobot_io.depth_encoding(env.depth_max)
    return layout.dataset_meta(spec, cfg.format, cfg.to_dict(), list(dataset_features(cfg, env)),
                               {"spec": cfg.policy, "noise": cfg.noise}, versions())


def _software_render_threads() -> None:
    """Rasterise in the rendering thread: for images this small, llvmpipe's helper threads cost more
    than they give (measured +15% frames/s with 1 worker, and workers stop competing for cores).
    Only before this process opens its first GL context; a user's ``LP_NUM_THREADS`` wins."""
    if not renderer.gl_context_opened:
        os.environ.setdefault("LP_NUM_THREADS", "0")


def collect(cfg: CollectConfig, progress=None) -> dict:
    """Record ``cfg.episodes`` episodes into ``cfg.out`` (resuming if asked); returns the summary."""
    cfg = cfg.check().resolved()
    notes = []
    if cfg.backend == "local" and cfg.workers > 1:
        n, note = perf.worker_cap(cfg.workers, WORKER_BYTES, "--workers")
        cfg, notes = (dataclasses.replace(cfg, workers=n), [note]) if note else (cfg, [])
    _software_render_threads()
    if cfg.backend == "local":
        warm_imports(cfg)  # Ray's workers import for themselves
    root = Path(cfg.out)
    t0 = time.perf_counter()
    probe = make_env(cfg)  # validates every env option before anything touches the disk
    make_policy(cfg.policy, probe.action_space, cfg.noise, env=probe)
    try:
        with _ray_connection(cfg), dataset_writer(root, "mmds collect"):
            return _record(cfg, root, probe, t0, progress) | {"notes": notes}
    finally:
        probe.close()


@contextlib.contextmanager
def _ray_connection(cfg: CollectConfig):
    """``--backend ray``: connect, and check that a recorder fits on some node, before anything is
    written (a missing cluster or an impossible request leaves no folder)."""
    if cfg.backend != "ray":
        yield None
        return
    with connected(cfg.ray_address, local_cpus=max(cfg.workers, int(cfg.ray_num_cpus * cfg.workers + 0.999))) as ray:
        check_fits(ray, cfg.ray_num_cpus, cfg.ray_num_gpus, "a recorder (--ray-num-cpus / --ray-num-gpus)")
        yield ray


def _record(cfg: CollectConfig, root: Path, probe, t0: float, progress) -> dict:
    """The locked part of :func:`collect`: prepare the folder, record, commit, summarise."""
    todo = _prepare(cfg, root)
    meta = dataset_meta(cfg, probe)
    single = cfg.backend == "local" and (cfg.workers == 1 or len(todo) == 1)
    if not single:
        probe.close()
    try:
        layout.staging_dir(root).mkdir(parents=True, exist_ok=True)
        # the dataset's metadata travels with the config: `mmds validate --repair` commits staged episodes with it
        fsio.write_json_atomic(layout.state_dir(root) / "collect.json",
                               {"config": cfg.to_dict(), "command": sys.argv, "versions": meta["versions"],
                                "dataset": meta})
        frames, nodes, times = 0, None, []  # times: (seconds since start, frames so far) per finished episode

        def on_episode(record):
            nonlocal frames
            frames += record["frames"]
            times.append((time.perf_counter() - t0, frames))

        if todo and single:
            rec = EpisodeRecorder(cfg, root, env=probe)
            for i in todo:
                on_episode(rec.record(i, progress))
        elif todo and cfg.backend == "ray":
            nodes = run_ray(cfg, root, todo, progress, on_episode)
        elif todo:
            run_parallel(cfg, root, todo, progress, on_episode)
        layout.commit(root, meta, "lerobot" in cfg.format, upto=cfg.episodes)
    except MmdsError:
        raise
    except Exception as exc:
        if isinstance(exc, OSError) or is_disk_full(exc):
            raise MmdsRuntimeError(os_error_message(exc, root)) from None
        raise
    episodes = layout.committed_episodes(root)
    return {"out": str(root.resolve()), "episodes": len(episodes), "new_episodes": len(todo),
            "frames": sum(e["frames"] for e in episodes), "new_frames": frames,
            "bytes": fsio.dir_size(root), "seconds": round(time.perf_counter() - t0, 2),
            "formats": list(cfg.format), **_pace(times, min(cfg.workers, len(todo))),
            **({"ray_nodes": nodes} if nodes else {})}


def _pace(times: list[tuple[float, int]], workers: int) -> dict:
    """Start-up (seconds to the first finished episode: imports, renderers, Ray's actors) and the
    steady rate once every worker has finished an episode (frames of the later episodes over their
    time), for the summary."""
    if not times:
        return {}
    out = {"startup_seconds": round(times[0][0], 2)}
    k = max(workers, 1) - 1
    if len(times) > k + 1 and times[-1][0] > times[k][0]:
        out["steady_fps"] = round((times[-1][1] - times[k][1]) / (times[-1][0] - times[k][0]), 1)
    return out
