"""``mmds import``: ROS bags into datasets (``--inspect`` to look first)."""

from __future__ import annotations

from typing import Annotated

import typer
from rich.table import Table

from mmds.cli.app import app
from mmds.cli.common import ConfigFileOpt, JsonOpt, console, emit, out
from mmds.cli.options import command
from mmds.cli.progress import LazyBar
from mmds.errors import MmdsError
from mmds.rosimport.config import ImportConfig


@app.command(name="import")
@command(ImportConfig)
def import_(
    cfg: ImportConfig,
    inspect: Annotated[bool, typer.Option("--inspect", help="Only print topics, types, counts and rates; with "
                                          "--map, write a starter map there.")] = False,
    config: ConfigFileOpt = "",
    as_json: JsonOpt = False,
) -> None:
    """Turn ROS bags into mmds datasets (LeRobot v3 + event sidecar), aligned to one frame rate."""
    from mmds.rosimport.importer import import_bags
    from mmds.rosimport.inspect import inspect_bags, starter_map, write_map

    if inspect:
        if not cfg.bags:
            raise MmdsError("give at least one bag to inspect")
        topics = inspect_bags(list(cfg.bags))
        chosen = starter_map(topics)["streams"]
        table = Table(title=f"{len(topics)} topics in {', '.join(cfg.bags)}")
        for col in ("topic", "type", "messages", "rate (Hz)", "becomes"):
            table.add_column(col, justify="right" if col in ("messages", "rate (Hz)") else "left")
        for t in topics:
            becomes = chosen[t.topic]["stream"] or "[dim]-[/]"
            table.add_row(t.topic, t.msgtype, str(t.count), f"{t.rate_hz:.1f}", becomes)
        out.print(table)
        if cfg.map:
            out.print(f"starter map: {write_map(topics, cfg.map)}")
        return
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
