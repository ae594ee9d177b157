"""Each command's start-up, before and after issue 23, side by side in one run.

Three variants, each the whole command as a user runs it (``python -m mmds ...``, wall time):

* ``before``: the baseline commit (default: main before issue 23) in a temporary git worktree,
  without bytecode for site-packages and mmds, as the old bootstrap installed it (uv writes no
  ``.pyc`` and ``PYTHONDONTWRITEBYTECODE`` stops Python from writing them): ``PYTHONPYCACHEPREFIX``
  points to a folder that holds the standard library's bytecode only (pyenv compiles it at install);
* ``after, no bytecode``: this checkout the same way (what the import paths alone saved);
* ``after``: this checkout with the bytecode ``scripts/bootstrap.sh`` now compiles at install.

Commands: ``--help``, ``envs``, ``info``, ``validate``, ``view`` on a small dataset recorded first;
``collect`` of one 1-frame episode (start-up to the first frame and its commit); ``eval`` of 8
frames of ``scratch`` with one evaluation episode (start-up, the first frame, two short evaluations).
Rounds alternate the variants; prints and writes the median of each.

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_startup.py [--baseline REV] [--rounds 2] [--json F]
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
import sysconfig
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BASELINE = "e385a40"  # main before issue 23 (bytecode at install, lockstep evaluation, torch-free readers)


def _commands(ds: Path, work: Path) -> dict[str, list[str]]:
    small = ["--env", "dmc:cartpole-swingup", "--size", "32", "--modalities", "rgb,depth"]
    return {
        "--help": ["--help"],
        "envs": ["envs"],
        "info": ["info", str(ds)],
        "validate": ["validate", str(ds)],
        "view": ["view", str(ds), "--out", str(work / "view")],
        "collect (1 frame)": ["collect", *small, "--episodes", "1", "--max-steps", "1", "--out", str(work / "c")],
        "eval (8 frames)": ["eval", "--encoder", "scratch", "--mode", "finetune", *small, "--frames", "8",
                            "--seeds", "1", "--eval-episodes", "1", "--eval-conditions", "normal",
                            "--out", str(work / "e")],
    }


def _run(src: Path, args: list[str], prefix: Path | None, work: Path) -> float:
    env = dict(os.environ, PYTHONPATH=str(src), MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"),
               PYTHONDONTWRITEBYTECODE="1")
    if prefix is not None:
        env["PYTHONPYCACHEPREFIX"] = str(prefix)
    for sub in ("view", "c", "e"):  # outputs of the last run
        shutil.rmtree(work / sub, ignore_errors=True)
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "mmds", *args], env=env, capture_output=True, text=True, timeout=900)
    if r.returncode:
        raise SystemExit(f"{src}: mmds {' '.join(args)}: exit {r.returncode}\n{r.stderr[-2000:]}")
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", default=BASELINE)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--json", default="", help="also write the results here")
    args = ap.parse_args()

    work = Path(tempfile.mkdtemp(prefix="bench-startup-"))
    base = work / "baseline"
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(base), args.baseline], check=True,
                   capture_output=True)
    try:
        prefix = work / "pycache-stdlib-only"  # the standard library's bytecode, nothing else
        subprocess.run([sys.executable, "-m", "compileall", "-q", "-j", "0", sysconfig.get_paths()["stdlib"]],
                       env=dict(os.environ, PYTHONPYCACHEPREFIX=str(prefix)), capture_output=True)
        subprocess.run([sys.executable, "-m", "compileall", "-q", str(ROOT / "src")], check=True, capture_output=True)
        ds = work / "ds"
        subprocess.run([sys.executable, "-m", "mmds", "collect", "--env", "dmc:cartpole-swingup", "--size", "64",
                        "--modalities", "rgb,depth,segmentation,events,state", "--episodes", "2", "--max-steps", "20",
                        "--out", str(ds)], check=True, capture_output=True, env=dict(os.environ, MUJOCO_GL="egl"))
        variants = {"before": (base / "src", prefix), "after, no bytecode": (ROOT / "src", prefix),
                    "after": (ROOT / "src", None)}
        commands = _commands(ds, work)
        times = {c: {v: [] for v in variants} for c in commands}
        for k in range(args.rounds):
            for name, cmd in commands.items():
                for v, (src, pre) in variants.items():
                    times[name][v].append(_run(src, cmd, pre, work))
                print(f"round {k} {name}: " + ", ".join(f"{v} {times[name][v][-1]:.2f} s" for v in variants),
                      flush=True)
        med = {c: {v: statistics.median(t) for v, t in row.items()} for c, row in times.items()}
        print(f"\n{'command':20} " + " ".join(f"{v:>20}" for v in variants) + "   before/after")
        for c, row in med.items():
            ratio = row["before"] / row["after"]
            print(f"{c:20} " + " ".join(f"{row[v]:18.2f} s" for v in variants) + f"   {ratio:.2f}x")
        if args.json:
            Path(args.json).write_text(json.dumps({
                "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs",
                "baseline": args.baseline, "rounds": args.rounds, "seconds": times, "median": med}, indent=2))
    finally:
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base)], capture_output=True)
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
