"""The evaluation phase of ``mmds eval``: lockstep episodes (one batched, folded encoder forward per
step, threads fitted to the batch) vs the sequential loop it replaced (one episode after another,
a batch of one, the parametrised encoder, torch's default threads), side by side in one process.

Both run ``--eval-episodes`` deterministic episodes of the same SAC agent on the same frozen
encoder (A2C's sagan, or conv4: random weights exported and loaded the way ``eval`` loads them;
the weights do not change the cost), the same task and seeds; rounds alternate old / new. Prints
the median seconds of one evaluation, frames/s and the ratio (goal: >= 5x at 10 episodes), and
how close the returns are.

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_eval_loop.py [--arch sagan] [--episodes 10] [--rounds 3]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arch", default="sagan", choices=["sagan", "conv4"])
    ap.add_argument("--env", default="dmc:cartpole-swingup")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--size", type=int, default=84)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", default="")
    args = ap.parse_args()

    from mmds import encoders
    from mmds.finetune.config import EvalConfig, resolved
    from mmds.finetune.seed_run import SeedRun
    from test_eval_lockstep import _sequential

    work = Path(tempfile.mkdtemp(prefix="bench-eval-loop-"))
    torch.manual_seed(0)
    streams = {"observation.images.fixed": 9}
    enc = encoders.build(args.arch, streams, (args.size, args.size))
    encoders.export(enc, work / "encoder", frame_stack=3, normalisation={"observation.images.fixed": {"kind": "rgb"}},
                    method="bench")
    cfg = resolved(EvalConfig(env=args.env, encoder=str(work / "encoder"), algo="sac", frames=1000, seeds=1,
                              eval_episodes=args.episodes, size=args.size, out=str(work / "run"),
                              options={"hidden": 1024}))
    run = SeedRun(cfg, 0, work / "run" / "seed_0", None)
    cond = cfg.eval_conditions[0]
    steps = args.episodes * (1000 // run.action_repeat)
    old_t, new_t, old_r, new_r = [], [], None, None
    run.evaluate(0)  # warm-up: the lockstep environments are made on first use, like a real run's first evaluation
    for k in range(args.rounds):
        t = time.perf_counter()
        old_r = _sequential(run, cond)
        old_t.append(time.perf_counter() - t)
        t = time.perf_counter()
        run.evaluate(k + 1)
        new_t.append(time.perf_counter() - t)
        print(f"round {k}: sequential {old_t[-1]:.2f} s, lockstep {new_t[-1]:.2f} s ({old_t[-1] / new_t[-1]:.2f}x)",
              flush=True)
    rows = [json.loads(x) for x in (work / "run" / "seed_0" / "metrics.jsonl").read_text().splitlines()]
    new_r = rows[-1]["return_mean"]
    mo, mn = statistics.median(old_t), statistics.median(new_t)
    result = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}",
        "arch": args.arch, "env": args.env, "episodes": args.episodes, "size": args.size, "steps": steps,
        "sequential_s": old_t, "lockstep_s": new_t, "ratio_of_medians": mo / mn,
        "paired_ratio_median": statistics.median(o / n for o, n in zip(old_t, new_t)),
        "sequential_steps_per_s": steps / mo, "lockstep_steps_per_s": steps / mn,
        "return_sequential": float(np.mean(old_r)), "return_lockstep": new_r,
    }
    print(f"evaluation of {args.episodes} episodes ({steps} agent steps, {args.arch} {args.size}x{args.size}): "
          f"sequential {mo:.2f} s ({steps / mo:.0f} steps/s), lockstep {mn:.2f} s ({steps / mn:.0f} steps/s): "
          f"{mo / mn:.2f}x (paired {result['paired_ratio_median']:.2f}x; goal >= 5x); returns "
          f"{result['return_sequential']:.3f} vs {new_r:.3f}")
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
