"""Ray's overhead, side by side in one run: ``collect --backend ray --workers 2`` vs ``--backend local
--workers 2`` on this machine, and the scheduling overhead of ``mmds sweep --backend ray`` per run.

The Ray side runs on a real one-node cluster (2 CPUs) in a private network namespace, loopback only
(tests/loopback_ray.py; root and util-linux's unshare needed). Every figure is a median over rounds,
rounds interleaved.

* collection: cartpole-swingup, RGB + depth + state, 84x84, LeRobot output, run as a user runs it
  (``python -m mmds collect --json``). From its summary: the steady rate (frames of the episodes
  finished after every worker finished one, over their time: start-up excluded) and the start-up (seconds to the
  first finished episode: imports, renderers, and for Ray the actors, each a fresh Python importing
  torch + lerobot). Goal: Ray's steady rate >= 0.9x the local one. The whole command's rate is
  printed too.
* sweep: K and 3K tiny runs (state encoder, a few hundred frames, 1 seed each) with 2 CPUs per task,
  so tasks run one at a time on the 2-CPU node. Overhead = the sweep's time - the time its jobs spent
  working, as each measured it; per run = (overhead(3K) - overhead(K)) / 2K, the rest is fixed
  (connecting, the first worker's imports). Goal: Ray's per-run overhead < 2 s.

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


def _collect(cluster, backend: str, out: Path, episodes: int, steps: int) -> dict:
    args = [*COLLECT, "--episodes", str(episodes), "--max-steps", str(steps), "--out", str(out), "--json"]
    if backend == "ray":
        args += ["--backend", "ray", "--ray-address", cluster.address]
    t = time.perf_counter()
    r = cluster.mmds(*args)  # both in the namespace: the same process start-up
    dt = time.perf_counter() - t
    if r.returncode != 0:
        raise SystemExit(f"{backend} collect failed: {r.stderr[-2000:]}")
    shutil.rmtree(out, ignore_errors=True)
    s = json.loads(r.stdout)
    return {"wall": dt, "steady": s["steady_fps"], "startup": s["startup_seconds"], "whole": s["frames"] / dt}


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
    return {"wall": wall, "sweep_seconds": s["seconds"], "work": work, "overhead": s["seconds"] - work}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=12)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--runs", type=int, default=3, help="K: sweeps of K and 3K runs")
    ap.add_argument("--sweep-frames", type=int, default=200)
    ap.add_argument("--only", choices=("collect", "sweep", "both"), default="both")
    args = ap.parse_args()
    why = unavailable()
    if why:
        raise SystemExit(f"bench_ray: {why}")
    backends = ("local", "ray")
    col = {b: [] for b in backends}
    sw = {(b, k): [] for b in backends for k in (args.runs, 3 * args.runs)}
    with tempfile.TemporaryDirectory() as d, LoopbackCluster(head_cpus=2, node_cpus=0) as cluster:
        tmp = Path(d)
        for r in range(args.rounds):
            for b in backends:
                if args.only != "sweep":
                    col[b].append(_collect(cluster, b, tmp / f"{b}-{r}", args.episodes, args.steps))
                for k in (args.runs, 3 * args.runs) if args.only != "collect" else ():
                    sw[(b, k)].append(_sweep(cluster, b, tmp, k, args.sweep_frames))
            print(f"round {r + 1}/{args.rounds} done", flush=True)
    print(f"{platform.node()}: {os.cpu_count()} CPUs, medians of {args.rounds} rounds")
    if args.only != "sweep":
        _print_collect(args, col)
    if args.only != "collect":
        _print_sweep(args, sw)


def _print_collect(args, col: dict) -> None:
    backends = ("local", "ray")
    med = {b: {k: statistics.median(x[k] for x in col[b]) for k in col[b][0]} for b in backends}
    print(f"{platform.node()}: {os.cpu_count()} CPUs; cartpole-swingup RGB+depth+state 84x84, --workers 2, "
          f"{args.episodes} episodes x {args.steps} frames, medians of {args.rounds} rounds")
    for b in backends:
        m = med[b]
        print(f"  {b:5}: steady {m['steady']:6.1f} frames/s, start-up {m['startup']:5.1f} s, command "
              f"{m['wall']:5.1f} s ({m['whole']:5.1f} frames/s)")
    ratio = med["ray"]["steady"] / med["local"]["steady"]
    print(f"  ray / local, steady rate: {ratio:.2f}x (goal >= 0.9: {'met' if ratio >= 0.9 else 'NOT met'}); whole "
          f"command: {med['ray']['whole'] / med['local']['whole']:.2f}x")


def _print_sweep(args, sw: dict) -> None:
    backends = ("local", "ray")
    k = args.runs
    print(f"sweep: {k} and {3 * k} runs x 1 seed, {args.sweep_frames} frames each, one task at a time")
    per = {}
    for b in backends:
        o1, o3 = (statistics.median(x["overhead"] for x in sw[(b, n)]) for n in (k, 3 * k))
        w1, w3 = (statistics.median(x["sweep_seconds"] for x in sw[(b, n)]) for n in (k, 3 * k))
        per[b] = (o3 - o1) / (2 * k)
        print(f"  {b:5}: sweep {w1:5.1f} s / {w3:5.1f} s, overhead {o1:5.1f} s / {o3:5.1f} s: "
              f"{per[b]:5.2f} s per run + {o1 - k * per[b]:5.1f} s fixed")
    verdict = "met" if per["ray"] < 2 else "NOT met"
    print(f"  ray's scheduling overhead per run: {per['ray']:.2f} s (goal < 2 s: {verdict}); beyond local's: "
          f"{per['ray'] - per['local']:.2f} s")


if __name__ == "__main__":
    main()
