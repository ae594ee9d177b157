"""Committing staged episodes: mmds' fast merge vs lerobot's ``aggregate_datasets``, side by side.

Records N one-episode staging datasets (cartpole, RGB + depth + state, 84x84), then merges them
both ways (lerobot imported beforehand, so neither pays import time) and prints seconds, seconds
per episode and the ratio (medians of the rounds).

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_merge.py [--episodes 8] [--steps 50] [--rounds 3]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def main() -> None:
    import lerobot.datasets.aggregate  # noqa: F401
    import lerobot.datasets.compute_stats  # noqa: F401

    from mmds.datasets import layout
    from mmds.datasets.fast_merge import merge_episodes
    from mmds.datasets.lerobot_io import aggregate
    from mmds.record import CollectConfig
    from mmds.record.recorder import EpisodeRecorder

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_merge_"))
    try:
        cfg = CollectConfig(out=str(tmp / "st"), episodes=args.episodes, max_steps=args.steps,
                            modalities=("rgb", "depth", "state"))
        rec = EpisodeRecorder(cfg, tmp / "st")
        for i in range(args.episodes):
            rec.record(i)
        srcs = [p / "lerobot" for p in layout.finished_staged(tmp / "st").values()]
        times = {"aggregate_datasets": [], "fast_merge": []}
        for r in range(args.rounds):
            t = time.perf_counter()
            aggregate(srcs, tmp / f"agg{r}")
            times["aggregate_datasets"].append(time.perf_counter() - t)
            t = time.perf_counter()
            merge_episodes(None, srcs, tmp / f"fast{r}")
            times["fast_merge"].append(time.perf_counter() - t)
        med = {k: statistics.median(v) for k, v in times.items()}
        print(f"merge {args.episodes} one-episode datasets x {args.steps} frames, median of {args.rounds} rounds")
        for k, v in med.items():
            print(f"  {k:20s} {v:7.2f} s   {v / args.episodes:6.3f} s/episode")
        print(f"  speed-up = {med['aggregate_datasets'] / med['fast_merge']:.1f}x")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
