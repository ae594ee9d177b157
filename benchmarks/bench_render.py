"""Frames per second of an RGB + depth observation loop, side by side in one run.

(a) baseline: what users and the seed code do, ``physics.render()`` for RGB and
    ``physics.render(depth=True)`` for depth; in the fast profile with the same model quality
    settings (``offsamples = 0``) and the same render-flag overrides where it accepts them
    (RGB only: dm_control refuses overrides for depth);
(b) mmds: ``env.step`` of the multi-modal environment (action repeat 1, RGB + depth);
(c) limit: the bare one-pass loop, ``mjv_updateScene`` + ``mjr_render`` + ``mjr_readPixels``.

Every loop advances the same dm_control environment one control step per frame, so the
only difference is how the observation is rendered. Rounds are interleaved and medians
reported (these machines are noisy). Also: the cost of adding events to (b).

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_render.py [--size 84] [--rounds 5] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from dm_control import suite  # noqa: E402

import mmds  # noqa: E402
from mmds.envs.renderer import apply_profile_to_model, profile_render_flags  # noqa: E402


def baseline_loop(profile: str, size: int):
    env = suite.load("cartpole", "swingup", task_kwargs={"random": 0})
    apply_profile_to_model(env.physics, profile)
    env.reset()
    overrides = profile_render_flags(profile) or None
    act = np.zeros(1)

    def frame():
        env.step(act)
        rgb = env.physics.render(size, size, camera_id=0, render_flag_overrides=overrides)
        depth = env.physics.render(size, size, camera_id=0, depth=True)
        return rgb, depth

    return frame


def mmds_loop(profile: str, size: int, modalities: str):
    env = mmds.make_env("dmc:cartpole-swingup", modalities=modalities, size=size, profile=profile, action_repeat=1)
    env.reset(seed=0)
    act = np.zeros(1, np.float32)
    return lambda: env.step(act)


def limit_loop(profile: str, size: int):
    env = suite.load("cartpole", "swingup", task_kwargs={"random": 0})
    physics = env.physics
    apply_profile_to_model(physics, profile)
    env.reset()
    model = physics.model
    scene = mujoco.MjvScene(model.ptr, maxgeom=1000)
    for flag, value in profile_render_flags(profile).items():
        scene.flags[flag] = value
    opt, pert, cam = mujoco.MjvOption(), mujoco.MjvPerturb(), mujoco.MjvCamera()
    cam.type, cam.fixedcamid = mujoco.mjtCamera.mjCAMERA_FIXED, 0
    rect = mujoco.MjrRect(0, 0, size, size)
    rgb, depth = np.empty((size, size, 3), np.uint8), np.empty((size, size), np.float32)
    ctx = physics.contexts.mujoco.ptr
    with physics.contexts.gl.make_current() as gl:
        gl.call(mujoco.mjr_setBuffer, mujoco.mjtFramebuffer.mjFB_OFFSCREEN, ctx)
    act = np.zeros(1)

    def frame():
        env.step(act)
        with physics.contexts.gl.make_current():
            mujoco.mjv_updateScene(model.ptr, physics.data.ptr, opt, pert, cam, mujoco.mjtCatBit.mjCAT_ALL, scene)
            mujoco.mjr_render(rect, scene, ctx)
            mujoco.mjr_readPixels(rgb, depth, rect, ctx)

    return frame


def fps(frame, n: int) -> float:
    frame()  # warm-up
    t = time.perf_counter()
    for _ in range(n):
        frame()
    return n / (time.perf_counter() - t)


def run(profile: str, size: int, rounds: int, n: int) -> dict:
    loops = {
        "a_physics_render": baseline_loop(profile, size),
        "b_mmds": mmds_loop(profile, size, "rgb,depth"),
        "c_limit": limit_loop(profile, size),
        "b_mmds_with_events": mmds_loop(profile, size, "rgb,depth,events"),
    }
    samples = {k: [] for k in loops}
    for _ in range(rounds):
        for k, f in loops.items():
            samples[k].append(fps(f, n))
    med = {k: statistics.median(v) for k, v in samples.items()}
    return {
        "fps_median": med,
        "fps_samples": samples,
        "b_over_a": med["b_mmds"] / med["a_physics_render"],
        "b_over_c": med["b_mmds"] / med["c_limit"],
        "events_slowdown": 1.0 - med["b_mmds_with_events"] / med["b_mmds"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=84)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--frames-fast", type=int, default=400)
    ap.add_argument("--frames-standard", type=int, default=40)
    ap.add_argument("--out", default="")
    args = ap.parse_args()
    results = {"machine": f"{platform.node()} {platform.processor()} cpus={os.cpu_count()}",
               "size": args.size, "LP_NUM_THREADS": os.environ.get("LP_NUM_THREADS", "(unset)")}
    goals = {"fast": 10.0, "standard": 1.8}
    for profile, n in (("fast", args.frames_fast), ("standard", args.frames_standard)):
        r = run(profile, args.size, args.rounds, n)
        results[profile] = r
        m = r["fps_median"]
        print(f"[{profile}] {args.size}x{args.size} RGB+depth, median of {args.rounds} rounds x {n} frames")
        print(f"  (a) physics.render x2 : {m['a_physics_render']:8.1f} frames/s")
        print(f"  (b) mmds env.step     : {m['b_mmds']:8.1f} frames/s")
        print(f"  (c) bare one-pass     : {m['c_limit']:8.1f} frames/s")
        print(f"  (b)+events            : {m['b_mmds_with_events']:8.1f} frames/s")
        print(f"  (b)/(a) = {r['b_over_a']:.2f}  (goal >= {goals[profile]})")
        print(f"  (b)/(c) = {r['b_over_c']:.2f}  (goal >= 0.8)")
        print(f"  events cost = {100 * r['events_slowdown']:.1f}% slower  (goal <= 25%)")
    if args.out:
        with open(args.out, "w") as fh:
            json.dump(results, fh, indent=2)


if __name__ == "__main__":
    main()
