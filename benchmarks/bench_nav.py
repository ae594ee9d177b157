"""nav:pointgoal steps per second at 128 x 160 RGB-D, side by side in one run.

(a) baseline: the same scene stepped through its dm_control environment and rendered the naive way,
    ``physics.render()`` for RGB and ``physics.render(depth=True)`` for depth at 128 x 160, as the scene
    compiles (MuJoCo's default 4x multisampling): what a user of dm_control writes;
(a') the same naive calls with the fast profile's model settings (``offsamples = 0``, shadows and
    reflections off for RGB): what is left once the profile is matched;
(b) mmds: ``env.step`` of :class:`mmds.envs.nav.env.NavEnv` (RGB + depth, one-pass render, collision
    and goal bookkeeping, metrics, the goal stream);
(c) (b) with every modality (segmentation pass and events too);
(d) the bare one-pass RGB-D render of (b)'s environment alone (its renderer on the current state): the
    floor of a step. Goal (issue 23): (b)'s step within 1.2x of (d).

Rounds are interleaved and medians reported (these machines are noisy). Goal: (b)/(a) >= 10; (b)/(a')
shows the part that is the one-pass renderer and bookkeeping alone.

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_nav.py [--rounds 5] [--steps 200] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

import mmds  # noqa: E402
from mmds.envs.renderer import apply_profile_to_model, profile_render_flags  # noqa: E402

H, W = 128, 160
ACTION = np.array([0.6, 0.4], np.float32)  # a slow arc: no early collision


def _reset_if_done(env, ts_last: bool):
    if ts_last:
        env.reset()


def baseline_loop(profile: str | None):
    from mmds.envs.nav.options import NavOptions
    from mmds.envs.nav.task import load

    env = load(NavOptions(), seed=0)
    physics = env.physics
    if profile:
        apply_profile_to_model(physics, profile)
    physics.model.vis.global_.offwidth, physics.model.vis.global_.offheight = W, H
    env.reset()
    overrides = profile_render_flags(profile) if profile else None

    def step():
        ts = env.step(ACTION)
        rgb = physics.render(H, W, camera_id="head", render_flag_overrides=overrides)
        depth = physics.render(H, W, camera_id="head", depth=True)
        _reset_if_done(env, ts.last())
        return rgb, depth

    return step


def mmds_loop(modalities: tuple[str, ...]):
    env = mmds.make_env("nav:pointgoal", modalities=modalities, size=(H, W), seed=0)
    env.reset(seed=0)

    def step():
        _, _, term, trunc, _ = env.step(ACTION)
        if term or trunc:
            env.reset()

    return step


def render_loop():
    """(d): the one-pass RGB + depth render of an mmds nav environment, nothing else."""
    env = mmds.make_env("nav:pointgoal", modalities=("rgb", "depth", "state"), size=(H, W), seed=0)
    env.reset(seed=0)
    renderer, cam = env._observer.renderer, env.cameras[0].id

    def step():
        renderer.render(cam, rgb=True, depth=True)

    return step


def sps(step, n: int) -> float:
    step()
    t = time.perf_counter()
    for _ in range(n):
        step()
    return n / (time.perf_counter() - t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    loops = {"a_physics_render_x2": baseline_loop(None), "a2_physics_render_x2_fast": baseline_loop("fast"),
             "b_mmds_rgbd": mmds_loop(("rgb", "depth", "state")),
             "c_mmds_all": mmds_loop(("rgb", "depth", "segmentation", "events", "state")),
             "d_bare_render": render_loop()}
    samples = {k: [] for k in loops}
    for _ in range(args.rounds):
        for k, f in loops.items():
            samples[k].append(sps(f, args.steps))
    med = {k: statistics.median(v) for k, v in samples.items()}
    ratio = med["b_mmds_rgbd"] / med["a_physics_render_x2"]
    print(f"nav:pointgoal {W}x{H} RGB-D, median of {args.rounds} rounds x {args.steps} steps "
          f"({platform.processor() or platform.machine()}, {os.cpu_count()} CPUs)")
    print(f"  (a) physics.render x2        : {med['a_physics_render_x2']:8.1f} steps/s")
    print(f"  (a') same, fast profile      : {med['a2_physics_render_x2_fast']:8.1f} steps/s")
    print(f"  (b) mmds env.step RGB-D      : {med['b_mmds_rgbd']:8.1f} steps/s")
    print(f"  (c) mmds, every modality     : {med['c_mmds_all']:8.1f} steps/s")
    print(f"  (d) bare one-pass render     : {med['d_bare_render']:8.1f} renders/s")
    floor = med["d_bare_render"] / med["b_mmds_rgbd"]
    print(f"  (b)'s step / (d)'s render = {floor:.2f}x  (goal <= 1.2x)")
    print(f"  (b)/(a) = {ratio:.2f}  (goal >= 10);  (b)/(a') = "
          f"{med['b_mmds_rgbd'] / med['a2_physics_render_x2_fast']:.2f}")
    if args.out:
        with open(args.out, "w") as fh:
            json.dump({"machine": f"{platform.node()} cpus={os.cpu_count()}", "median_steps_per_s": med,
                       "samples": samples, "b_over_a": ratio, "b_step_over_d_render": floor,
                       "b_over_a_fast": med["b_mmds_rgbd"] / med["a2_physics_render_x2_fast"]}, fh, indent=2)


if __name__ == "__main__":
    main()
