"""Training commands: ``pretrain``, ``probe``, ``eval`` and ``report`` (registered on :data:`app`)."""

from __future__ import annotations

from typing import Annotated

import typer
from rich.table import Table

from mmds.cli.app import app
from mmds.cli.common import ConfigFileOpt, ConfigOpt, JsonOpt, console, emit, note, out, spread_text, warn
from mmds.cli.options import command
from mmds.cli.progress import LazyBar
from mmds.errors import MmdsError
from mmds.finetune.config import EvalConfig
from mmds.pretrain.config import PretrainConfig


@app.command()
@command(PretrainConfig, exclude=("log_every",))
def pretrain(cfg: PretrainConfig, config: ConfigFileOpt = "", as_json: JsonOpt = False) -> None:
    """Pretrain a visual encoder offline on a recorded dataset; exports DIR/encoder."""
    from mmds.pretrain import pretrain as run_pretrain  # torch: only for the commands that train

    with LazyBar(cfg.steps, "steps", f"pretraining {cfg.method}", console, rate=True) as advance:
        summary = run_pretrain(cfg, progress=advance)
    if "rank" in summary:  # a non-zero torchrun rank: rank 0 reports
        return
    if as_json:
        return emit(summary)
    final = summary.get("final") or {}
    shown = ", ".join(f"{k} {v:.4g}" for k, v in final.items() if k not in ("step", "time"))
    out.print(f"[bold green]pretrained[/] {cfg.method}/{summary['encoder']}: {summary['steps']} steps in "
              f"{summary['seconds']:.1f} s" + (f" ({shown})" if shown else "")
              + f", data wait {100 * summary['data_wait_fraction']:.1f}%"
              + (f", {summary['world_size']} processes" if summary["world_size"] > 1 else ""))
    out.print(spread_text(summary["feature_spread"]))
    print_protocol(summary.get("protocol"))
    warn(summary["warnings"])
    out.print(f"encoder: {summary['encoder_path']}")


@app.command()
def probe(
    encoder: Annotated[str, typer.Argument(help="An exported encoder folder (e.g. runs/a2c/encoder).")],
    data: Annotated[str, typer.Option(help="Dataset to probe on (its last episodes are held out).")] = "",
    holdout: Annotated[float, typer.Option(help="Fraction of episodes held out.")] = 0.3,
    device: Annotated[str, typer.Option(help="cpu or cuda[:N].")] = "cpu",
    out_file: Annotated[str, typer.Option("--out", help="Also write the report as JSON here.")] = "",
    config: ConfigOpt = "",
    as_json: JsonOpt = False,
) -> None:
    """Linear probe from frozen features to the physics state: R^2 per state dimension on held-out episodes."""
    from mmds.pretrain.probe import probe as run_probe

    if not data:
        raise MmdsError("--data is required: the dataset to probe on")
    r = run_probe(encoder, data, holdout=holdout, device=device, out=out_file or None)
    if as_json:
        return emit(r)
    table = Table(title=f"linear probe of {r['method']} ({r['train_episodes']} train / {r['test_episodes']} "
                  "held-out episodes)")
    table.add_column("physics dim")
    table.add_column("R^2", justify="right")
    for k, v in r["r2"].items():
        table.add_row(k, f"{v:.3f}")
    table.add_row("[bold]mean[/]", f"[bold]{r['r2_mean']:.3f}[/]")
    out.print(table)


@app.command(name="eval")
@command(EvalConfig, exclude=("profile",))
def eval_(cfg: EvalConfig, config: ConfigFileOpt = "", as_json: JsonOpt = False) -> None:
    """Train SAC or PPO on an encoder's features online; evaluate on several conditions over seeds."""
    from mmds import protocols
    from mmds.finetune import evaluate  # torch: only for the commands that train

    algo = protocols.algorithm(cfg.protocol, cfg.algo)
    with LazyBar(cfg.frames * cfg.seeds, "frames", f"{algo} on {cfg.encoder}", console, rate=True) as advance:
        summary = evaluate(cfg, progress=advance)
    if as_json:
        return emit(summary)
    for c, v in summary["final_return_mean"].items():
        vals = summary["final_return"][c]
        out.print(f"[bold green]final return[/] on {c}: {v:.1f} (seeds: {', '.join(f'{x:.1f}' for x in vals)})")
    print_protocol(summary.get("protocol"))
    out.print(f"run:     {summary['run']}")
    out.print(f"curves:  {summary['run']}/curves.png")
    out.print(f"policy:  {summary['run']}/seed_{summary['seeds'][0]}/policy (mmds collect --policy)")
    note(summary.get("notes", []))


@app.command()
def report(
    runs: Annotated[list[str], typer.Argument(help="Run folders of `mmds eval`.")],
    out_dir: Annotated[str, typer.Option("--out", help="Report folder.")] = "runs/report",
    reps: Annotated[int, typer.Option(help="Bootstrap resamples.")] = 2000,
    config: ConfigOpt = "",
    as_json: JsonOpt = False,
) -> None:
    """Compare eval runs: final return mean ± std, IQM with 95% stratified-bootstrap CIs, all learning curves."""
    from mmds.finetune.report import report as run_report

    r = run_report(runs, out_dir, reps=reps)
    if as_json:
        return emit(r)
    print_report(r)


def print_protocol(p: dict | None) -> None:
    """The run's protocol and every option given that differs from it (one line each)."""
    if not p:
        return
    devs = p["deviations"]
    out.print(f"protocol: {p['name']} ({p['paper']}); "
              + (f"[yellow]{len(devs)} deviation{'s' if len(devs) > 1 else ''}[/]:" if devs else "no deviations"))
    for d in devs:
        out.print(f"  {d['option']} {d['given']} (protocol: {d['protocol']}, {d['source']})")


def print_report(r: dict) -> None:
    """The report's table and where its files are."""
    from mmds.finetune.report import report_columns

    cols = report_columns(r["rows"])  # the env families' metrics (nav: success, SPL, collisions)
    table = Table(title="final return (last evaluation)")
    for col in ("run", "protocol", "condition", "seeds", "mean ± std", "IQM [95% CI]", *cols.values()):
        table.add_column(col, justify="left" if col in ("run", "protocol", "condition") else "right")
    for row in r["rows"]:
        extra = [f"{row[f'{k}_mean']:.2f} ± {row[f'{k}_std']:.2f}" if row.get(f"{k}_mean") is not None else "–"
                 for k in cols]
        table.add_row(row["run"], row.get("protocol", "–"), row["condition"], str(row["seeds"]),
                      f"{row['mean']:.1f} ± {row['std']:.1f}",
                      f"{row['iqm']:.1f} [{row['iqm_ci_low']:.1f}, {row['iqm_ci_high']:.1f}]", *extra)
    out.print(table)
    out.print(f"report: {r['out']} (report.md, report.csv, report.json)")
    out.print(f"figures: {', '.join(r['figures'])}")
