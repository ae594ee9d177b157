"""``mmds import``: ROS bags into datasets (``--inspect`` to look first)."""

from __future__ import annotations

from typing import Annotated

import typer
from rich.table import Table

from mmds.cli.app import app
from mmds.cli.common import ConfigOpt, JsonOpt, console, emit, out
from mmds.cli.progress import LazyBar
from mmds.errors import MmdsError
from mmds.values import image_size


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
