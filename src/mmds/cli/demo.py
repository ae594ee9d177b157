"""``mmds demo``: the pipeline on small budgets."""

from __future__ import annotations

from typing import Annotated

import typer

from mmds.cli.app import app
from mmds.cli.common import ConfigOpt, console, out, spread_text, warn
from mmds.cli.progress import LazyBar
from mmds.errors import MmdsError
from mmds.values import csv, frames


@app.command()
def demo(
    out_dir: Annotated[
        str, typer.Option("--out", help="Output folder (an earlier demo there is replaced).")
    ] = "runs/demo",
    env: Annotated[str, typer.Option(help="Task id, dmc:<domain>-<task>.")] = "dmc:cartpole-swingup",
    modalities: Annotated[
        str, typer.Option(help="Comma-separated: rgb,depth,segmentation,events,state.")
    ] = "rgb,depth,segmentation,events,state",
    cameras: Annotated[str, typer.Option(help="Comma-separated camera names or ids.")] = "fixed",
    size: Annotated[int, typer.Option(help="Image side in pixels.")] = 84,
    episodes: Annotated[int, typer.Option(help="Episodes to record (the last is held out of pretraining).")] = 4,
    max_steps: Annotated[int, typer.Option("--max-steps", help="Recorded frames per episode.")] = 50,
    condition: Annotated[str, typer.Option(help="normal, midnight, dazzling, noisy, occlusion (or a+b).")] = "normal",
    seed: Annotated[int, typer.Option(help="Seed of the task, sensors and policy.")] = 0,
    profile: Annotated[str, typer.Option(help="Visual profile: fast or standard.")] = "fast",
    events: Annotated[str, typer.Option(help="Event-simulator preset.")] = "carla-default",
    pretrain_steps: Annotated[int, typer.Option("--pretrain-steps", help="a2c pretraining steps.")] = 200,
    encoder: Annotated[str, typer.Option(help="a2c's encoder: auto (sagan, A2C Table 2; needs --size 64 or more) "
                                         "or conv4.")] = "auto",
    eval_frames: Annotated[str, typer.Option("--eval-frames", help="SAC frames per seed and encoder.")] = "2000",
    seeds: Annotated[int, typer.Option(help="Evaluation seeds.")] = 2,
    eval_episodes: Annotated[int, typer.Option("--eval-episodes", help="Episodes per evaluation.")] = 2,
    record_only: Annotated[bool, typer.Option("--record-only", help="Only collect and view (no training).")]
    = False,
    config: ConfigOpt = "",
) -> None:
    """The pipeline on small budgets: collect, view, pretrain a2c, eval it frozen vs scratch, report."""
    from mmds.demo import PipelineBudget, run_demo
    from mmds.record import CollectConfig

    if min(pretrain_steps, seeds, eval_episodes, frames(eval_frames)) < 1:
        raise MmdsError("--pretrain-steps, --eval-frames, --eval-episodes and --seeds must be at least 1")
    budget = PipelineBudget(train=not record_only, pretrain_steps=pretrain_steps, eval_frames=frames(eval_frames),
                            seeds=seeds, eval_episodes=eval_episodes, encoder=encoder)

    cfg = CollectConfig(
        out=out_dir,
        env=env,
        modalities=csv(modalities),
        cameras=csv(cameras),
        size=size,
        episodes=episodes,
        max_steps=max_steps,
        condition=condition,
        seed=seed,
        profile=profile,
        events=events,
    )
    def bars(label: str, total: int, unit: str):
        return LazyBar(total, unit, label, console, rate=True)

    summary = run_demo(cfg, budget=budget, bars=bars)
    mb = summary["bytes"] / 2**20
    out.print(f"[bold green]recorded[/] {summary['episodes']} episodes, {summary['frames']} frames, "
              f"{mb:.1f} MiB in {summary['seconds']:.1f} s (LeRobot v3 + ROS 2 MCAP)")
    if "report_rows" in summary:
        for row in summary["report_rows"]:
            out.print(f"  {row['run']:24} {row['condition']:9} final return {row['mean']:7.1f} ± {row['std']:.1f} "
                      f"(IQM {row['iqm']:.1f}, {row['seeds']} seeds)")
    out.print(f"dataset:       {summary['dataset']}")
    out.print(f"contact sheet: {summary['contact_sheet']}")
    out.print(f"video:         {summary['video']}")
    if "encoder" in summary:
        out.print(f"encoder:       {summary['encoder']} ({spread_text(summary['feature_spread'])})")
        warn(summary["pretrain_warnings"])
        out.print(f"report:        {summary['report']}")
        out.print(f"curves:        {summary['report_figure']}")
    out.print(f"next:          mmds info {summary['dataset']}")
