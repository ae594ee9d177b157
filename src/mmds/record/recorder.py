"""One episode recorded into staging: an environment and a policy step, every frame goes to the
LeRobot writer, the MCAP writer and the raw-event sidecar, and the finished episode is staged
through :func:`mmds.datasets.layout.stage_episode` (whole or not at all)."""

from __future__ import annotations

import contextlib
import gc
from pathlib import Path

import numpy as np

from mmds import envs
from mmds.datasets import layout, lerobot_io
from mmds.datasets.episode_writer import FastEpisodeDataset
from mmds.datasets.features import lerobot_features, to_frame
from mmds.datasets.mcap_writer import EpisodeMcapWriter, joint_layout
from mmds.datasets.sidecar import write_events
from mmds.policies import make_policy, n_discrete
from mmds.record.config import CollectConfig


def make_env(cfg: CollectConfig):
    """The environment of ``cfg`` (its GL context opens on the first render)."""
    return envs.make_env(cfg.env, modalities=cfg.modalities, cameras=cfg.cameras, size=cfg.resolved().size,
                    condition=cfg.condition, seed=cfg.seed, action_repeat=cfg.action_repeat,
                    profile=cfg.profile, events=cfg.events, event_repr=cfg.event_repr,
                    event_subframes=cfg.event_subframes, occlusion=cfg.occlusion, env_options=dict(cfg.env_options))


def dataset_features(cfg: CollectConfig, env) -> dict:
    """The LeRobot features of ``cfg``'s dataset (``t_ns``: the frame's simulation time, ns)."""
    action_dim = 1 if n_discrete(env.action_space) else env.action_space.shape[0]  # a discrete action: its index
    feats = lerobot_features(env.spec_streams, action_dim, cfg.rgb_storage, cfg.event_tensor)
    feats["t_ns"] = {"dtype": "int64", "shape": (1,), "names": None}
    return feats


class EpisodeRecorder:
    """Runs and writes episodes for one worker (one environment, one renderer)."""

    def __init__(self, cfg: CollectConfig, root: Path, env=None):
        cfg = cfg.resolved()
        self.cfg, self.root = cfg, Path(root)
        self.env = env if env is not None else make_env(cfg)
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
        done = layout.staged_record(self.root, index)
        if done is not None:  # a re-run (Ray retried it) of an episode already staged whole
            return done
        with layout.stage_episode(self.root, index) as stage:
            lr = mc = None
            try:
                seed = self.cfg.seed + index
                first = self.env.reset(seed=seed)  # before the writers: the MCAP header describes the reset env
                self.policy.reset(seed)
                lr, mc = self._writers(stage.path, index)
                record = self._run(index, first, lr, mc, stage.path, progress)
            except BaseException:
                for cleanup in (mc.abort if mc else None, lr.abort if lr else None):
                    if cleanup:
                        with contextlib.suppress(Exception):
                            cleanup()
                lr = mc = cleanup = None  # lerobot flushes metadata when its objects are collected:
                gc.collect()  # let that happen before the staging step removes the folder
                raise
            return stage.finish(record)

    def _writers(self, folder: Path, index: int):
        """(LeRobot writer or None, MCAP writer or None) of episode ``index`` in ``folder``."""
        cfg, env = self.cfg, self.env
        name = layout.episode_name(index)
        lr = self._lerobot_writer(folder / "lerobot") if "lerobot" in cfg.format else None
        mc = EpisodeMcapWriter(folder / f"{name}.mcap", env.cameras, *self.joints,
                               {"episode_index": index, "seed": cfg.seed + index, "env": cfg.env,
                                "condition": cfg.condition, "fps": env.fps, "spec": env.describe()}) \
            if "mcap" in cfg.format else None
        return lr, mc

    def _run(self, index: int, first: tuple, lr, mc, folder: Path, progress) -> dict:
        """Step the episode from ``first`` (reset's (obs, info)), writing every frame; returns its
        record (without ``bytes``)."""
        cfg, env = self.cfg, self.env
        seed = cfg.seed + index
        obs, info = first
        raw = {c: [] for c in self.event_cams}
        t_first, frames = info["t_ns"], 0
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
            write_events(folder / "events" / f"{c}.parquet", raw[c])
        return {"episode_index": index, "seed": seed, "frames": frames, "t_ns_first": t_first,
                "t_ns_last": t_last, "event_cameras": self.event_cams, "mcap": mc is not None,
                "events": {c: int(sum(len(e) for e in raw[c])) for c in self.event_cams}}
