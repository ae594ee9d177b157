"""The built-in demo: the whole pipeline on small budgets, on a cartpole task.

``mmds collect`` (LeRobot v3 + ROS 2 MCAP + raw-event sidecar) of a random-policy episode set,
``mmds view`` of episode 0, ``mmds pretrain a2c`` on its RGB + depth streams, ``mmds eval`` of
that encoder frozen against ``scratch`` (SAC, on the training condition and a held-out one), and
``mmds report``. Output folder::

    DIR/dataset/                 the dataset (see docs/datasets.md)
    DIR/episode-000000.png       contact sheet of every modality
    DIR/episode-000000.mp4       every modality side by side over the episode
    DIR/pretrain/a2c/encoder/    the pretrained encoder (docs/pretrain.md)
    DIR/eval/a2c-frozen/, DIR/eval/scratch/   evaluation runs (docs/eval.md)
    DIR/report/                  report.md / .csv / .json and curves.png
    DIR/demo.json                summary, command line and versions (written last)

Running it again replaces an earlier demo in the same folder.
"""

from __future__ import annotations

import dataclasses
import shutil
import sys
import time
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path

from mmds import perf
from mmds.config import check_fields, opt
from mmds.errors import MmdsError
from mmds.fsio import write_json_atomic
from mmds.kinds import CSV, FRAMES, SIZE
from mmds.record.config import CollectConfig
from mmds.versions import versions


@dataclass
class PipelineBudget:
    """The small budgets of the demo's training stages (``train=False``: record and view only)."""

    train: bool = True
    pretrain_steps: int = 200
    pretrain_batch: int = 32
    encoder: str = "conv4"  # "auto" / "sagan": a2c's paper encoder (A2C Table 2; needs >= 64x64 images)
    eval_frames: int = 2000
    seeds: int = 2
    eval_episodes: int = 2
    held_out: str = "midnight"
    parallel: int = 0  # evaluation seeds run in this many processes; 0: one per CPU, at most ``seeds``


@dataclass
class DemoConfig:
    """Options of ``mmds demo``: the recording (a few of ``mmds collect``'s) and the training budgets."""

    LABEL = "`mmds demo`"

    out: str = opt("runs/demo", "Output folder (an earlier demo there is replaced).")
    env: str = opt("dmc:cartpole-swingup", "Task id, dmc:<domain>-<task>.")
    modalities: tuple[str, ...] = opt(("rgb", "depth", "segmentation", "events", "state"),
                                      "Comma-separated: rgb,depth,segmentation,events,state.", kind=CSV)
    cameras: tuple[str, ...] = opt(("fixed",), "Comma-separated camera names or ids.", kind=CSV)
    size: int | tuple[int, int] = opt(64, "Image size: N or WxH pixels (--encoder sagan needs 64 or more).",
                                      kind=SIZE)
    episodes: int = opt(4, "Episodes to record (the last is held out of pretraining).", bounds=(1, 1000))
    max_steps: int = opt(50, "Recorded frames per episode.", bounds=(1, 100_000))
    condition: str = opt("normal", "normal, midnight, dazzling, noisy, occlusion (or a+b).")
    seed: int = opt(0, "Seed of the task, sensors and policy.")
    profile: str = opt("fast", "Visual profile: fast or standard.")
    events: str = opt("carla-default", "Event-simulator preset.")
    pretrain_steps: int = opt(200, "a2c pretraining steps.", bounds=(1, None))
    encoder: str = opt("conv4", "a2c's encoder: conv4 (about 2.5 min on 2 cores) or sagan / auto (A2C Table 2's "
                                "self-attention encoder, about 4.5 min).")
    eval_frames: int = opt(2000, "SAC frames per seed and encoder.", kind=FRAMES, bounds=(1, None))
    seeds: int = opt(2, "Evaluation seeds.", bounds=(1, 100))
    eval_episodes: int = opt(2, "Episodes per evaluation.", bounds=(1, 1000))
    parallel: int = opt(0, "Evaluation seeds run in this many processes (0: one per CPU, at most --seeds).",
                        bounds=(0, 100))
    record_only: bool = opt(False, "Only collect and view (no training).")

    def check(self) -> DemoConfig:
        check_fields(self)
        return self

    def recording(self) -> CollectConfig:
        """The ``mmds collect`` options of the recording stage (its ``out``: the demo folder)."""
        return CollectConfig(out=self.out, env=self.env, modalities=self.modalities, cameras=self.cameras,
                             size=self.size, episodes=self.episodes, max_steps=self.max_steps,
                             condition=self.condition, seed=self.seed, profile=self.profile, events=self.events)

    def budget(self) -> PipelineBudget:
        return PipelineBudget(train=not self.record_only, pretrain_steps=self.pretrain_steps,
                              eval_frames=self.eval_frames, seeds=self.seeds, eval_episodes=self.eval_episodes,
                              encoder=self.encoder, parallel=self.parallel)


def _no_bar(label: str, total: int, unit: str):
    return nullcontext(None)


def run_demo(cfg, progress=None, budget: PipelineBudget | None = None, bars=_no_bar) -> dict:
    """Collect episodes with ``cfg`` (a :class:`~mmds.record.CollectConfig` whose ``out``
    is the demo folder; the dataset goes to ``out/dataset``), view episode 0, then (``budget.train``)
    pretrain, evaluate and report; returns the summary. ``bars(label, total, unit)`` gives a
    context manager yielding a progress callback for each training stage."""
    from mmds.datasets.view import view  # MuJoCo, PyAV: only when the demo runs (the CLI imports DemoConfig)
    from mmds.envs import make_env
    from mmds.record import collect

    out = Path(cfg.out)
    ccfg = dataclasses.replace(cfg, out=str(out / "dataset"), format=("lerobot", "mcap"), resume=False).check()
    make_env(cfg.env, modalities=cfg.modalities, cameras=cfg.cameras, size=cfg.size, condition=cfg.condition,
             profile=cfg.profile, events=cfg.events)  # every option checked before anything is deleted
    if out.exists() and any(out.iterdir()):
        if not (out / "demo.json").is_file() and not (out / "dataset").is_dir():
            raise MmdsError(f"output folder {out} exists and is not an mmds demo: choose an empty or new --out")
        shutil.rmtree(out)
    t0 = time.perf_counter()
    stages: dict[str, float] = {}  # seconds per stage (demo.json, and the CLI's last line): a regression shows
    with bars("recording", cfg.episodes * cfg.max_steps, "frames") as advance:
        summary = collect(ccfg, advance or progress)
    stages["recording"] = time.perf_counter() - t0
    t = time.perf_counter()
    shown = view(out / "dataset", episode=0, out=out)
    stages["view"] = time.perf_counter() - t
    result = {"out": str(out.resolve()), "dataset": summary["out"], "episodes": summary["episodes"],
              "frames": summary["frames"], "bytes": summary["bytes"], "seconds": summary["seconds"],
              "contact_sheet": str(Path(shown["contact_sheet"]).resolve()),
              "video": str(Path(shown["video"]).resolve()), "command": sys.argv, "versions": versions()}
    budget = budget or PipelineBudget()
    image_mods = [m for m in ("rgb", "depth") if m in cfg.modalities]
    if budget.train and image_mods:
        result |= _train(cfg, out, budget, image_mods, bars, stages)
    stages["total"] = time.perf_counter() - t0
    result["stages"] = {k: round(v, 2) for k, v in stages.items()}
    write_json_atomic(out / "demo.json", result)
    return result


#: the smallest budget at which conv4 a2c on the demo's inputs stopped collapsing in the study of docs/pretrain.md
#: ("Collapse at small budgets"; docs/experiments/collapse/): 1600 frames x 3000 steps of batch 32 gave 1.24x / 1.57x
HEALTHY_A2C = {"frames": 1600, "steps": 3000, "command": "./scripts/demo.sh --encoder conv4 --pretrain-steps 3000 "
               "--episodes 21 --max-steps 80 --size 64"}


def collapse_note(fs: dict, steps: int, frames: int) -> str | None:
    """One plain sentence when the demo's encoder collapsed (or its features are offset-dominated): that
    its frozen result is not a2c's, why, and the budget that avoids it; None for a healthy encoder."""
    if not (fs.get("collapsed") or fs.get("offset_dominated")):
        return None
    what = "collapsed" if fs.get("collapsed") else "offset-dominated (its directions collapsed)"
    return (f"the a2c encoder is {what} at this budget ({steps} steps on {frames} frames; spread "
            f"{fs['relative']:.3g}x, direction {fs['relative_direction']:.3g}x a fresh encoder's): expected for a2c "
            f"this small (docs/pretrain.md, 'Collapse at small budgets'), so 'a2c (frozen)' below is a collapsed "
            f"encoder, not a2c. About {HEALTHY_A2C['steps']} steps on {HEALTHY_A2C['frames']} frames avoid it "
            f"(conv4): {HEALTHY_A2C['command']}")


def _train(cfg, out: Path, budget: PipelineBudget, image_mods: list[str], bars, stages: dict) -> dict:
    """pretrain a2c -> eval (a2c frozen, scratch) -> report; each stage's seconds into ``stages``."""
    from mmds.envs import make_env
    from mmds.finetune import EvalConfig, evaluate
    from mmds.finetune.report import report
    from mmds.pretrain import PretrainConfig, pretrain

    cam = make_env(cfg.env, modalities=("state",), cameras=cfg.cameras).cameras[0].name
    streams = tuple(f"observation.images.{cam}" + ("_depth" if m == "depth" else "") for m in image_mods)
    t = time.perf_counter()
    with bars("pretraining a2c", budget.pretrain_steps, "steps") as advance:
        pre = pretrain(PretrainConfig(method="a2c", data=str(out / "dataset"), encoder=budget.encoder,
                                      steps=budget.pretrain_steps, batch_size=budget.pretrain_batch, streams=streams,
                                      out=str(out / "pretrain" / "a2c"), seed=cfg.seed, tensorboard=False),
                       progress=advance)
    stages["pretrain a2c"] = time.perf_counter() - t
    conds = tuple(dict.fromkeys((cfg.condition, budget.held_out)))
    agent = {"batch_size": 32, "hidden": 256, "seed_steps": min(125, budget.eval_frames // 16 + 1)}
    runs = {}
    for name, encoder, mode in (("a2c-frozen", pre["encoder_path"], "frozen"), ("scratch", "scratch", "finetune")):
        ecfg = EvalConfig(encoder=encoder, mode=mode, env=cfg.env, modalities=tuple(image_mods), cameras=(cam,),
                          size=cfg.size, condition=cfg.condition, eval_conditions=conds, frames=budget.eval_frames,
                          seeds=budget.seeds, seed=cfg.seed, eval_every=max(1, budget.eval_frames // 2),
                          eval_episodes=budget.eval_episodes, out=str(out / "eval" / name), options=agent,
                          parallel=budget.parallel or min(budget.seeds, perf.available_cpus()))
        t = time.perf_counter()
        with bars(f"eval {name}", budget.eval_frames * budget.seeds, "frames") as advance:
            runs[name] = evaluate(ecfg, progress=advance)
        stages[f"eval {name}"] = time.perf_counter() - t
    t = time.perf_counter()
    rep = report([out / "eval" / n for n in runs], out / "report")
    stages["report"] = time.perf_counter() - t
    trained = (cfg.episodes - len(pre["feature_spread"]["held_out_episodes"])) * cfg.max_steps  # frames pretrained on
    return {"encoder": pre["encoder_path"], "pretrain": pre["out"], "eval_runs": [r["run"] for r in runs.values()],
            "report": rep["table"], "report_figure": rep["figure"], "report_rows": rep["rows"],
            "feature_spread": pre["feature_spread"], "pretrain_warnings": pre["warnings"],
            "collapse_note": collapse_note(pre["feature_spread"], budget.pretrain_steps, trained)}
