"""``mmds collect``: record episodes of a multi-modal task to LeRobot v3 and / or ROS 2 MCAP.

Episode ``i`` always uses seed ``seed + i`` (task, sensors, events, policy), so any number of
workers, and any resume, gives the same episodes. Each worker process owns one environment
(one renderer) and writes finished episodes into staging; the parent merges them in index
order (see :mod:`mmds.datasets.layout` for the crash-safe commit).
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import json
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mmds.datasets import layout, lerobot_io
from mmds.datasets.episode_writer import FastEpisodeDataset
from mmds.datasets.features import RGB_STORAGE, lerobot_features, to_frame
from mmds.datasets.local_workers import os_error_message, run_parallel, warm_imports
from mmds.datasets.sidecar import write_events
from mmds.datasets.writelock import dataset_writer
from mmds.errors import MmdsError, MmdsRuntimeError, is_disk_full
from mmds.versions import versions

FORMATS = ("lerobot", "mcap")
#: LeRobot writers: ``fast`` (:mod:`mmds.datasets.episode_writer`, same files) or lerobot's own
#: ``LeRobotDataset`` add_frame / save_episode (the reference; always used for PNG image storage).
WRITERS = ("fast", "lerobot")
#: Options that must match when resuming (the rest may change: episodes, workers, resume).
_RESUME_FIXED = ("env", "env_options", "modalities", "cameras", "size", "max_steps", "policy", "noise", "condition",
                 "seed", "format", "profile", "events", "event_repr", "event_tensor", "codec", "rgb_storage",
                 "action_repeat", "event_subframes", "occlusion")


@dataclass
class CollectConfig:
    """Options of ``mmds collect`` (same names on the command line and in ``--config`` files)."""

    env: str = "dmc:cartpole-swingup"
    modalities: tuple[str, ...] = ("rgb", "depth", "state")
    cameras: tuple[str, ...] | None = None
    size: int = 84
    episodes: int = 10
    max_steps: int = 100
    policy: str = "random"
    noise: float = 0.0
    condition: str = "normal"
    seed: int = 0
    format: tuple[str, ...] = ("lerobot",)
    workers: int = 1
    out: str = "data/cartpole"
    resume: bool = False
    profile: str = "fast"
    events: str = "carla-default"
    event_repr: str = "voxel"
    event_tensor: bool = False
    codec: str = "h264"
    rgb_storage: str = "video"
    writer: str = "fast"
    action_repeat: int | None = None
    event_subframes: bool = False
    occlusion: float | None = None
    env_options: dict = field(default_factory=dict)  # task options (nav: layouts, collision, actions, ...)
    backend: str = "local"  # local (processes on this machine) or ray (mmds.datasets.ray_collect)
    ray_address: str = ""  # ray: auto, HOST:PORT, or empty for a private local Ray
    ray_num_cpus: float = 1.0  # ray: CPUs per recorder actor
    ray_num_gpus: float = 0.0  # ray: GPUs per recorder actor (EGL rendering on it)
    ray_staging: str = "auto"  # ray: auto | shared (DIR on every node) | object-store
    extra: dict = field(default_factory=dict)

    def validate(self) -> CollectConfig:
        if self.episodes < 1 or self.max_steps < 1:
            raise MmdsError("--episodes and --max-steps must be at least 1")
        if self.workers < 1:
            raise MmdsError(f"--workers must be at least 1, got {self.workers}")
        from mmds.cluster import check_backend

        check_backend(self.backend)
        if self.backend == "ray":
            from mmds.cluster import require_ray
            from mmds.datasets.ray_collect import STAGING

            require_ray()
            if self.ray_staging not in STAGING:
                raise MmdsError(f"unknown --ray-staging {self.ray_staging!r}: choose auto, shared or object-store")
            if self.ray_num_cpus < 0 or self.ray_num_gpus < 0:
                raise MmdsError("--ray-num-cpus and --ray-num-gpus must be at least 0")
            from mmds.cluster import check_address

            check_address(self.ray_address)
        if self.codec not in lerobot_io.CODECS:
            raise MmdsError(f"unknown video codec {self.codec!r}: choose one of {', '.join(lerobot_io.CODECS)}")
        if self.rgb_storage not in RGB_STORAGE:
            raise MmdsError(f"unknown --rgb-storage {self.rgb_storage!r}: choose video or image")
        if self.writer not in WRITERS:
            raise MmdsError(f"unknown --writer {self.writer!r}: choose fast or lerobot")
        bad = [f for f in self.format if f not in FORMATS]
        if bad or not self.format:
            raise MmdsError(f"unknown --format {bad[0] if bad else ''!r}: choose lerobot, mcap or lerobot,mcap")
        return self

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("extra")
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


# ---- one episode ----------------------------------------------------------------------------
def _make_env(cfg: CollectConfig):
    from mmds.envs import make_env

    return make_env(cfg.env, modalities=cfg.modalities, cameras=cfg.cameras, size=cfg.size,
                    condition=cfg.condition, seed=cfg.seed, action_repeat=cfg.action_repeat,
                    profile=cfg.profile, events=cfg.events, event_repr=cfg.event_repr,
                    event_subframes=cfg.event_subframes, occlusion=cfg.occlusion, env_options=dict(cfg.env_options))


def dataset_features(cfg: CollectConfig, env) -> dict:
    from mmds.policies import n_discrete

    action_dim = 1 if n_discrete(env.action_space) else env.action_space.shape[0]  # a discrete action: its index
    feats = lerobot_features(env.spec_streams, action_dim, cfg.rgb_storage, cfg.event_tensor)
    feats["t_ns"] = {"dtype": "int64", "shape": (1,), "names": None}
    return feats


class EpisodeRecorder:
    """Runs and writes episodes for one worker (one environment, one renderer)."""

    def __init__(self, cfg: CollectConfig, root: Path, env=None):
        from mmds.datasets.mcap_writer import joint_layout
        from mmds.policies import make_policy

        self.cfg, self.root = cfg, Path(root)
        self.env = env if env is not None else _make_env(cfg)
        self.policy = make_policy(cfg.policy, self.env.action_space, cfg.noise, env=self.env)
        self.features = dataset_features(cfg, self.env)
        self.task = self.env.env_id.split(":", 1)[1]
        self.joints = joint_layout(self.env.physics)
        self.event_cams = [c.name for c in self.env.cameras] if "events" in self.env.modalities else []

    def _lerobot_writer(self, root: Path):
        cls = FastEpisodeDataset if self.cfg.writer == "fast" and self.cfg.rgb_storage == "video" \
            else lerobot_io.EpisodeDataset
        return cls(root, self.env.fps, self.features, self.cfg.codec, self.env.depth_max, self.cfg.max_steps)

    def record(self, index: int, progress=None) -> dict:
        """Record episode ``index`` into staging; returns its episode record."""
        from mmds.datasets.mcap_writer import EpisodeMcapWriter

        cfg, env = self.cfg, self.env
        name = layout.episode_name(index)
        final = layout.staging_dir(self.root) / name
        if (final / "episode.json").is_file():  # a re-run (Ray retried it) of an episode already staged whole
            return json.loads((final / "episode.json").read_text())
        partial = final.with_name(name + ".partial")
        shutil.rmtree(partial, ignore_errors=True)
        partial.mkdir(parents=True)
        seed = cfg.seed + index
        obs, info = env.reset(seed=seed)
        self.policy.reset(seed)
        lr = self._lerobot_writer(partial / "lerobot") if "lerobot" in cfg.format else None
        mc = EpisodeMcapWriter(partial / f"{name}.mcap", env.cameras, *self.joints,
                               {"episode_index": index, "seed": seed, "env": cfg.env, "condition": cfg.condition,
                                "fps": env.fps, "spec": env.describe()}) if "mcap" in cfg.format else None
        raw = {c: [] for c in self.event_cams}
        t_first, frames = info["t_ns"], 0
        try:
            for t in range(cfg.max_steps):
                action = self.policy.act(obs)
                ext = {c.name: env.camera_extrinsics(c.name) for c in env.cameras if c.id >= 0} if mc else {}
                nobs, reward, terminated, truncated, ninfo = env.step(action)
                done = terminated or truncated or t == cfg.max_steps - 1
                if lr:
                    frame = to_frame(obs, action, reward, done, self.features, self.task)
                    frame["t_ns"] = np.array([info["t_ns"]], np.int64)
                    lr.add(frame)
                if mc:
                    mc.write_frame(obs, info["events"], action, reward, info["t_ns"], ext)
                for c in self.event_cams:
                    raw[c].append(info["events"][c])
                frames += 1
                t_last = info["t_ns"]
                obs, info = nobs, ninfo
                if progress:
                    progress(1)
                if terminated or truncated:
                    break
            if lr:
                lr.close()
            if mc:
                mc.close()
            for c in self.event_cams:
                write_events(partial / "events" / f"{c}.parquet", raw[c])
            record = {"episode_index": index, "seed": seed, "frames": frames, "t_ns_first": t_first,
                      "t_ns_last": t_last, "event_cameras": self.event_cams, "mcap": mc is not None,
                      "events": {c: int(sum(len(e) for e in raw[c])) for c in self.event_cams},
                      "bytes": lerobot_io.dir_size(partial)}
            layout.write_json_atomic(partial / "episode.json", record)
            lerobot_io.fsync_tree(partial)
            os.replace(partial, final)
            return record
        except BaseException:
            for cleanup in (mc.abort if mc else None, lr.abort if lr else None):
                if cleanup:
                    with contextlib.suppress(Exception):
                        cleanup()
            lr = mc = cleanup = None  # lerobot flushes metadata when its objects are collected:
            gc.collect()  # let that happen before the folder goes
            shutil.rmtree(partial, ignore_errors=True)
            raise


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
        old = json.loads(saved.read_text())["config"]
        new = cfg.to_dict()
        for key in _RESUME_FIXED:
            if old.get(key) != new.get(key):
                raise MmdsError(f"--resume: option {key} was {old.get(key)!r} and is now {new.get(key)!r}; "
                                "resume with the original options")
        layout.clean_interrupted(root)
    done = {e["episode_index"] for e in layout.committed_episodes(root)} | set(layout.finished_staged(root))
    return [i for i in range(cfg.episodes) if i not in done]


def _dataset_meta(cfg: CollectConfig, env) -> dict:
    spec = env.describe()
    spec["lerobot_fps"] = lerobot_io.lerobot_fps(env.fps)
    spec["depth_encoding"] = lerobot_io.depth_encoding(env.depth_max)
    return {"format": "mmds-dataset/1", "spec": spec, "formats": list(cfg.format), "config": cfg.to_dict(),
            "policy": {"spec": cfg.policy, "noise": cfg.noise}, "command": sys.argv, "versions": versions(),
            "features": sorted(dataset_features(cfg, env))}


def _software_render_threads() -> None:
    """Rasterise in the rendering thread: for images this small, llvmpipe's helper threads cost more
    than they give (measured +15% frames/s with 1 worker, and workers stop competing for cores).
    Only before this process opens its first GL context; a user's ``LP_NUM_THREADS`` wins."""
    from mmds.envs import renderer

    if not renderer.gl_context_opened:
        os.environ.setdefault("LP_NUM_THREADS", "0")


def collect(cfg: CollectConfig, progress=None) -> dict:
    """Record ``cfg.episodes`` episodes into ``cfg.out`` (resuming if asked); returns the summary."""
    cfg.validate()
    _software_render_threads()
    if cfg.backend == "local":
        warm_imports(cfg)  # Ray's workers import for themselves
    root = Path(cfg.out)
    t0 = time.perf_counter()
    probe = _make_env(cfg)  # validates every env option before anything touches the disk
    from mmds.policies import make_policy

    make_policy(cfg.policy, probe.action_space, cfg.noise, env=probe)
    try:
        with _ray_connection(cfg), dataset_writer(root, "mmds collect"):
            return _record(cfg, root, probe, t0, progress)
    finally:
        probe.close()


@contextlib.contextmanager
def _ray_connection(cfg: CollectConfig):
    """``--backend ray``: connect, and check that a recorder fits on some node, before anything is
    written (a missing cluster or an impossible request leaves no folder)."""
    if cfg.backend != "ray":
        yield None
        return
    from mmds.cluster import check_fits, connected

    with connected(cfg.ray_address, local_cpus=max(cfg.workers, int(cfg.ray_num_cpus * cfg.workers + 0.999))) as ray:
        check_fits(ray, cfg.ray_num_cpus, cfg.ray_num_gpus, "a recorder (--ray-num-cpus / --ray-num-gpus)")
        yield ray


def _record(cfg: CollectConfig, root: Path, probe, t0: float, progress) -> dict:
    """The locked part of :func:`collect`: prepare the folder, record, commit, summarise."""
    todo = _prepare(cfg, root)
    meta = _dataset_meta(cfg, probe)
    single = cfg.backend == "local" and (cfg.workers == 1 or len(todo) == 1)
    if not single:
        probe.close()
    try:
        layout.staging_dir(root).mkdir(parents=True, exist_ok=True)
        layout.write_json_atomic(layout.state_dir(root) / "collect.json",
                                 {"config": cfg.to_dict(), "command": sys.argv, "versions": meta["versions"]})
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
            from mmds.datasets.ray_collect import run_ray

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
            "bytes": lerobot_io.dir_size(root), "seconds": round(time.perf_counter() - t0, 2),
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
