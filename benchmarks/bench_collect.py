"""End-to-end frames/s of ``mmds collect`` vs the naive path, side by side in one run.

Task: cartpole-swingup, RGB + depth + state, 84x84, fast profile, random policy, LeRobot output.

* naive: what a user writes today: dm_control ``physics.render`` for RGB and for depth (with the
  fast profile's model settings and render flags, so the images are the same), and a plain
  ``LeRobotDataset.create`` / ``add_frame`` / ``save_episode`` / ``finalize`` loop with default
  settings;
* mmds, 1 worker; mmds, 2 workers; mmds with ``--format lerobot,mcap``; and mmds, 1 worker
  restricted to one core (``sched_setaffinity``), the baseline for per-core worker scaling.

A worker's video-encoder threads run beside its main thread, so 1 unpinned worker already uses
more than one core: on a machine with C cores, 2 workers can be at most ``C / cores_used(1 worker)``
times faster than 1. Each variant prints the cores it used (CPU seconds per wall second,
worker processes included) so the scaling figure can be read against that ceiling.

Each variant runs in a fresh child process that imports everything first and times only the
collection (imports of torch + lerobot take ~10 s here and would swamp the figures). Rounds are
interleaved; medians are reported, plus bytes per frame of each output.

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_collect.py [--episodes 10] [--steps 100] [--rounds 3]

(10 episodes of 100 frames is ``mmds collect``'s default size.)
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def naive(out: Path, episodes: int, steps: int) -> dict:
    import numpy as np
    from dm_control import suite
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from mmds.envs.renderer import apply_profile_to_model, profile_render_flags

    t0 = time.perf_counter()
    env = suite.load("cartpole", "swingup", task_kwargs={"random": 0})
    apply_profile_to_model(env.physics, "fast")
    flags = profile_render_flags("fast")
    feats = {
        "observation.images.fixed": {"dtype": "video", "shape": (84, 84, 3), "names": ["height", "width", "channels"]},
        "observation.images.fixed_depth": {"dtype": "video", "shape": (84, 84, 1),
                                           "names": ["height", "width", "channels"], "info": {"is_depth_map": True}},
        "observation.state": {"dtype": "float32", "shape": (5,), "names": None},
        "action": {"dtype": "float32", "shape": (1,), "names": None},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
    }
    ds = LeRobotDataset.create("naive/cartpole", fps=12, features=feats, root=out)
    rng = np.random.default_rng(0)
    for _ in range(episodes):
        ts = env.reset()
        for t in range(steps):
            rgb = env.physics.render(84, 84, camera_id=0, render_flag_overrides=flags)
            depth = env.physics.render(84, 84, camera_id=0, depth=True)
            state = np.concatenate([v.ravel() for v in ts.observation.values()]).astype(np.float32)
            action = rng.uniform(-1, 1, 1).astype(np.float32)
            reward = 0.0
            for _ in range(8):
                ts = env.step(action)
                reward += ts.reward or 0.0
            ds.add_frame({"observation.images.fixed": rgb, "observation.images.fixed_depth": depth[..., None],
                          "observation.state": state, "action": action,
                          "next.reward": np.array([reward], np.float32),
                          "next.done": np.array([t == steps - 1]), "task": "cartpole-swingup"})
        ds.save_episode()
    ds.finalize()
    return {"seconds": time.perf_counter() - t0, "frames": episodes * steps}


def mmds_run(out: Path, episodes: int, steps: int, workers: int, formats: tuple[str, ...]) -> dict:
    from mmds.record import CollectConfig, collect

    cfg = CollectConfig(out=str(out), episodes=episodes, max_steps=steps, workers=workers, format=formats,
                        modalities=("rgb", "depth", "state"), size=84)
    t0 = time.perf_counter()
    summary = collect(cfg)
    return {"seconds": time.perf_counter() - t0, "frames": summary["frames"]}


def sizes(out: Path) -> dict:
    def size(*names):
        return sum(f.stat().st_size for n in names for f in (out / n).rglob("*") if f.is_file())

    return {"lerobot": size("data", "videos", "meta", "images"), "mcap": size("mcap")}


def child(args) -> None:
    """Run one variant after importing everything; print its timing as JSON."""
    import lerobot.datasets.lerobot_dataset  # noqa: F401  (import cost is not part of the measurement)

    import mmds.envs.dmc  # noqa: F401
    import mmds.record.driver  # noqa: F401
    from mmds.datasets.mcap_writer import typestore

    typestore()
    out = Path(args.out)
    cpu0 = os.times()
    if args.variant == "mmds_1w_1core":
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    if args.variant == "naive":
        r = naive(out, args.episodes, args.steps)
    else:
        workers, formats = {"mmds_1w": (1, ("lerobot",)), "mmds_2w": (2, ("lerobot",)),
                            "mmds_1w_mcap": (1, ("lerobot", "mcap")), "mmds_1w_1core": (1, ("lerobot",))}[args.variant]
        r = mmds_run(out, args.episodes, args.steps, workers, formats)
    cpu1 = os.times()
    cpu = sum(getattr(cpu1, k) - getattr(cpu0, k) for k in ("user", "system", "children_user", "children_system"))
    r["cores_used"] = cpu / r["seconds"]  # CPU seconds per wall second, worker processes included
    r.update(sizes(out))
    print("RESULT " + json.dumps(r))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--variants", default="naive,mmds_1w,mmds_2w,mmds_1w_mcap,mmds_1w_1core")
    ap.add_argument("--out", default="")
    ap.add_argument("--child", dest="variant", default="")
    args = ap.parse_args()
    if args.variant:
        child(args)
        return
    variants = args.variants.split(",")
    results: dict[str, list[dict]] = {v: [] for v in variants}
    tmp = Path(tempfile.mkdtemp(prefix="bench_collect_"))
    try:
        for r in range(args.rounds):
            for v in variants:
                out = tmp / f"{v}-{r}"
                p = subprocess.run([sys.executable, __file__, "--child", v, "--out", str(out), "--episodes",
                                    str(args.episodes), "--steps", str(args.steps)], capture_output=True, text=True)
                line = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
                if p.returncode or not line:
                    raise SystemExit(f"{v} failed:\n{p.stderr[-3000:]}")
                results[v].append(json.loads(line[0][7:]))
                shutil.rmtree(out, ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    fps = {v: statistics.median(x["frames"] / x["seconds"] for x in rs) for v, rs in results.items()}
    cores = {v: statistics.median(x["cores_used"] for x in rs) for v, rs in results.items()}
    print(f"cartpole-swingup RGB+depth+state 84x84, {args.episodes} episodes x {args.steps} frames, "
          f"median of {args.rounds} rounds, {platform.node()} ({os.cpu_count()} cpus)")
    for v in variants:
        r0 = results[v][0]
        print(f"  {v:14s} {fps[v]:8.1f} frames/s   {cores[v]:4.2f} cores   "
              f"lerobot {r0['lerobot'] / r0['frames']:8.0f} B/frame"
              + (f"   mcap {r0['mcap'] / r0['frames']:8.0f} B/frame" if r0["mcap"] else ""))

    def ratio(a: str, b: str) -> str:
        """Ratio of medians, and the median of per-round ratios (rounds are interleaved, so pairing
        them cancels the slow drifts of a shared machine)."""
        paired = statistics.median(x["frames"] / x["seconds"] / (y["frames"] / y["seconds"])
                                   for x, y in zip(results[a], results[b], strict=True))
        return f"{fps[a] / fps[b]:.2f} (paired {paired:.2f})"

    if "naive" in fps and "mmds_1w" in fps:
        print(f"  mmds 1 worker / naive       = {ratio('mmds_1w', 'naive')}  (goal >= 5)")
    if "mmds_2w" in fps and "mmds_1w" in fps:
        print(f"  mmds 2 workers / 1 worker   = {ratio('mmds_2w', 'mmds_1w')}  (goal >= 1.7; "
              f"{os.cpu_count()} cpus, 1 worker uses {cores['mmds_1w']:.2f} cores)")
    if "mmds_2w" in fps and "mmds_1w_1core" in fps:
        print(f"  2 workers (2 cores) / 1 worker pinned to 1 core = {ratio('mmds_2w', 'mmds_1w_1core')}")
    if "mmds_1w_mcap" in fps and "mmds_1w" in fps:
        print(f"  lerobot+mcap / lerobot      = {ratio('mmds_1w_mcap', 'mmds_1w')}  (goal >= 0.85, "
              "i.e. at most 15% slower)")
    if args.out:
        Path(args.out).write_text(json.dumps({"fps_median": fps, "cores_median": cores, "runs": results}, indent=2))


if __name__ == "__main__":
    main()
