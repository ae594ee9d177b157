"""Linear-probe check of every pretraining method against the untrained (`random`) encoder.

Records a cartpole-swingup dataset with a random policy (RGB + depth + state, 84x84), pretrains
each method with the same encoder architecture, steps and batch size, then runs ``mmds probe``
(ridge from frozen features to the physics state, R^2 per dimension on the dataset's last 30% of
episodes, which pretraining also saw: the probe measures what the features encode). Re-running
skips the methods already in the results. Writes ``OUT/probe_methods.json`` and a table to stdout.

    MUJOCO_GL=egl .venv/bin/python experiments/probe_methods.py --out runs/probe-check \
        [--episodes 20] [--steps 500] [--batch-size 32] [--encoder conv4] [--methods ...]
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
    ap.add_argument("--out", default="runs/probe-check")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--max-steps", type=int, default=100)
    ap.add_argument("--size", type=int, default=84)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--encoder", default="conv4")
    ap.add_argument("--methods", default="random,a2c,dmr,ddm,curl,ae,deepmdp")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    from mmds.datasets.collect import CollectConfig, collect
    from mmds.pretrain import PretrainConfig, pretrain
    from mmds.pretrain.probe import probe

    out = Path(args.out)
    data = out / "data"
    if not (data / "meta" / "info.json").is_file():
        collect(CollectConfig(out=str(data), episodes=args.episodes, max_steps=args.max_steps, size=args.size,
                              modalities=("rgb", "depth", "state"), seed=args.seed))
    results = {}
    path = out / "probe_methods.json"
    if path.is_file():
        results = json.loads(path.read_text())
    for method in args.methods.split(","):
        if method in results:
            continue
        run = out / method
        t = time.perf_counter()
        s = pretrain(PretrainConfig(method=method, data=str(data), encoder=args.encoder, steps=args.steps,
                                    batch_size=args.batch_size, out=str(run), seed=args.seed,
                                    resume=run.exists(), tensorboard=False))
        rep = probe(run / "encoder", data, out=run / "probe.json")
        results[method] = {"r2_mean": rep["r2_mean"], "r2": rep["r2"], "steps": s["steps"],
                           "seconds": round(time.perf_counter() - t, 1), "final": s.get("final", {})}
        path.write_text(json.dumps(results, indent=2))
        print(f"{method:8} mean R2 {rep['r2_mean']:+.3f}  " + "  ".join(f"{k} {v:+.3f}" for k, v in rep["r2"].items())
              + f"  ({results[method]['seconds']} s)", flush=True)
    base = results.get("random", {}).get("r2_mean")
    if base is not None:
        print("beats random: " + ", ".join(f"{m} {'yes' if r['r2_mean'] > base else 'NO'}"
                                            for m, r in results.items() if m != "random"))


if __name__ == "__main__":
    main()
