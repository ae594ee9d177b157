"""Pretraining samples/s per method (and encoder, precision, eager vs torch.compile), with data wait.

Each variant runs ``mmds.pretrain.pretrain`` on the same dataset (cartpole-swingup RGB + depth at
84x84, 10 x 100 frames recorded first with ``mmds collect``, 3-frame stacks) with its own output
folder and logs every step; the step time is the median interval between logged steps after the
first ``--warmup`` steps (so compilation and the first batch are excluded), and samples/s is
batch size / step time. The data-wait fraction is the trainer's own (time blocked on the
prefetching loader / compute time). On CUDA, bf16 vs fp32 and compiled vs eager are measured
side by side by default; on CPU add ``--compile`` / ``--bf16`` to include them.

    MUJOCO_GL=egl .venv/bin/python benchmarks/bench_pretrain.py [--steps 8] [--batch-size 32]
        [--methods a2c,dmr,ddm,curl,ae,deepmdp] [--encoders conv4,sagan] [--compile] [--bf16] [--data DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import tempfile
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def step_seconds(run: Path, warmup: int) -> float:
    rows = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    times = [r["time"] for r in rows]
    gaps = [b - a for a, b in zip(times, times[1:])][warmup:]
    return statistics.median(gaps) if gaps else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--methods", default="a2c,dmr,ddm,curl,ae,deepmdp")
    ap.add_argument("--encoders", default="conv4,sagan")
    ap.add_argument("--compile", action="store_true", help="also torch.compile (default on CUDA)")
    ap.add_argument("--bf16", action="store_true", help="also bf16 autocast (default on CUDA)")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--data", default="", help="an existing dataset (default: record one)")
    ap.add_argument("--json", default="", help="also write the results here")
    args = ap.parse_args()

    import torch

    from mmds.datasets.cache import build_cache
    from mmds.pretrain import PretrainConfig, pretrain
    from mmds.record import CollectConfig, collect

    cuda = torch.cuda.is_available() and args.device in ("auto", "cuda")
    tmp = Path(tempfile.mkdtemp(prefix="bench_pretrain_"))
    try:
        root = Path(args.data) if args.data else tmp / "ds"
        if not args.data:
            collect(CollectConfig(out=str(root), episodes=10, max_steps=100, modalities=("rgb", "depth", "state")))
        build_cache(root)
        precisions = ["fp32"] + (["bf16"] if cuda or args.bf16 else [])
        compiles = [False] + ([True] if cuda or args.compile else [])
        print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}, "
              f"device {'cuda: ' + torch.cuda.get_device_name() if cuda else 'cpu'}, threads "
              f"{torch.get_num_threads()}, batch {args.batch_size}, 84x84 RGB + depth, 3-frame stacks")
        print(f"{'method':8} {'encoder':7} {'prec':5} {'mode':8} {'step ms':>9} {'samples/s':>10} {'data wait':>10}")
        results = []
        for method in args.methods.split(","):
            for arch in args.encoders.split(","):
                for prec in precisions:
                    for comp in compiles:
                        name = f"{method}-{arch}-{prec}-{'compiled' if comp else 'eager'}"
                        opts = {"updates_per_batch": 1} if method == "a2c" else {}
                        s = pretrain(PretrainConfig(
                            method=method, data=str(root), encoder=arch, steps=args.steps + args.warmup + 1,
                            batch_size=args.batch_size, out=str(tmp / name), log_every=1,
                            checkpoint_every=10**9, precision=prec, compile=comp, tensorboard=False,
                            device=args.device, options=opts))
                        sec = step_seconds(tmp / name, args.warmup)
                        row = {"method": method, "encoder": arch, "precision": prec, "compiled": comp,
                               "step_seconds": sec, "samples_per_second": args.batch_size / sec,
                               "data_wait_fraction": s["data_wait_fraction"]}
                        results.append(row)
                        print(f"{method:8} {arch:7} {prec:5} {'compiled' if comp else 'eager':8} {1000 * sec:9.1f} "
                              f"{row['samples_per_second']:10.1f} {100 * row['data_wait_fraction']:9.1f}%",
                              flush=True)
                        shutil.rmtree(tmp / name, ignore_errors=True)
        for r in results:  # ratios against the same method/encoder's fp32 eager run
            base = next(b for b in results if (b["method"], b["encoder"], b["precision"], b["compiled"])
                        == (r["method"], r["encoder"], "fp32", False))
            r["speedup_vs_fp32_eager"] = base["step_seconds"] / r["step_seconds"]
        if len(precisions) * len(compiles) > 1:
            print("speed-up vs fp32 eager: " + ", ".join(
                f"{r['method']}-{r['encoder']}-{r['precision']}-{'c' if r['compiled'] else 'e'} "
                f"{r['speedup_vs_fp32_eager']:.2f}x" for r in results if r["precision"] != "fp32" or r["compiled"]))
        if args.json:
            Path(args.json).write_text(json.dumps(results, indent=2))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
