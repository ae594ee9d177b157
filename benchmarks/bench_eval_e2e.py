"""``mmds eval --frames 2000`` of a frozen encoder end to end, this checkout vs a baseline commit
(default: the last commit before issue 23's evaluation work), side by side in one run.

The baseline is checked out into a temporary git worktree and run with the same interpreter and
virtual environment (``PYTHONPATH`` to its ``src``); both get the same exported encoder (A2C's
sagan with random weights: the weights do not change the cost), task, seeds and options. Rounds
alternate baseline / current; prints the median wall time of each, the ratio (goal: >= 3x) and
the final returns.

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_eval_e2e.py [--baseline REV] [--rounds 2]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BASELINE = "e385a40"  # main before the lockstep evaluation, folded encoders and init-free loading


def _run(src: Path, args: list[str], out: Path) -> float:
    env = dict(os.environ, PYTHONPATH=str(src), MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "mmds", "eval", *args, "--out", str(out), "--json"], env=env,
                       capture_output=True, text=True, timeout=3600)
    if r.returncode:
        raise SystemExit(f"{src}: exit {r.returncode}\n{r.stderr[-2000:]}")
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", default=BASELINE)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--frames", default="2000")
    ap.add_argument("--env", default="dmc:cartpole-swingup")
    ap.add_argument("--out", default="")
    args = ap.parse_args()

    import torch

    from mmds import encoders

    work = Path(tempfile.mkdtemp(prefix="bench-eval-e2e-"))
    base = work / "baseline"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(base), args.baseline], check=True,
                   capture_output=True)
    try:  # both with bytecode (PYTHONDONTWRITEBYTECODE would make the baseline compile itself every run)
        for src in (base / "src", ROOT / "src"):
            subprocess.run([sys.executable, "-m", "compileall", "-q", str(src)], check=True, capture_output=True)
        torch.manual_seed(0)
        enc = encoders.build("sagan", {"observation.images.fixed": 9}, (84, 84))
        encoders.export(enc, work / "encoder", frame_stack=3, method="bench",
                        normalisation={"observation.images.fixed": {"kind": "rgb"}})
        cli = ["--encoder", str(work / "encoder"), "--mode", "frozen", "--frames", args.frames, "--seeds", "1",
               "--env", args.env, "--size", "84"]
        times: dict[str, list[float]] = {"baseline": [], "current": []}
        for k in range(args.rounds):
            for name, src in (("baseline", base / "src"), ("current", ROOT / "src")):
                times[name].append(_run(src, cli, work / f"{name}-{k}"))
                print(f"round {k} {name}: {times[name][-1]:.1f} s", flush=True)
        returns = {n: json.loads((work / f"{n}-0" / "summary.json").read_text())["final_return_mean"]
                   for n in times}
        mb, mc = statistics.median(times["baseline"]), statistics.median(times["current"])
        result = {"machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs",
                  "baseline": args.baseline, "command": "mmds eval " + " ".join(cli), "seconds": times,
                  "ratio_of_medians": mb / mc, "final_return_mean": returns}
        print(f"mmds eval --frames {args.frames} (frozen sagan, {args.env}): baseline {args.baseline} {mb:.1f} s, "
              f"current {mc:.1f} s: {mb / mc:.2f}x (goal >= 3x); final returns {returns}")
        if args.out:
            Path(args.out).write_text(json.dumps(result, indent=2))
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base)], capture_output=True)


if __name__ == "__main__":
    main()
