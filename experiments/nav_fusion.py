"""Depth Matters' comparison on nav:pointgoal: RGB-D early fusion vs 4RGB, and early vs parallel vs late.

Arms (GoT-SAC, `mmds eval --env nav:pointgoal --encoder got`, the paper's Table 1 settings), each over
``--seeds`` seeds, then `mmds report` (success rate, SPL, collisions, return: mean ± std and IQM with 95%
stratified-bootstrap intervals, learning curves) into ``OUT/report``; a `state` reference (goal and
velocities only: what the task gives without seeing) and the expert's success on the evaluation
episodes frame the numbers:

* ``rgbd-early``: RGB-D, one frame, early fusion (the paper's proposal, Variant A);
* ``4rgb``: four stacked RGB frames, early fusion (Huang et al.'s GoT-SAC baseline);
* ``rgbd-parallel``, ``rgbd-late``: Variants B and C;
* ``gd``, ``4gd``, ``4rgbd`` with ``--arms all`` (the modality ablation).

The paper trains 500 episodes of up to 300 steps (150k steps) at 128 x 160, width 256, on a GPU. The
defaults here are what a 2-core CPU affords and say so in the output: a small arena, shorter episodes,
64 x 80 images (an 8 x 8 grid of 8 x 10 patches: 64 tokens, the paper's sequence length), transformer
width 128, batch 32, a few thousand steps. The GPU-scale command is

    MUJOCO_GL=egl .venv/bin/python experiments/nav_fusion.py --out runs/nav --size 160x128 --width 256 \\
        --frames 150000 --batch-size 128 --arena 14x8 --min-goal 6 --max-steps 300 --eval-every 15000 \\
        --eval-episodes 50 --device cuda

Re-running skips finished runs and resumes interrupted ones.

    MUJOCO_GL=egl .venv/bin/python experiments/nav_fusion.py --out runs/nav [--arms main|all] [--seeds 3] \\
        [--frames 3000] [--record docs/experiments/nav]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

#: arm -> (modalities, frame stack, fusion)
ARMS = {"rgbd-early": (("rgb", "depth"), 1, "early"), "4rgb": (("rgb",), 4, "early"),
        "rgbd-parallel": (("rgb", "depth"), 1, "parallel"), "rgbd-late": (("rgb", "depth"), 1, "late"),
        "gd": (("gray", "depth"), 1, "early"), "4gd": (("gray", "depth"), 4, "early"),
        "4rgbd": (("rgb", "depth"), 4, "early")}
MAIN = ("rgbd-early", "4rgb", "rgbd-parallel", "rgbd-late")


def _args():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/nav")
    ap.add_argument("--arms", default="main", help="main, all, or a comma-separated list of " + ", ".join(ARMS))
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--frames", type=int, default=3000)
    ap.add_argument("--eval-every", type=int, default=1500)
    ap.add_argument("--eval-episodes", type=int, default=10)
    ap.add_argument("--size", default="80x64", help="WxH, divisible by 8")
    ap.add_argument("--width", type=int, default=128, help="transformer width (the paper: 256)")
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--seed-steps", type=int, default=300)
    ap.add_argument("--arena", default="6x5")
    ap.add_argument("--obstacles", type=int, default=3)
    ap.add_argument("--min-goal", type=float, default=2.5)
    ap.add_argument("--max-steps", type=int, default=100)
    ap.add_argument("--device", default="auto")
    ap.add_argument("--record", default="", help="also copy the run records (no weights) here")
    return ap.parse_args()


def _env_options(args) -> dict:
    return {"arena": args.arena, "obstacles": args.obstacles, "min_goal_distance": args.min_goal,
            "max_steps": args.max_steps}


def _eval(args, out: Path, name: str, **kw) -> Path:
    from mmds.cli.common import image_size
    from mmds.finetune import EvalConfig, evaluate

    h, w = image_size(args.size)
    run = out / name
    cfg = EvalConfig(env="nav:pointgoal", size=(h, w), frames=args.frames, seeds=args.seeds,
                     eval_every=args.eval_every, eval_episodes=args.eval_episodes, device=args.device, out=str(run),
                     resume=run.exists(), eval_conditions=("normal", "layouts=test"), env_options=_env_options(args),
                     options={"batch_size": args.batch_size, "seed_steps": args.seed_steps}, **kw)
    t = time.perf_counter()
    s = evaluate(cfg)
    rows = [json.loads(x) for x in (run / f"seed_{s['seeds'][0]}" / "metrics.jsonl").read_text().splitlines()]
    last = {r["condition"]: r for r in rows}
    print(f"  {name:14} " + ", ".join(f"{c}: return {v:.1f}, success {last[c].get('success_rate', 0):.2f}"
                                      for c, v in s["final_return_mean"].items())
          + f" (seed {s['seeds'][0]}; {time.perf_counter() - t:.0f} s)", flush=True)
    return run


def expert_success(args, episodes: int) -> dict:
    """The expert on the evaluation episodes of seed 0 (the same start-goal pairs the agents face)."""
    import mmds
    from mmds.finetune.config import EVAL_SEED_OFFSET

    out = {}
    for cond in ("normal", "layouts=test"):
        env = mmds.make_env("nav:pointgoal", modalities=("state",), condition=cond, seed=EVAL_SEED_OFFSET,
                            **_env_options(args))
        wins, spl = [], []
        for j in range(episodes):
            env.reset(seed=EVAL_SEED_OFFSET + j)
            while True:
                _, _, term, trunc, info = env.step(env.expert_action())
                if term or trunc:
                    break
            wins.append(info["success"])
            spl.append(info["spl"])
        out[cond] = {"success_rate": sum(wins) / len(wins), "spl_mean": sum(spl) / len(spl)}
    return out


def main() -> None:
    from mmds.finetune.report import report

    args = _args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    arms = list(MAIN) if args.arms == "main" else list(ARMS) if args.arms == "all" else args.arms.split(",")
    print(f"scaled down: {args.size} images, width {args.width}, batch {args.batch_size}, {args.frames} frames, "
          f"arena {args.arena}, goals >= {args.min_goal} m, {args.max_steps}-step episodes", flush=True)
    t0 = time.perf_counter()
    runs = [_eval(args, out, "state", encoder="state")]
    for arm in arms:
        mods, stack, fusion = ARMS[arm]
        runs.append(_eval(args, out, arm, encoder="got", modalities=mods, frame_stack=stack, fusion=fusion,
                          mode="finetune", encoder_options={"width": args.width}))
    rep = report(runs, out / "report")
    expert = expert_success(args, args.eval_episodes)
    result = {"args": vars(args), "rows": rep["rows"], "expert": expert, "seconds": round(time.perf_counter() - t0)}
    (out / "nav.json").write_text(json.dumps(result, indent=2))
    print((out / "report" / "report.md").read_text())
    print("expert on the same evaluation episodes:", json.dumps(expert))
    if args.record:
        import shutil

        from method_claims import record  # noqa: PLC0415 - the sibling script (experiments/ is on sys.path)

        record(out, Path(args.record))
        shutil.copy2(out / "nav.json", Path(args.record) / "nav.json")
        for png in (out / "report").glob("*.png"):
            shutil.copy2(png, Path(args.record) / "report" / png.name)


if __name__ == "__main__":
    main()
