"""Ray's overhead, side by side in one run: ``collect --backend ray --workers 2`` vs ``--backend local
--workers 2`` on this machine, and the scheduling overhead of ``mmds sweep --backend ray`` per run.

The Ray side runs on a real one-node cluster (2 CPUs) in a private network namespace, loopback only
(tests/loopback_ray.py; root and util-linux's unshare needed). Every figure is a median over rounds,
rounds interleaved.

* collection: cartpole-swingup, RGB + depth + state, 84x84, LeRobot output. Each command runs as a
  user runs it (``python -m mmds collect``), for N and for 2N episodes. The marginal rate
  ``N x steps / (t(2N) - t(N))`` is the steady-state frames/s with start-up (imports, Ray's actors:
  a fresh Python importing torch + lerobot per actor) cancelled out; the whole-command rate at 2N is
  printed too. Goal: Ray's marginal rate >= 0.9x the local one.
* sweep: K tiny runs (state encoder, a few hundred frames, 1 seed each) with 2 CPUs per task, so
  tasks run one at a time on the 2-CPU node. Overhead per run = (the sweep's wall time - the time
  the jobs spent working, as each measured it) / K, for the local and the Ray backend. Goal: Ray's
  < 2 s per run.

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_ray.py [--episodes 8] [--steps 100] [--rounds 3] [--runs 6]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from loopback_ray import LoopbackCluster, unavailable  # noqa: E402

COLLECT = ["collect", "--env", "dmc:cartpole-swingup", "--modalities", "rgb,depth,state", "--size", "84",
           "--workers", "2"]


def _collect(cluster, backend: str, out: Path, episodes: int, steps: int) -> float:
    args = [*COLLECT, "--episodes", str(episodes), "--max-steps", str(steps), "--out", str(out)]
    if backend == "ray":
        args += ["--backend", "ray", "--ray-address", cluster.address]
    t = time.perf_counter()
    r = cluster.mmds(*args)  # both in the namespace: the same process start-up
    dt = time.perf_counter() - t
    if r.returncode != 0:
        raise SystemExit(f"{backend} collect failed: {r.stderr[-2000:]}")
    shutil.rmtree(out, ignore_errors=True)
    return dt


def _sweep(cluster, backend: str, tmp: Path, runs: int, frames: int) -> dict:
    f = tmp / "sweep.yaml"
    f.write_text(f"seeds: 1\nresources: {{cpus: 2}}\n"
                 f"defaults: {{env: 'dmc:cartpole-balance', frames: {frames}, eval_every: {frames}, eval_episodes: 1,"
                 f" options: {{batch_size: 16, hidden: 32, seed_steps: 50}}}}\n"
                 f"grid: {{seed: [{', '.join(str(i) for i in range(runs))}]}}\n")
    out = tmp / f"sweep-{backend}"
    args = ["sweep", str(f), "--out", str(out), "--json"]
    if backend == "ray":
        args += ["--backend", "ray", "--ray-address", cluster.address]
    t = time.perf_counter()
    r = cluster.mmds(*args)
    wall = time.perf_counter() - t
    if r.returncode != 0:
        raise SystemExit(f"{backend} sweep failed: {r.stderr[-2000:]}")
    s = json.loads(r.stdout)
    work = sum(v.get("seconds", 0) for k, v in s["jobs"].items() if k.startswith("seed:"))
    shutil.rmtree(out, ignore_errors=True)
    return {"wall": wall, "sweep_seconds": s["seconds"], "work": work,
            "overhead_per_run": (s["seconds"] - work) / runs}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--runs", type=int, default=6)
    ap.add_argument("--sweep-frames", type=int, default=300)
    args = ap.parse_args()
    why = unavailable()
    if why:
        raise SystemExit(f"bench_ray: {why}")
    n, steps = args.episodes, args.steps
    times = {(b, k): [] for b in ("local", "ray") for k in (n, 2 * n)}
    sweeps = {"local": [], "ray": []}
    with tempfile.TemporaryDirectory() as d, LoopbackCluster(head_cpus=2, node_cpus=0) as cluster:
        tmp = Path(d)
        for r in range(args.rounds):
            for b in ("local", "ray"):
                for k in (n, 2 * n):
                    times[(b, k)].append(_collect(cluster, b, tmp / f"{b}-{k}-{r}", k, steps))
                sweeps[b].append(_sweep(cluster, b, tmp, args.runs, args.sweep_frames))
            print(f"round {r + 1}/{args.rounds} done", flush=True)
    med = {key: statistics.median(v) for key, v in times.items()}
    marginal = {b: n * steps / max(med[(b, 2 * n)] - med[(b, n)], 1e-9) for b in ("local", "ray")}
    whole = {b: 2 * n * steps / med[(b, 2 * n)] for b in ("local", "ray")}
    over = {b: statistics.median(x["overhead_per_run"] for x in sweeps[b]) for b in sweeps}
    print(f"{platform.node()}: {os.cpu_count()} CPUs; cartpole-swingup RGB+depth+state 84x84, --workers 2, "
          f"{n} / {2 * n} episodes x {steps} frames, medians of {args.rounds} rounds")
    for b in ("local", "ray"):
        print(f"  {b:5}: {med[(b, n)]:6.1f} s / {med[(b, 2 * n)]:6.1f} s per command; marginal "
              f"{marginal[b]:6.1f} frames/s, whole command {whole[b]:6.1f} frames/s")
    ratio = marginal["ray"] / marginal["local"]
    print(f"  ray / local, marginal (steady state): {ratio:.2f}x (goal >= 0.9: {'met' if ratio >= 0.9 else 'NOT met'})"
          f"; whole command at {2 * n} episodes: {whole['ray'] / whole['local']:.2f}x")
    print(f"sweep: {args.runs} runs x 1 seed, {args.sweep_frames} frames each, one task at a time")
    for b in ("local", "ray"):
        w = statistics.median(x["sweep_seconds"] for x in sweeps[b])
        k = statistics.median(x["work"] for x in sweeps[b])
        print(f"  {b:5}: sweep {w:6.1f} s, jobs working {k:6.1f} s, overhead {over[b]:5.2f} s per run")
    print(f"  ray's scheduling overhead per run: {over['ray']:.2f} s (goal < 2 s: "
          f"{'met' if over['ray'] < 2 else 'NOT met'})")


if __name__ == "__main__":
    main()
