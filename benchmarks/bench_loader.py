"""Training batches/s: mmds' decoded cache + BatchLoader vs LeRobotDataset + DataLoader, side by side.

Batch: 256 transitions of 3 stacked RGB + depth frames at 84x84 (o_t with frames t-2..t, o_t+1,
action, reward), from the same dataset (cartpole-swingup, 10 x 100 frames, recorded first with
``mmds collect``). The baseline is what a user writes today: ``LeRobotDataset`` with
``delta_timestamps`` (frames t-2, t-1, t, t+1 of both video streams) in a ``torch`` ``DataLoader``
with 2 workers, shuffled. Both are timed after a warm-up batch; the cache build is timed separately
(it happens once per dataset). Also reports the fraction of a training loop (conv4 encoders of DrQ's
size, forward + backward + Adam on each batch) spent waiting for the prefetching loader.

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_loader.py [--batches 20] [--lerobot-batches 3]
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, default=20)
    ap.add_argument("--lerobot-batches", type=int, default=4)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--train-steps", type=int, default=8, help="training steps for the data-wait figure")
    args = ap.parse_args()

    import torch

    from mmds.datasets.cache import build_cache, load_cache
    from mmds.datasets.lerobot_io import open_dataset
    from mmds.datasets.loader import BatchLoader, LoaderConfig
    from mmds.record import CollectConfig, collect

    tmp = Path(tempfile.mkdtemp(prefix="bench_loader_"))
    try:
        root = tmp / "ds"
        collect(CollectConfig(out=str(root), episodes=10, max_steps=100, modalities=("rgb", "depth", "state")))
        t = time.perf_counter()
        build_cache(root)
        cache_s = time.perf_counter() - t
        cache = load_cache(root)
        keys = cache.image_keys
        loader = BatchLoader(cache, LoaderConfig(batch_size=args.batch_size, frame_stack=3, kind="transition"))
        loader.sample()  # warm-up
        times = []
        for _ in range(args.batches):
            t = time.perf_counter()
            b = loader.sample()
            times.append(time.perf_counter() - t)
        assert b["obs"][keys[0]].shape == (args.batch_size, 9, 84, 84), b["obs"][keys[0]].shape
        mmds_bps = 1 / statistics.median(times)

        # prefetching under a real training step: conv4 encoders (DrQ size) forward + backward + Adam
        from mmds import encoders

        pl = BatchLoader(cache, LoaderConfig(batch_size=args.batch_size, frame_stack=3, kind="transition", seed=1))
        enc = encoders.build("conv4", {k: pl.channels(k) for k in keys}, pl.image_size)
        opt = torch.optim.Adam(enc.parameters(), lr=1e-4)
        it = iter(pl)
        next(it)
        waited, stepped = 0.0, 0.0
        t_all = time.perf_counter()
        for _ in range(args.train_steps):
            t = time.perf_counter()
            b = next(it)
            t1 = time.perf_counter()
            loss = (enc(b["obs"]) - enc(b["next_obs"]).detach()).pow(2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            waited += t1 - t
            stepped += time.perf_counter() - t1
        wait_frac = waited / (time.perf_counter() - t_all)
        step_ms = 1000 * stepped / args.train_steps

        ds = open_dataset(root)
        dt = 1 / ds.meta.fps
        delta = {k: [-2 * dt, -dt, 0.0, dt] for k in keys}
        delta.update({"action": [0.0], "next.reward": [0.0]})
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        from mmds.datasets.lerobot_io import REPO_ID

        ds = LeRobotDataset(REPO_ID, root=root, delta_timestamps=delta, video_backend="pyav")
        dl = torch.utils.data.DataLoader(ds, batch_size=args.batch_size, shuffle=True, num_workers=2,
                                         persistent_workers=True)
        def forever():
            while True:
                yield from dl

        it = forever()
        next(it)  # warm-up; then drain the 2 x prefetch_factor batches the workers prepared meanwhile
        lt = []
        for _ in range(4 + args.lerobot_batches):
            t = time.perf_counter()
            b = next(it)
            lt.append(time.perf_counter() - t)
        assert b[keys[0]].shape[:2] == (args.batch_size, 4), b[keys[0]].shape
        lerobot_bps = 1 / statistics.median(lt[4:])
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"batches of {args.batch_size} stacked (3) RGB+depth 84x84 transitions, {platform.node()} "
          f"({os.cpu_count()} cpus), medians")
    print(f"  mmds cache + BatchLoader        {mmds_bps:8.2f} batches/s  ({mmds_bps * args.batch_size:8.0f} samples/s)")
    print(f"  LeRobotDataset + DataLoader(2)  {lerobot_bps:8.3f} batches/s  ({lerobot_bps * args.batch_size:8.0f} "
          "samples/s)")
    print(f"  ratio                           {mmds_bps / lerobot_bps:8.1f}x  (goal >= 30)")
    print(f"  cache build (once)              {cache_s:8.2f} s for 1000 frames")
    print(f"  training loop (conv4 step {step_ms:.0f} ms): waiting for data {100 * wait_frac:.1f}% of the time")


if __name__ == "__main__":
    main()
