"""The built-in demo: record a short multi-modal cartpole episode set and show where it went.

Output folder::

    DIR/run.json                 resolved config, command line, versions, environment spec
    DIR/episodes/episode_000000.npz   every stream stacked over time (T, ...), plus actions,
                                 rewards, timestamps and the raw events with their frame index
    DIR/contact_sheet.png        all modalities of episode 0 at a few times
    DIR/summary.json             episodes, frames, bytes, seconds

Each episode file is written under a temporary name and renamed when complete, and
``summary.json`` is written last, so an interrupted demo never looks finished. (The
LeRobot v3 / MCAP writers of ``mmds collect`` supersede this format for real datasets.)
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mmds.errors import MmdsError
from mmds.versions import versions


@dataclass
class DemoConfig:
    """Options of :func:`run_demo` (the CLI's ``mmds demo`` options)."""

    out: str = "runs/demo"
    env: str = "dmc:cartpole-swingup"
    modalities: tuple[str, ...] = ("rgb", "depth", "segmentation", "events", "state")
    cameras: tuple[str, ...] = ("fixed",)
    size: int = 84
    episodes: int = 2
    max_steps: int = 50
    condition: str = "normal"
    seed: int = 0
    profile: str = "fast"
    events: str = "carla-default"
    extra: dict = field(default_factory=dict)


def _prepare_out(out: Path) -> None:
    if out.exists() and any(out.iterdir()):
        if not (out / "run.json").exists():
            raise MmdsError(f"output folder {out} exists and is not an mmds demo: choose an empty or new --out")
        for p in sorted(out.rglob("*"), reverse=True):  # a previous demo: replace it
            p.unlink() if p.is_file() else p.rmdir()
    (out / "episodes").mkdir(parents=True, exist_ok=True)


def _write_episode(path: Path, frames: list[dict], actions, rewards, times, raw: dict[str, list]) -> int:
    arrays = {k: np.stack([f[k] for f in frames]) for k in frames[0]}
    arrays["action"] = np.asarray(actions, dtype=np.float32)
    arrays["next.reward"] = np.asarray(rewards, dtype=np.float32)
    arrays["timestamp_ns"] = np.asarray(times, dtype=np.int64)
    for cam, per_frame in raw.items():
        arrays[f"events_raw.{cam}"] = np.concatenate(per_frame)
        arrays[f"events_raw.{cam}.frame_index"] = np.repeat(np.arange(len(per_frame)), [len(e) for e in per_frame])
    tmp = path.with_name(path.name + ".partial")
    with open(tmp, "wb") as fh:
        np.savez_compressed(fh, **arrays)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    return path.stat().st_size


def run_demo(cfg: DemoConfig, progress=None) -> dict:
    """Record ``cfg.episodes`` random-policy episodes of ``cfg.max_steps`` frames; returns the summary."""
    from mmds.envs import make_env
    from mmds.viz import contact_sheet

    if cfg.episodes < 1 or cfg.max_steps < 1:
        raise MmdsError("--episodes and --max-steps must be at least 1")
    out = Path(cfg.out)
    env = make_env(
        cfg.env,
        modalities=cfg.modalities,
        cameras=cfg.cameras,
        size=cfg.size,
        condition=cfg.condition,
        seed=cfg.seed,
        profile=cfg.profile,
        events=cfg.events,
    )
    _prepare_out(out)
    spec = env.describe()
    run = {
        "config": cfg.__dict__ | {"modalities": list(cfg.modalities), "cameras": list(cfg.cameras)},
        "command": sys.argv,
        "versions": versions(),
        "spec": spec,
    }
    (out / "run.json").write_text(json.dumps(run, indent=2, default=str))
    rng = np.random.default_rng(cfg.seed)
    t_start, total_bytes, total_frames = time.perf_counter(), 0, 0
    sheet = None
    for ep in range(cfg.episodes):
        obs, info = env.reset(seed=cfg.seed + ep)
        frames, actions, rewards, times = [], [], [], []
        raw = {c: [] for c in info["events"]}
        for _t in range(cfg.max_steps):
            action = rng.uniform(env.action_space.low, env.action_space.high).astype(np.float32)
            frames.append(obs)
            times.append(info["t_ns"])
            for c, e in info["events"].items():
                raw[c].append(e)
            obs, reward, terminated, truncated, info = env.step(action)
            actions.append(action)
            rewards.append(reward)
            total_frames += 1
            if progress:
                progress(1)
            if terminated or truncated:
                break
        total_bytes += _write_episode(out / "episodes" / f"episode_{ep:06d}.npz", frames, actions, rewards, times, raw)
        if ep == 0:
            picks = np.linspace(0, len(frames) - 1, num=min(6, len(frames))).astype(int)
            sheet = contact_sheet(
                [frames[i] for i in picks],
                env.spec_streams,
                out / "contact_sheet.png",
                times=[times[i] * 1e-9 for i in picks],
                title=f"{cfg.env} · {cfg.condition} · episode 0",
            )
    env.close()
    summary = {
        "out": str(out.resolve()),
        "episodes": cfg.episodes,
        "frames": total_frames,
        "bytes": total_bytes,
        "seconds": round(time.perf_counter() - t_start, 2),
        "contact_sheet": str(sheet.resolve()),
        "fps": env.fps,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
