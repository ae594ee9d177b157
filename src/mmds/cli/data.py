"""Dataset commands: ``collect``, ``info``, ``validate``, ``view``, ``cache`` and ``envs``."""

from __future__ import annotations

from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from mmds.cli.app import app
from mmds.cli.common import ConfigFileOpt, ConfigOpt, JsonOpt, console, emit, note, out
from mmds.cli.options import command
from mmds.cli.progress import LazyBar
from mmds.record.config import CollectConfig


@app.command(name="collect")
@command(CollectConfig)
def collect_(cfg: CollectConfig, config: ConfigFileOpt = "", as_json: JsonOpt = False) -> None:
    """Record multi-modal episodes to a LeRobot v3 dataset and/or ROS 2 MCAP files (crash-safe, parallel)."""
    from mmds.record import collect

    with LazyBar(cfg.episodes * cfg.max_steps, "frames", "collecting", console, rate=True) as advance:
        summary = collect(cfg, progress=advance)
    if as_json:
        return emit(summary)
    out.print(f"[bold green]collected[/] {summary['new_episodes']} new episodes ({summary['episodes']} in all), "
              f"{summary['frames']} frames, {summary['bytes'] / 2**20:.1f} MiB, {summary['seconds']:.1f} s "
              f"-> {', '.join(summary['formats'])}" + (f" (on {summary['ray_nodes']} Ray nodes)"
                                                       if summary.get("ray_nodes") else ""))
    out.print(f"dataset: {summary['out']}")
    note(summary.get("notes", []))


@app.command()
def info(
    root: Annotated[str, typer.Argument(help="Dataset folder.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print the full description as JSON.")] = False,
    config: ConfigOpt = "",
) -> None:
    """Streams, episodes, frames, size on disk, condition and spec of a dataset."""

    from mmds.datasets.info import dataset_info

    d = dataset_info(root)
    if as_json:
        return emit(d)
    out.print(f"[bold]{escape(d['root'])}[/]  {d['env']} · condition {d['condition']} · profile {d['profile']} · "
              f"{d['fps']:g} fps (LeRobot {d['lerobot_fps']}) · {', '.join(d['formats'])}")
    out.print(f"{d['episodes']} episodes, {d['frames']} frames, {d['events']} events, "
              f"{d['bytes'] / 2**20:.1f} MiB (" + ", ".join(f"{k} {v / 2**20:.1f}" for k, v in
                                                      d["bytes_by_part"].items()) + ")")
    table = Table(title="streams")
    for col in ("key", "modality", "shape", "dtype", "unit"):
        table.add_column(col)
    for st in d["streams"]:
        table.add_row(st["key"], st["modality"], "x".join(map(str, st["shape"])), st["dtype"], st["unit"])
    out.print(table)
    for cam in d["cameras"]:
        K = cam.get("K")
        fov = f", fovy {cam['fovy_deg']:g} deg" if "fovy_deg" in cam else ""
        intr = f", fx={K[0][0]:.2f}, fy={K[1][1]:.2f}, cx={K[0][2]:.1f}, cy={K[1][2]:.1f}" if K else \
            " (no camera info)"
        out.print(f"camera {cam['name']}: {cam['width']}x{cam['height']}{fov}{intr}")
    if d["lerobot_video_backend"] != "torchcodec":
        out.print("[yellow]FFmpeg's shared libraries are missing, so torchcodec (LeRobotDataset's default video "
                  "backend) cannot load here: read with LeRobotDataset(repo_id, root=DIR, video_backend=\"pyav\") "
                  "(mmds itself needs neither; scripts/bootstrap.sh installs them on Debian 12)[/]")
    if d["unmerged_episodes"]:
        out.print(f"[yellow]{len(d['unmerged_episodes'])} finished episodes are not merged yet: "
                  "run `mmds collect --resume`[/]")


@app.command()
def validate(
    root: Annotated[str, typer.Argument(help="Dataset folder.")],
    repair: Annotated[bool, typer.Option("--repair", help="Finish or discard interrupted work and truncate to "
                                         "the longest valid prefix of episodes.")] = False,
    config: ConfigOpt = "",
    as_json: JsonOpt = False,
) -> None:
    """Check a dataset against its meta/mmds.json (exit 1 when anything is wrong)."""
    from mmds.datasets import validate as V

    if repair:
        result = V.repair(root)
        if not as_json:
            out.print(f"repaired: merged {len(result['merged'])} staged episodes, kept {result['kept_episodes']} "
                      f"episodes, removed {len(result['removed'])} leftovers")
        report = result["report"]
    else:
        report = V.validate(root).to_dict()
    if as_json:
        emit(result if repair else report)
        if not report["ok"]:
            raise typer.Exit(1)
        return
    for w in report["warnings"]:
        out.print(f"[yellow]warning:[/] {escape(w)}")
    for e in report["errors"]:
        out.print(f"[red]error:[/] {escape(e)}")
    if report["ok"]:
        out.print(f"[bold green]valid[/]: {report['episodes']} episodes, {report['frames']} frames")
    else:
        bad = report["first_bad_episode"]
        out.print(f"[bold red]invalid[/]: {len(report['errors'])} problems"
                  + (f"; episodes from {bad} on are affected" if bad is not None else "")
                  + ("" if repair else " (`mmds validate --repair` truncates to the valid prefix)"))
        raise typer.Exit(1)


@app.command()
def view(
    root: Annotated[str, typer.Argument(help="Dataset folder.")],
    episode: Annotated[int, typer.Option(help="Episode index.")] = 0,
    out_dir: Annotated[str, typer.Option("--out", help="Where to write the PNG and MP4 (default DIR/views).")] = "",
    config: ConfigOpt = "",
) -> None:
    """A contact sheet (PNG) and a video (MP4) of every modality of one episode."""
    from mmds.datasets.view import view as run_view

    r = run_view(root, episode, out_dir or None)
    out.print(f"contact sheet: {r['contact_sheet']}")
    out.print(f"video:         {r['video']}  ({r['frames']} frames: {', '.join(r['streams'])})")


@app.command()
def envs() -> None:
    """List the tasks, conditions, event presets and visual profiles."""
    from mmds.envs import CONDITIONS, dmc_tasks
    from mmds.envs.families import registered_families
    from mmds.envs.renderer import PROFILES
    from mmds.sensors import EVENT_PRESETS

    table = Table(title="mmds tasks")
    table.add_column("task")
    table.add_column("action repeat", justify="right")
    from mmds.envs.registry import default_action_repeat, parse_env_id

    for t in dmc_tasks():
        table.add_row(t, str(default_action_repeat(parse_env_id(t)[0])))
    for fam in registered_families().values():  # every other family: how its ids are written
        if fam.prefix != "dmc":
            table.add_row(fam.usage, fam.note)
    out.print(table)
    out.print("conditions:    " + ", ".join(CONDITIONS) + "  (combine with '+'; nav also layouts=train|test|SEED)")
    out.print("event presets: " + ", ".join(EVENT_PRESETS))
    out.print("profiles:      " + ", ".join(PROFILES))


@app.command()
def cache(
    root: Annotated[str, typer.Argument(help="Dataset folder.")],
    config: ConfigOpt = "",
) -> None:
    """Build (or check) the decoded training cache of a dataset (DIR/.mmds/cache)."""
    from mmds.datasets.cache import load_cache

    c = load_cache(root)
    size = sum(f.stat().st_size for f in c.path.iterdir())
    out.print(f"cache {c.path}: {c.n_frames} frames, {len(c.image_keys)} image streams, {size / 2**20:.1f} MiB")
