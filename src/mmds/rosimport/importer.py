"""``mmds import BAG… --fps F --out DIR``: ROS bags -> the LeRobot v3 + sidecar dataset ``collect`` writes.

Two passes over each group of bags (one group per bag with ``split: bag``; all bags as one
timeline with ``split: gap``):

1. :mod:`~mmds.rosimport.scan` decodes every mapped message except images into compact columns
   and freezes them per topic on the chosen time base (:mod:`~mmds.rosimport.topics`);
   :mod:`~mmds.rosimport.plan` cuts the group into episodes and lays out each episode's frame
   times at ``fps`` (no I/O); :mod:`~mmds.rosimport.describe` turns what pass one saw into the
   dataset's streams, features and spec, and the alignment report;
2. :mod:`~mmds.rosimport.write` decodes the images some frame shows, in bag order, and stages each
   episode as its frames complete.

Memory: the decoded events (13 bytes each, plus 8 for their sorted times) and low-dimensional
values of one group of bags; never the raw messages or images. Nothing read from a bag sizes an
allocation unchecked: the frame rate is capped (``max_fps``, 1000 Hz), an episode's frame count
(``max_frames``, 1,000,000; counted before any frame time is laid out) and an event sensor's side
(:data:`mmds.rosimport.events.MAX_SENSOR_SIDE`).

Episodes are staged and committed as ``collect`` does (:mod:`mmds.datasets.layout`): until the
final commit the folder has no ``meta/mmds.json`` and reads as incomplete (``.mmds/import.json``
marks it; importing into it again replaces it); on an error the output folder is removed. The
alignment report (per stream: samples, used, error mean / max in ms, events kept, events dropped —
outside every frame window or outside the sensor — and ``events_outside``, those of them outside
the sensor) goes into ``meta/mmds.json`` under ``import`` and is returned.
"""

from __future__ import annotations

import contextlib
import gc
import json
import shutil
import sys
import time
from pathlib import Path

from mcap.reader import make_reader

from mmds import fsio
from mmds.datasets import layout
from mmds.datasets.bounded_io import check_mcap
from mmds.datasets.writelock import dataset_writer
from mmds.errors import MmdsError
from mmds.rosimport import describe, plan
from mmds.rosimport.config import ImportConfig
from mmds.rosimport.inspect import open_reader
from mmds.rosimport.mapping import ImportMap, TopicMap, auto_map, load_map
from mmds.rosimport.plan import Episode
from mmds.rosimport.scan import Progress, scan_group
from mmds.rosimport.topics import Scan
from mmds.rosimport.write import EpisodeSink, second_pass
from mmds.versions import versions


def _resolve_map(cfg: ImportConfig, paths: list[Path]) -> tuple[ImportMap, bool]:
    """The import map (``--map`` file, else by message type) with the options' split, and whether it
    was chosen by type; the bags' other topics go into ``unmapped``, with why."""
    reader = open_reader(paths)
    try:
        topics: dict[str, str] = {}
        for c in reader.connections:
            if topics.setdefault(c.topic, c.msgtype) != c.msgtype:
                raise MmdsError(f"topic {c.topic} has type {topics[c.topic]} in one bag and {c.msgtype} in another")
        known = set(reader.typestore.fielddefs)
    finally:
        reader.close()
    imap = load_map(cfg.map, topics, cfg.skip_unknown) if cfg.map else auto_map(topics)
    mapped = {t.topic for t in imap.topics} | {s["topic"] for s in imap.skipped}
    imap.unmapped = [{"topic": t, "type": ty, "reason": "not in the map" if cfg.map else
                      "not a message type mmds imports" if ty in known else
                      "type not defined in the bag and unknown to rosbags"} for t, ty in sorted(topics.items())
                     if t not in mapped]
    if not imap.topics and not imap.skipped:
        raise MmdsError(f"no topic of {', '.join(map(str, paths))} has a type mmds imports ("
                        + "; ".join(f"{u['topic']}: {u['type']}, {u['reason']}" for u in imap.unmapped[:8])
                        + "); see `mmds import --inspect`")
    if cfg.split:
        imap.split = cfg.split
    if cfg.gap_s is not None:
        imap.gap_s = cfg.gap_s
    if imap.split not in ("bag", "gap"):
        raise MmdsError(f"--split {imap.split!r}: choose bag or gap")
    return imap, cfg.map is None


def _mmds_metadata(paths: list[Path]) -> dict | None:
    """The ``mmds.episode`` record of an MCAP written by ``mmds collect`` (None for other bags)."""
    files = [p for q in paths for p in ([q] if q.suffix == ".mcap" else sorted(q.glob("*.mcap")) if q.is_dir() else [])]
    for f in files:
        with contextlib.suppress(Exception), open(f, "rb") as fh:
            check_mcap(f)  # chunks bounded before mcap may inflate them (no summary: a linear read)
            for m in make_reader(fh).iter_metadata():
                if m.name == "mmds.episode":
                    return {k: json.loads(v) if k in ("spec", "episode_index", "seed", "fps") else v
                            for k, v in m.metadata.items()}
    return None


def _prepare_out(root: Path, cfg: ImportConfig) -> bool:
    """Make ``root`` ready (an interrupted import there, with no committed dataset, is replaced);
    returns whether the folder was made here."""
    interrupted = (layout.state_dir(root) / "import.json").is_file() and layout.read_mmds_json(root) is None
    if interrupted and {p.name for p in root.iterdir()} <= {".mmds", "meta", "data", "videos", "images", "events"}:
        shutil.rmtree(root)
    if root.exists() and (not root.is_dir() or any(root.iterdir())):
        raise MmdsError(f"output folder {root} is not empty: choose a new --out")
    created = not root.exists()
    layout.staging_dir(root).mkdir(parents=True, exist_ok=True)
    fsio.write_json_atomic(layout.state_dir(root) / "import.json", {"config": cfg.to_dict(), "command": sys.argv})
    return created


def import_bags(cfg: ImportConfig, progress: Progress = None) -> dict:
    """Import ``cfg.bags`` into ``cfg.out``; returns the summary (with the alignment report).
    ``progress(1)`` is called per message read, in both passes."""
    t_start = time.perf_counter()
    cfg.check()
    paths = [Path(b) for b in cfg.bags]
    imap, automatic = _resolve_map(cfg, paths)
    own = _mmds_metadata(paths)
    root = Path(cfg.out)
    groups = [[p] for p in paths] if imap.split == "bag" else [paths]
    skipped: list[dict] = list(imap.skipped)
    resize = tuple(cfg.size) if cfg.size is not None else None
    scans = []
    for g in groups:
        scans.append(scan_group(g, imap, cfg.skip_unknown, cfg.time, resize, progress))
        skipped.extend(scans[-1].skipped)
    if not any(s.topics for s in scans):
        raise MmdsError("every mapped topic was left out: " + "; ".join(f"{s['topic']}: {s['reason']}"
                                                                        for s in skipped))
    fps = cfg.fps or plan.default_fps([s.topics for s in scans], own, cfg.max_fps)
    source = "by message type" if automatic else str(cfg.map)
    with dataset_writer(root, "mmds import"):  # an interrupted import is replaced: never one still running
        created = _prepare_out(root, cfg)
        try:
            return _import(cfg, root, imap, source, scans, fps, own, skipped, progress, t_start)
        except BaseException:
            gc.collect()
            if created:
                shutil.rmtree(root, ignore_errors=True)
            else:
                for p in list(root.iterdir()):
                    shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink()
            raise


def _plan(cfg: ImportConfig, imap: ImportMap, topics: list[TopicMap], scans: list[Scan],
          fps: float) -> list[Episode]:
    """Every group's episodes, in order; refused when a group lacks a topic or none has an episode."""
    episodes: list[Episode] = []
    for gi, scan in enumerate(scans):
        for t in topics:
            if t.topic not in scan.topics:
                raise MmdsError(f"{scan.bag} has no message on topic {t.topic} (stream {t.stream}): import that bag "
                                "separately or leave the topic out")
        episodes += plan.plan_group(gi, scan.topics, fps, imap.split, imap.gap_s, scan.bag, cfg.max_frames,
                                    scan.base)
    if not episodes:
        raise MmdsError("no episode has data on every mapped stream at once (the streams' time ranges do not "
                        "overlap: try --time receive, or map fewer topics)")
    return episodes


def _import(cfg: ImportConfig, root: Path, imap: ImportMap, source: str, scans: list[Scan], fps: float,
            own: dict | None, skipped: list[dict], progress: Progress, t_start: float) -> dict:
    """Plan, describe, write and commit into the prepared ``root``; returns the summary.
    ``source``: where the map came from; ``t_start``: ``time.perf_counter()`` at the start."""
    topics = [t for t in imap.topics if any(t.topic in s.topics for s in scans)]
    episodes = _plan(cfg, imap, topics, scans, fps)
    depth_max = describe.depth_max(cfg, own)
    _, features, spec = describe.describe(scans, topics, fps, own, cfg, depth_max)
    sink = EpisodeSink(root, fps, features, cfg.codec, depth_max, describe.task_name(cfg, own))
    for gi, scan in enumerate(scans):
        eps = [e for e in episodes if e.group == gi]
        if eps:
            second_pass(list(scan.paths), scan.topics, eps, sink, progress)
    rows = describe.report_rows(topics, scans, episodes)
    bases = sorted({s.base for s in scans})
    record = {"bags": [str(p) for p in cfg.bags], "map": imap.to_dict(), "map_source": source, "time_base": bases,
              "fps": fps, "streams": rows, "skipped": skipped, "unmapped": imap.unmapped}
    meta = layout.dataset_meta(spec, ["lerobot"], cfg.to_dict() | {"seed": None}, list(features), None, versions(),
                               **{"import": record})
    layout.commit(root, meta, True)
    committed = layout.committed_episodes(root)
    return {"out": str(root.resolve()), "episodes": len(committed), "frames": sum(e["frames"] for e in committed),
            "events": sum(sum(e["events"].values()) for e in committed),
            "events_outside": sum(r["events_outside"] for r in rows), "fps": fps, "time_base": bases,
            "map": imap.to_dict(), "map_source": source, "streams": rows, "skipped": skipped,
            "unmapped": imap.unmapped, "bytes": fsio.dir_size(root), "seconds": round(time.perf_counter() - t_start, 2)}
