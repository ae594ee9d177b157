"""Can mmds show the seed methods' own claims? One script, budgets as arguments (issue 12).

Three claims, each a set of `mmds eval` runs over ``--seeds`` seeds with a `state` reference (the
ceiling) and a `blind` one (constant features: what the task gives without seeing), then
`mmds report` (IQM with 95% stratified-bootstrap intervals, learning curves) into ``OUT/<claim>``:

* ``a2c``: A2C's attention-augmented contrastive encoder beats the attention-removed one, the
  autoencoder and an untrained encoder as a frozen representation (A2C §5.1). All four are the
  A2C architecture (sagan, Table 2) pretrained offline on one random-policy dataset of RGB +
  depth (``--pretrain-steps``, the papers' other defaults), then frozen; SAC on their features.
* ``ddm``: under DDM's masking (20% of one random image stream per step: ``--condition
  occlusion``, train and test) DDM beats DeepMDP beats DrQ (DDM Table 2 / A4); the joint protocol
  (``--encoder scratch --aux ddm|deepmdp``; DrQ = ``scratch``), RGB + depth.
* ``dmr``: DMR on RGB + events beats the RGB-only agent at the held-out ``midnight`` (DMR Table 1;
  its single-modality baseline is DeepMDP), joint protocol, trained under ``normal``.

Re-running skips finished runs and resumes interrupted ones. ``OUT/claims.json`` collects every
report row; the docs' tables come from it. The defaults are sized for a 2-core CPU; the papers'
scale is e.g. ``--frames 500k --size 84 --batch-size 128 --hidden 1024 --pretrain-steps 10000``
on a GPU (``--device cuda``).

    MUJOCO_GL=egl .venv/bin/python experiments/method_claims.py --out runs/claims [--claims a2c,ddm,dmr] \\
        [--seeds 5] [--frames 10000] [--task dmc:cartpole-balance] [--size 64] [--batch-size 64]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

CLAIMS = ("a2c", "ddm", "dmr")


def _args():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="runs/claims")
    ap.add_argument("--claims", default=",".join(CLAIMS))
    ap.add_argument("--task", default="dmc:cartpole-balance")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--frames", type=int, default=10_000)
    ap.add_argument("--eval-every", type=int, default=2_500)
    ap.add_argument("--eval-episodes", type=int, default=5)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--hidden", type=int, default=256)
    ap.add_argument("--seed-steps", type=int, default=250)
    ap.add_argument("--pretrain-steps", type=int, default=1000)
    ap.add_argument("--pretrain-batch", type=int, default=64)
    ap.add_argument("--dataset-episodes", type=int, default=20)
    ap.add_argument("--dataset-steps", type=int, default=100)
    ap.add_argument("--pretrain-precision", default="native",
                    help="pretraining precision: native (bf16 where the hardware has it, as SAC's auto), bf16, fp32")
    ap.add_argument("--parallel", type=int, default=1, help="seeds run in this many processes")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--record", default="", help="also copy the run records (configs, metrics, summaries, "
                    "curves, reports; no weights or data) here, e.g. docs/experiments/claims")
    return ap.parse_args()


RECORDS = ("config.json", "summary.json", "curves.png", "loss.png", "metrics.jsonl", "metrics.csv", "train.jsonl",
           "report.md", "report.csv", "report.json", "encoder.json")


def record(src: Path, dst: Path) -> None:
    """Copy the small, readable files of every run under ``src`` to ``dst`` (same layout)."""
    import shutil

    for f in src.rglob("*"):
        rel = f.relative_to(src)
        if f.is_file() and f.name in RECORDS and not {"data", "replay", "policy", "tensorboard"} & set(rel.parts):
            (dst / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(f, dst / rel)


def _eval(args, out: Path, name: str, **kw) -> Path:
    from mmds.finetune import EvalConfig, evaluate

    run = out / name
    cfg = EvalConfig(env=args.task, size=args.size, frames=args.frames, seeds=args.seeds, eval_every=args.eval_every,
                     eval_episodes=args.eval_episodes, parallel=args.parallel, device=args.device, out=str(run),
                     resume=run.exists(), options={"batch_size": args.batch_size, "hidden": args.hidden,
                                                   "seed_steps": args.seed_steps}, **kw)
    t = time.perf_counter()
    s = evaluate(cfg)
    print(f"  {name:14} final " + ", ".join(f"{c} {v:.1f}" for c, v in s["final_return_mean"].items())
          + f" ({time.perf_counter() - t:.0f} s)", flush=True)
    return run


def claim_a2c(args, out: Path) -> list[Path]:
    from mmds.datasets.collect import CollectConfig, collect
    from mmds.finetune.sac import native_bf16
    from mmds.pretrain import PretrainConfig, pretrain

    precision = args.pretrain_precision
    if precision == "native":
        precision = "bf16" if native_bf16("cuda" if args.device.startswith("cuda") else "cpu") else "fp32"
    data = out / "data"
    if not (data / "meta" / "info.json").is_file():
        collect(CollectConfig(out=str(data), env=args.task, episodes=args.dataset_episodes,
                              max_steps=args.dataset_steps, size=args.size, modalities=("rgb", "depth", "state")))
    runs = [_eval(args, out, "state", encoder="state"), _eval(args, out, "blind", encoder="blind")]
    for name, method, no_att in (("a2c", "a2c", False), ("a2c-noattn", "a2c", True), ("ae", "ae", False),
                                 ("random", "random", False)):
        pre = out / "pretrain" / name
        if not (pre / "encoder" / "encoder.json").is_file():
            s = pretrain(PretrainConfig(method=method, data=str(data), encoder="sagan", no_attention=no_att,
                                        steps=args.pretrain_steps, batch_size=args.pretrain_batch, out=str(pre),
                                        resume=pre.exists(), device=args.device, precision=precision,
                                        tensorboard=False))
            fs = s["feature_spread"]
            print(f"  pretrained {name}: feature spread {fs['relative']:.3g}x fresh ({fs['on']})", flush=True)
        runs.append(_eval(args, out, name, encoder=str(pre / "encoder"), mode="frozen",
                          eval_conditions=("normal",)))
    return runs


def claim_ddm(args, out: Path) -> list[Path]:
    kw = dict(modalities=("rgb", "depth"), condition="occlusion", eval_conditions=("occlusion", "normal"))
    return [_eval(args, out, "state", encoder="state", condition="occlusion", eval_conditions=("occlusion",)),
            _eval(args, out, "blind", encoder="blind", condition="occlusion", eval_conditions=("occlusion",)),
            _eval(args, out, "ddm", encoder="scratch", aux="ddm", **kw),
            _eval(args, out, "deepmdp", encoder="scratch", aux="deepmdp", **kw),
            _eval(args, out, "drq", encoder="scratch", **kw)]


def claim_dmr(args, out: Path) -> list[Path]:
    conds = ("normal", "midnight")
    return [_eval(args, out, "state", encoder="state", eval_conditions=conds),
            _eval(args, out, "blind", encoder="blind", eval_conditions=conds),
            _eval(args, out, "dmr-rgb-events", encoder="scratch", aux="dmr", modalities=("rgb", "events"),
                  eval_conditions=conds),
            _eval(args, out, "deepmdp-rgb", encoder="scratch", aux="deepmdp", modalities=("rgb",),
                  eval_conditions=conds)]


def main() -> None:
    from mmds.finetune.report import report

    args = _args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = json.loads((out / "claims.json").read_text()) if (out / "claims.json").is_file() else {}
    for claim in args.claims.split(","):
        print(f"claim {claim}:", flush=True)
        t = time.perf_counter()
        runs = {"a2c": claim_a2c, "ddm": claim_ddm, "dmr": claim_dmr}[claim](args, out / claim)
        rep = report(runs, out / claim / "report")
        results[claim] = {"args": vars(args), "rows": rep["rows"], "seconds": round(time.perf_counter() - t, 1)}
        (out / "claims.json").write_text(json.dumps(results, indent=2))
        print((out / claim / "report" / "report.md").read_text(), flush=True)
        if args.record:
            record(out / claim, Path(args.record) / claim)
            (Path(args.record) / "claims.json").write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
