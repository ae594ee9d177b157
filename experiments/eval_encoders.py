"""The documented small experiment of docs/eval.md: pretrained encoders frozen vs scratch and state.

cartpole-swingup, RGB + depth at 84x84, a random-policy dataset (the one of
``experiments/probe_methods.py``, recorded there if missing); encoders ``a2c``, ``dmr``, ``ddm`` and
``random`` (conv4, pretrained with the same steps and batch) frozen, plus ``scratch`` (DrQ-style
fine-tuned conv4) and ``state``; SAC, ``--seeds`` seeds, evaluated on ``normal`` and the held-out
``midnight``; then ``mmds report`` of every run into ``OUT/report`` (table + curves).
Re-running skips finished runs (and resumes interrupted ones).

    MUJOCO_GL=egl .venv/bin/python experiments/eval_encoders.py --out runs/eval-experiment \
        [--pretrained runs/probe-check] [--frames 10000] [--seeds 3]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/eval-experiment")
    ap.add_argument("--pretrained", default="runs/probe-check", help="folder of experiments/probe_methods.py")
    ap.add_argument("--frames", type=int, default=10_000)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--eval-episodes", type=int, default=5)
    ap.add_argument("--batch-size", type=int, default=128)
    ap.add_argument("--hidden", type=int, default=256)
    ap.add_argument("--runs", default="state,a2c,dmr,ddm,random,scratch")
    args = ap.parse_args()

    from mmds.finetune import EvalConfig, evaluate
    from mmds.finetune.report import report

    pre = Path(args.pretrained)
    needed = [m for m in ("a2c", "dmr", "ddm", "random") if m in args.runs.split(",")]
    if not all((pre / m / "encoder" / "encoder.json").is_file() for m in needed):
        import subprocess
        import sys

        subprocess.run([sys.executable, str(Path(__file__).with_name("probe_methods.py")), "--out", str(pre),
                        "--methods", ",".join(needed)], check=True)
    out = Path(args.out)
    agent = {"batch_size": args.batch_size, "hidden": args.hidden, "seed_steps": 250}
    done = []
    for name in args.runs.split(","):
        encoder = str(pre / name / "encoder") if name in ("a2c", "dmr", "ddm", "random") else name
        run = out / name
        t = time.perf_counter()
        cfg = EvalConfig(encoder=encoder, mode="finetune" if name == "scratch" else "frozen",
                         env="dmc:cartpole-swingup", modalities=("rgb", "depth"),
                         eval_conditions=("normal", "midnight"),
                         frames=args.frames, seeds=args.seeds, eval_every=args.frames // 4,
                         eval_episodes=args.eval_episodes, out=str(run), resume=run.exists(), options=agent)
        s = evaluate(cfg)
        done.append(run)
        print(f"{name:8} final return " + ", ".join(f"{c} {v:.1f}" for c, v in s["final_return_mean"].items())
              + f"  ({time.perf_counter() - t:.0f} s)", flush=True)
    rep = report(done, out / "report")
    (out / "experiment.json").write_text(json.dumps({"args": vars(args), "rows": rep["rows"]}, indent=2))
    print((out / "report" / "report.md").read_text())


if __name__ == "__main__":
    main()
