"""Typer app. Every command parses options, calls one library function and prints results.

User mistakes (:class:`mmds.MmdsError`) print one ``error:`` line and exit with status 2.
"""

from __future__ import annotations

from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from mmds import __version__
from mmds.cli.common import ConfigFileOpt, ConfigOpt, JsonOpt, console, emit, out, warn
from mmds.cli.common import main as _main
from mmds.cli.progress import LazyBar
from mmds.config import command
from mmds.errors import MmdsError
from mmds.record.config import CollectConfig
from mmds.values import csv, frames, image_size, storage_options

app = typer.Typer(
    name="mmds",
    no_args_is_help=True,
    add_completion=False,
    help="Multi-modal datasets and representation pretraining for visual RL.",
)


def _version(value: bool) -> None:
    if value:
        out.print(f"mmds {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Print the version and exit.")
    ] = False,
) -> None:
    """Multi-modal datasets and representation pretraining for visual RL."""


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
    from mmds.envs.renderer import PROFILES
    from mmds.sensors import EVENT_PRESETS

    table = Table(title="mmds tasks")
    table.add_column("task")
    table.add_column("action repeat", justify="right")
    from mmds.envs.registry import default_action_repeat, parse_env_id

    for t in dmc_tasks():
        table.add_row(t, str(default_action_repeat(parse_env_id(t)[0])))
    table.add_row("nav:pointgoal", "1 (0.1 s steps; --env-option layouts=train|test, collision=terminate|count, "
                  "actions=continuous|discrete)")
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


@app.command()
def publish(
    root: Annotated[str, typer.Argument(help="Dataset folder (from `mmds collect`).")],
    url: Annotated[str, typer.Argument(help="Destination: a folder, s3://bucket/prefix, hf://datasets/owner/name "
                                       "or another fsspec URL.")],
    no_validate: Annotated[bool, typer.Option("--no-validate", help="Skip `mmds validate` (not recommended).")]
    = False,
    storage_option: Annotated[list[str], typer.Option("--storage-option", help="Backend option key=value "
                                                      "(repeatable), e.g. endpoint_url=http://127.0.0.1:9000.")]
    = [],  # noqa: B006
    config: ConfigOpt = "",
    as_json: JsonOpt = False,
) -> None:
    """Validate a dataset and publish it: content-addressed objects, then a manifest (written last)."""
    from mmds.datasets.publish import publish as run_publish

    with LazyBar(None, "bytes", "publishing", console) as advance:
        s = run_publish(root, url, check=not no_validate, storage_options=storage_options(storage_option),
                        progress=advance)
    if as_json:
        return emit(s)
    out.print(f"[bold green]published[/] {s['files']} files ({s['bytes'] / 2**20:.1f} MiB) to {s['url']}: uploaded "
              f"{s['uploaded_files']} ({s['uploaded_bytes'] / 2**20:.1f} MiB) in {s['seconds']:.1f} s")
    out.print(f"fingerprint: {s['fingerprint']}")


@app.command()
def pull(
    url: Annotated[str, typer.Argument(help="Where a dataset was published.")],
    root: Annotated[str, typer.Argument(help="New (or empty) folder to download into.")],
    storage_option: Annotated[list[str], typer.Option("--storage-option", help="Backend option key=value.")]
    = [],  # noqa: B006
    config: ConfigOpt = "",
    as_json: JsonOpt = False,
) -> None:
    """Download a published dataset; every file's sha256 is checked before the folder appears."""
    from mmds.datasets.publish import pull as run_pull

    with LazyBar(None, "bytes", "pulling", console) as advance:
        s = run_pull(url, root, storage_options=storage_options(storage_option), progress=advance)
    if as_json:
        return emit(s)
    out.print(f"[bold green]pulled[/] {s['files']} files ({s['bytes'] / 2**20:.1f} MiB), all verified, in "
              f"{s['seconds']:.1f} s")
    out.print(f"dataset: {s['out']}")


@app.command(name="import")
def import_(
    bags: Annotated[list[str], typer.Argument(help="ROS 1 .bag files, ROS 2 bag folders (sqlite3 / MCAP) or .mcap "
                                              "files.")],
    inspect: Annotated[bool, typer.Option("--inspect", help="Only print topics, types, counts and rates; with "
                                          "--map, write a starter map there.")] = False,
    map_file: Annotated[str, typer.Option("--map", help="Map file (topic -> stream), YAML; default: map by "
                                          "message type.")] = "",
    fps: Annotated[float, typer.Option(help="Frame rate every stream is aligned to (default: the first image "
                                       "topic's rate).", show_default=False)] = 0.0,
    out_dir: Annotated[str, typer.Option("--out", help="New dataset folder.")] = "",
    split: Annotated[str, typer.Option(help="Episodes: bag (one per bag) or gap (all bags as one timeline, cut "
                                       "at time gaps). Default: the map's, else bag.")] = "",
    gap: Annotated[float, typer.Option("--gap", help="With --split gap: seconds without messages that end an "
                                       "episode (default: the map's, else 1.0).", show_default=False)] = 0.0,
    time_base: Annotated[str, typer.Option("--time", help="auto (header stamps when every message has one), "
                                           "header or receive.")] = "auto",
    skip_unknown: Annotated[bool, typer.Option("--skip-unknown", help="Leave out (and list) topics of unknown "
                                               "types or encodings, or that do not decode.")] = False,
    depth_max: Annotated[float, typer.Option("--depth-max", help="Depth video range in metres, deeper clips "
                                             "(default 10, or an mmds MCAP's own).", show_default=False)] = 0.0,
    codec: Annotated[str, typer.Option(help="RGB video codec: h264, libsvtav1 or hevc.")] = "h264",
    task: Annotated[str, typer.Option(help="LeRobot task string (default: the bag's name).")] = "",
    size: Annotated[str, typer.Option(help="Resize images to N x N or WxH pixels (camera intrinsics scaled; "
                                      "events keep the sensor's resolution). Default: as recorded.")] = "",
    max_fps: Annotated[float, typer.Option("--max-fps", help="Refuse frame rates above this (Hz): a corrupt stamp "
                                           "or a 1 ns gap must not allocate billions of frames.")] = 1000.0,
    max_frames: Annotated[int, typer.Option("--max-frames", help="Refuse episodes longer than this many frames.")]
    = 1_000_000,
    config: ConfigOpt = "",
    as_json: JsonOpt = False,
) -> None:
    """Turn ROS bags into mmds datasets (LeRobot v3 + event sidecar), aligned to one frame rate."""
    from mmds.rosimport.inspect import inspect_bags, starter_map, write_map

    if inspect:
        topics = inspect_bags(bags)
        chosen = starter_map(topics)["streams"]
        table = Table(title=f"{len(topics)} topics in {', '.join(bags)}")
        for col in ("topic", "type", "messages", "rate (Hz)", "becomes"):
            table.add_column(col, justify="right" if col in ("messages", "rate (Hz)") else "left")
        for t in topics:
            becomes = chosen[t.topic]["stream"] or "[dim]-[/]"
            table.add_row(t.topic, t.msgtype, str(t.count), f"{t.rate_hz:.1f}", becomes)
        out.print(table)
        if map_file:
            out.print(f"starter map: {write_map(topics, map_file)}")
        return
    from mmds.rosimport.importer import ImportConfig, import_bags

    if not out_dir:
        raise MmdsError("give --out DIR (a new folder for the dataset), or --inspect to only list the topics")
    cfg = ImportConfig(bags=tuple(bags), out=out_dir, map=map_file or None, fps=fps or None, split=split or None,
                       gap_s=gap or None, time=time_base, skip_unknown=skip_unknown, depth_max=depth_max or None,
                       codec=codec, task=task or None, size=image_size(size) if size else None,
                       max_fps=max_fps, max_frames=max_frames)
    with LazyBar(None, "messages", "importing", console) as advance:
        s = import_bags(cfg, progress=advance)
    if as_json:
        return emit(s)
    if s["map_source"] == "by message type":
        chose = ", ".join(f"{t} -> {v['stream']}" for t, v in s["map"]["streams"].items())
        out.print(f"mapped by message type: {chose}")
    table = Table(title=f"alignment to {s['fps']:g} fps ({', '.join(s['time_base'])} time)")
    for col in ("topic", "stream", "align", "messages", "used", "error mean (ms)", "error max (ms)", "events",
                "dropped"):
        table.add_column(col, justify="left" if col in ("topic", "stream", "align") else "right")
    for r in s["streams"]:
        ev = r["align"] == "window"
        table.add_row(r["topic"], r["stream"], r["align"], str(r["messages"]), str(r["used"]),
                      f"{r['error']['mean_ms']:.2f}", f"{r['error']['max_ms']:.2f}", str(r["events"]) if ev else "",
                      str(r["events_dropped"]) if ev else "")
    out.print(table)
    if s.get("events_outside"):
        out.print(f"[yellow]events dropped (outside the sensor):[/] {s['events_outside']}")
    for sk in s["skipped"]:
        out.print(f"[yellow]left out[/] {sk['topic']} ({sk['type']}): {sk['reason']}")
    if s["unmapped"]:
        out.print(f"[dim]not imported: {len(s['unmapped'])} topics ("
                  + ", ".join(f"{u['topic']}: {u['reason']}" for u in s["unmapped"][:6])
                  + (", ..." if len(s["unmapped"]) > 6 else "") + ")[/]")
    out.print(f"[bold green]imported[/] {s['episodes']} episodes, {s['frames']} frames, {s['events']} events, "
              f"{s['bytes'] / 2**20:.1f} MiB in {s['seconds']:.1f} s")
    out.print(f"dataset: {s['out']}  (look at it: mmds view {s['out']})")


def spread_text(fs: dict) -> str:
    """The pretraining summary's feature-spread figures in one line (red when collapsed)."""
    colour = "red" if fs["collapsed"] or fs["offset_dominated"] else "green"
    return (f"feature spread [bold {colour}]{fs['relative']:.3g}x[/] the fresh encoder's, direction "
            f"{fs['relative_direction']:.3g}x, on {fs['frames']} frames of {fs['on']} (collapse below 0.1x)"
            + (", COLLAPSED" if fs["collapsed"] else ""))


def main() -> None:
    """Console-script entry point (see :mod:`mmds.cli.common` for the exit statuses)."""
    _main(app)


if __name__ == "__main__":  # python -m mmds.cli.app: run the package's app (train.py registered on it)
    from mmds.cli import main as _package_main

    _package_main()
