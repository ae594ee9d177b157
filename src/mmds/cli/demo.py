"""``mmds demo``: the pipeline on small budgets."""

from __future__ import annotations

from mmds.cli.app import app
from mmds.cli.common import ConfigFileOpt, console, out, spread_text, warn
from mmds.cli.options import command
from mmds.cli.progress import LazyBar
from mmds.demo import DemoConfig


@app.command()
@command(DemoConfig)
def demo(cfg: DemoConfig, config: ConfigFileOpt = "") -> None:
    """The pipeline on small budgets: collect, view, pretrain a2c, eval it frozen vs scratch, report."""
    from mmds.demo import run_demo

    cfg.check()

    def bars(label: str, total: int, unit: str):
        return LazyBar(total, unit, label, console, rate=True)

    summary = run_demo(cfg.recording(), budget=cfg.budget(), bars=bars)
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
        if summary.get("collapse_note"):
            out.print(f"[bold yellow]note:[/] {summary['collapse_note']}")
        out.print(f"report:        {summary['report']}")
        out.print(f"curves:        {summary['report_figure']}")
    out.print("stages:        " + ", ".join(f"{k} {v:.1f} s" for k, v in summary["stages"].items()))
    out.print(f"next:          mmds info {summary['dataset']}")
