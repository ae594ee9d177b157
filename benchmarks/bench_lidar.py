"""LiDAR ray casting, rays/s side by side in one run: a plain Python loop of ``mj_ray`` (one call a beam),
one ``mj_multiRay`` call over every beam, and mmds' :class:`~mmds.sensors.lidar.Lidar` (a whole frame:
``mj_multiRay`` plus returns, intensities and points in the sensor frame), in the navigation scene
from a site on the robot. Goal (issue 24): a 64 x 1024 revolution (65,536 rays) must not dominate a step.

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_lidar.py [--channels 64] [--points 1024] [--rounds 5]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

import mujoco
import numpy as np

from mmds.sensors.lidar import Lidar, LidarConfig, beam_directions


def _nav_scene():
    import mmds

    env = mmds.make_env("nav:pointgoal", modalities=("state",), seed=0)
    env.reset(seed=0)
    physics = env._dmc.physics
    model, data = physics.model.ptr, physics.data.ptr
    site = physics.model.name2id("lidar", "site")  # on the robot's mast, 0.3 m up
    return env, model, data, int(model.site_bodyid[site]), site


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--channels", type=int, default=64)
    ap.add_argument("--points", type=int, default=1024, help="points per revolution per channel")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--loop-rays", type=int, default=4096, help="rays of the mj_ray loop per round (it is slow)")
    ap.add_argument("--out", default="")
    args = ap.parse_args()

    env, model, data, body, site = _nav_scene()
    cfg = LidarConfig(channels=args.channels, elevation=(-30.0, 10.0), points_per_revolution=args.points,
                      range_m=100.0, rotation_hz=10.0, distortion=False)
    lidar = Lidar(model, site, cfg, fps=10.0, substeps=1)
    n = cfg.rays_per_revolution
    rot = data.site_xmat[site].reshape(3, 3)
    world = np.ascontiguousarray(beam_directions(cfg).reshape(-1, 3) @ rot.T)
    origin = data.site_xpos[site].copy()
    geom, dist = np.empty(n, np.int32), np.empty(n)
    gid = np.array([-1], np.int32)

    def loop() -> float:
        t = time.perf_counter()
        for d in world[: args.loop_rays]:
            mujoco.mj_ray(model, data, origin, d, None, 1, body, gid)
        return args.loop_rays / (time.perf_counter() - t)

    def multi() -> float:
        t = time.perf_counter()
        mujoco.mj_multiRay(model, data, origin, world.reshape(-1), None, 1, body, geom, dist, None, n, 100.0)
        return n / (time.perf_counter() - t)

    def frame() -> float:
        t = time.perf_counter()
        lidar.scan(data)
        return n / (time.perf_counter() - t)

    arms = {"mj_ray loop": loop, "one mj_multiRay": multi, "mmds Lidar.scan": frame}
    rates: dict[str, list[float]] = {k: [] for k in arms}
    for _ in range(args.rounds):
        for k, f in arms.items():
            rates[k].append(f())
    med = {k: statistics.median(v) for k, v in rates.items()}
    print(f"{args.channels} x {args.points} = {n} rays in the nav scene, medians of {args.rounds} rounds "
          f"({platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, 1 process)")
    for k, v in med.items():
        print(f"  {k:18}: {v / 1e6:7.3f} M rays/s  ({n / v * 1e3:8.2f} ms a revolution)")
    print(f"  mmds / mj_ray loop: {med['mmds Lidar.scan'] / med['mj_ray loop']:.1f}x; "
          f"mmds / one mj_multiRay: {med['mmds Lidar.scan'] / med['one mj_multiRay']:.2f}x")
    if args.out:
        with open(args.out, "w") as fh:
            json.dump({"rays": n, "median_rays_per_s": med, "rounds": rates}, fh, indent=2)
    env.close()


if __name__ == "__main__":
    main()
