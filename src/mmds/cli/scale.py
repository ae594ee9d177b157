"""``mmds sweep``: an experiment from one file, on this machine or a Ray cluster (registered on :data:`app`)."""

from __future__ import annotations

from typing import Annotated

import typer

from mmds.cli.app import app
from mmds.cli.common import ConfigOpt, JsonOpt, console, emit, out
from mmds.cli.progress import LazyBar


@app.command()
def sweep(
    file: Annotated[str, typer.Argument(help="Sweep file (YAML: datasets, pretrain, grid / runs, seeds, "
                                        "resources; see docs/scaling.md).")],
    out_dir: Annotated[str, typer.Option("--out", help="Sweep folder (default: the file's out:); re-running "
                                         "resumes it.")] = "",
    backend: Annotated[str, typer.Option(help="local (this machine) or ray (a Ray cluster; the ray extra).")]
    = "local",
    ray_address: Annotated[str, typer.Option("--ray-address", help="ray: auto, HOST:PORT, or empty for a private "
                                             "local Ray.")] = "",
    parallel: Annotated[int, typer.Option(help="local: jobs run in this many processes.")] = 1,
    set_: Annotated[list[str], typer.Option("--set", help="Change the file: key.path=value (YAML value; "
                                            "repeatable), e.g. defaults.frames=500k.")] = [],  # noqa: B006
    record: Annotated[str, typer.Option("--record", help="Also copy the records (configs, metrics, summaries, "
                                        "curves, report; no weights or data) to this folder.")] = "",
    dry_run: Annotated[bool, typer.Option("--dry-run", help="Print the jobs and exit.")] = False,
    config: ConfigOpt = "",
    as_json: JsonOpt = False,
) -> None:
    """Run a sweep: datasets, pretraining, eval runs x seeds (one job each, resumable), then one report."""
    from mmds.sweep import load, run_sweep

    sw = load(file, set_, out_dir)
    if dry_run:
        plan = {"out": str(sw.out), "datasets": [j.name for j in sw.datasets],
                "pretrain": [j.name for j in sw.pretrain],
                "runs": {n: {"encoder": c.encoder, "seeds": c.seeds, "frames": c.frames, "cpus": cpu, "gpus": gpu}
                         for n, (c, cpu, gpu) in sw.runs.items()}}
        if as_json:
            return emit(plan)
        out.print(f"{len(sw.datasets)} datasets, {len(sw.pretrain)} pretraining runs, {len(sw.runs)} eval runs "
                  f"({sum(c.seeds for c, _, _ in sw.runs.values())} seed jobs) -> {sw.out}")
        for n, r in plan["runs"].items():
            out.print(f"  {n:28} {r['encoder']} x {r['seeds']} seeds, {r['frames']} frames, {r['cpus']:g} CPU"
                      + (f", {r['gpus']:g} GPU" if r["gpus"] else ""))
        return None

    def bars(label: str, total: int, unit: str):
        return LazyBar(total, unit, label, console, rate=True)

    s = run_sweep(sw, backend=backend, ray_address=ray_address, parallel=parallel, bars=bars, record=record)
    if as_json:
        return emit(s)
    jobs = [v for k, v in s["jobs"].items() if not k.startswith("run:")]
    done = sum(v["status"] == "done" for v in jobs)
    skipped = sum(v["status"].startswith("skipped") for v in jobs)
    out.print(f"[bold green]sweep done[/]: {done} jobs run, {skipped} finished before, {s['seconds']:.0f} s "
              f"({backend})")
    if "report" in s:
        from mmds.cli.train import print_report

        print_report(s["report"])
    out.print(f"sweep: {sw.out}/sweep.json")
    return None
