"""``mmds import BAG… --fps F --out DIR``: ROS bags -> the LeRobot v3 + sidecar dataset ``collect`` writes.

Two passes over each group of bags (one group per bag with ``split: bag``; all bags as one
timeline with ``split: gap``):

1. every mapped message except images is decoded — low-dimensional values, events (stateful
   packet decoders, fed in bag order; events outside the sensor's width x height are dropped and
   counted there and then), camera info, tf — and every message's header stamp and receive time
   are kept in compact columns (:mod:`mmds.rosimport.buffers`: the values' own bytes, no Python
   object per value); the first image of each topic is decoded to learn its kind and size.
   Then the time base is chosen (``auto``: header stamps when every mapped message has one,
   else receive times), the group is cut into episodes, and each episode's frame times are laid
   out at ``fps`` over the span where every image and low-dimensional stream has data
   (events alone: from the first to the last event), see :mod:`mmds.rosimport.align`. Events are
   kept sorted by time, so an episode's events are a slice (a view, not a copy) written to the
   sidecar one row group at a time;
2. image messages are decoded in bag order — only those some frame shows — and each frame is
   written as soon as its images are in, so memory holds a few images, not the bag.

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
import dataclasses
import gc
import json
import math
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mmds.datasets import layout, lerobot_io
from mmds.datasets.episode_writer import FastEpisodeDataset
from mmds.datasets.features import lerobot_features, to_frame
from mmds.datasets.writelock import dataset_writer
from mmds.errors import MmdsError, MmdsRuntimeError
from mmds.rosimport import align, decode
from mmds.rosimport.buffers import Column
from mmds.rosimport.events import (
    PACKET_ENCODINGS,
    PacketDecoder,
    event_array,
    inside_sensor,
    sensor_size,
    write_sidecar,
)
from mmds.rosimport.inspect import open_reader
from mmds.rosimport.mapping import ImportMap, TopicMap, auto_map, load_map, stream_name
from mmds.sensors.events import EVENT_DTYPE
from mmds.spec import StreamSpec
from mmds.versions import versions

TIME_BASES = ("auto", "header", "receive")
EVENT_BINS = 5
DEFAULT_DEPTH_MAX = 10.0
MAX_FPS = 1000.0  # Hz: the default cap on the frame rate (ImportConfig.max_fps)
MAX_FRAMES = 1_000_000  # the default cap on one episode's frames (ImportConfig.max_frames)


@dataclass
class ImportConfig:
    """Options of ``mmds import`` (``map`` None: map by message type)."""

    bags: tuple[str, ...] = ()
    out: str = "data/imported"
    map: str | None = None
    fps: float | None = None
    split: str | None = None  # bag | gap (default: the map's, else bag)
    gap_s: float | None = None
    time: str = "auto"
    skip_unknown: bool = False
    depth_max: float | None = None
    codec: str = "h264"
    task: str | None = None
    size: tuple[int, int] | None = None  # (height, width) images are resized to; None: as recorded
    max_fps: float = MAX_FPS  # Hz; a higher --fps, or a bag whose images come faster, is refused
    max_frames: int = MAX_FRAMES  # per episode; a longer episode (e.g. a wild timestamp) is refused

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}


@dataclass
class _Topic:
    """Pass-1 record of one mapped topic."""

    map: TopicMap
    stamps: Column | np.ndarray = field(default_factory=lambda: Column(np.int64))  # ns; an array after pass 1
    recv: Column | np.ndarray = field(default_factory=lambda: Column(np.int64))  # ns; an array after pass 1
    kind: str | None = None  # images: rgb | depth | segmentation
    shape: tuple[int, ...] | None = None  # as decoded
    resize: tuple[int, int] | None = None  # (height, width) written
    values: Column | np.ndarray | None = None  # low-dimensional rows (N, D) float64; an array after pass 1
    names: list[str] | None = None
    decoder: PacketDecoder | None = None
    events: Column | np.ndarray = field(default_factory=lambda: Column(EVENT_DTYPE))  # sorted by t after pass 1
    t: np.ndarray | None = None  # events: their t_ns, contiguous (for searchsorted)
    size: tuple[int, int] | None = None  # events: (height, width) of the sensor
    unchecked: bool = False  # events: some were kept before the sensor size was known
    outside: int = 0  # events dropped outside the sensor
    info: dict | None = None  # camera info
    transforms: dict = field(default_factory=dict)
    skipped: str | None = None
    times: np.ndarray | None = None  # chosen time base, per message (bag order)
    spans: list[tuple[int, int]] = field(default_factory=list)  # events: [lo, hi) given to episodes

    @property
    def out_shape(self) -> tuple[int, ...]:
        return (*self.resize, *self.shape[2:]) if self.resize else self.shape


# ---- pass 1 ---------------------------------------------------------------------------------
def _decode_first_pass(rec: _Topic, msg, t_recv: int) -> None:
    tm = rec.map
    rec.recv.append(t_recv)
    rec.stamps.append(decode.stamp_ns(msg, 0))
    fam = tm.family
    if fam == "images":
        if rec.kind is None:
            kind, arr = _image(tm, msg)
            rec.kind, rec.shape = kind, arr.shape
    elif fam == "events":
        _decode_events(rec, msg)
    elif fam == "lowdim":
        vals, names = decode.lowdim(tm.msgtype, msg)
        if rec.names is None:
            rec.names, rec.values = names, Column(np.float64, len(names))
        elif len(vals) != len(rec.names):
            raise MmdsRuntimeError(f"topic {tm.topic}: message {len(rec.values)} has {len(vals)} values, the first had "
                            f"{len(rec.names)} (names {rec.names[:4]}...)")
        rec.values.append(vals)
    elif fam == "camera_info":
        rec.info = rec.info or decode.camera_info(msg)
    elif fam == "tf":
        for k, v in decode.transforms(msg).items():
            rec.transforms.setdefault(k, v)


def _decode_events(rec: _Topic, msg) -> None:
    """Decode one event message into ``rec.events``, dropping (and counting) events off the sensor."""
    tm = rec.map
    encodings = PACKET_ENCODINGS.get(tm.msgtype)
    if encodings is not None:
        rec.decoder = rec.decoder or PacketDecoder(tm.topic, encodings)
        ev = rec.decoder.decode(msg)
        rec.size = rec.size or rec.decoder.size
    else:
        ev = event_array(msg)
        rec.size = rec.size or sensor_size(tm.topic, int(msg.height), int(msg.width))
    if rec.size is None:  # no size in the messages (yet): checked against the camera's after pass 1
        rec.unchecked = rec.unchecked or len(ev) > 0
    else:
        ev, n_out = inside_sensor(ev, rec.size)
        rec.outside += n_out
    rec.events.extend(ev)


def _finish_pass1(recs: dict[str, _Topic]) -> None:
    """Columns -> arrays; every event stream's sensor size known (from its messages, else from the
    camera_info of its camera) and its events inside it."""
    for r in recs.values():
        r.stamps, r.recv = r.stamps.finish(), r.recv.finish()
        if isinstance(r.values, Column):
            r.values = r.values.finish()
    for r in recs.values():
        if r.map.family != "events":
            continue
        r.events = r.events.finish()
        r.size = r.size or _camera_size(recs, r)
        if r.unchecked:
            r.events, n_out = inside_sensor(r.events, r.size)
            r.outside += n_out


def _camera_size(recs: dict[str, _Topic], r: _Topic) -> tuple[int, int]:
    """(height, width) of the camera_info of event stream ``r``'s camera, for messages that give none."""
    cam = stream_name_of(r.map)
    for c in recs.values():
        if c.map.family == "camera_info" and c.info and stream_name_of(c.map) == cam:
            size = sensor_size(c.map.topic, int(c.info["height"]), int(c.info["width"]))
            if size:
                return size
    raise MmdsRuntimeError(f"topic {r.map.topic}: the event messages give no sensor size (width and height 0) and "
                           f"no camera_info of camera {cam} does: map the camera's CameraInfo topic to "
                           f"camera_info.{cam} (--map), or leave the topic out")


def _image(tm: TopicMap, msg) -> tuple[str, np.ndarray]:
    if tm.msgtype.endswith("CompressedImage"):
        return decode.compressed_image(tm.topic, msg)
    return decode.image(tm.topic, msg)


def _bag_error(paths, exc: Exception) -> MmdsError:
    text = str(exc).splitlines()[0] if str(exc) else ""
    return MmdsRuntimeError(f"{', '.join(map(str, paths))}: the bag is truncated or corrupt ({type(exc).__name__}: "
                     f"{text[:160]}); re-record or repair it (e.g. `ros2 bag reindex`)")


def _first_pass(paths: list[Path], imap: ImportMap, skip: bool, skipped: list[dict], progress) -> dict[str, _Topic]:
    reader = open_reader(paths)
    recs: dict[str, _Topic] = {}
    try:
        conns = [c for c in reader.connections if any(t.topic == c.topic for t in imap.topics)]
        if not conns:  # rosbags reads every connection when given none
            return recs
        for t in imap.topics:
            if not any(c.topic == t.topic for c in conns):
                continue
            recs[t.topic] = _Topic(t)
            if t.msgtype not in reader.typestore.fielddefs:
                reason = "its message type is not defined in the bag and rosbags does not know it"
                if not skip:
                    raise MmdsError(f"topic {t.topic}: {t.msgtype}: {reason}; use --skip-unknown to leave it out")
                recs[t.topic].skipped = reason
        try:
            for c, t_recv, raw in reader.messages(connections=conns):
                rec = recs[c.topic]
                if progress:
                    progress(1)
                if rec.skipped:
                    continue
                try:
                    msg = reader.deserialize(raw, c.msgtype)
                except Exception as exc:  # noqa: BLE001 - a message that does not parse as its type
                    err = (f"topic {c.topic} ({c.msgtype}): message {len(rec.recv)} does not deserialise "
                           f"({type(exc).__name__}); the bag is corrupt or the type definition differs")
                    if not skip:
                        raise MmdsRuntimeError(f"{err}; use --skip-unknown to leave the topic out") from None
                    rec.skipped = str(err)
                    continue
                try:
                    _decode_first_pass(rec, msg, int(t_recv))
                except MmdsError as exc:
                    if not skip:  # the same class: bad data stays a runtime error (exit 1)
                        raise type(exc)(f"{exc}" if "--skip-unknown" in str(exc) else
                                        f"{exc}; use --skip-unknown to leave the topic out") from None
                    rec.skipped = str(exc)
        except MmdsError:
            raise
        except Exception as exc:  # noqa: BLE001 - rosbags' reader errors on a damaged file
            raise _bag_error(paths, exc) from None
    finally:
        reader.close()
    for topic, rec in list(recs.items()):
        if rec.skipped:
            skipped.append({"topic": topic, "type": rec.map.msgtype, "reason": rec.skipped})
            del recs[topic]
    _finish_pass1(recs)
    return recs


# ---- time base, episodes, frame times ------------------------------------------------------
def _choose_time_base(recs: dict[str, _Topic], mode: str) -> str:
    if mode != "auto":
        return mode
    return "header" if all(bool(np.all(r.stamps > 0)) for r in recs.values()) else "receive"


def _apply_time_base(recs: dict[str, _Topic], base: str) -> None:
    for r in recs.values():
        stamps, recv = r.stamps, r.recv
        if base == "header" and np.any(stamps <= 0):
            raise MmdsError(f"topic {r.map.topic}: --time header, but its messages carry no header stamp "
                            "(use --time receive or auto)")
        r.times = stamps if base == "header" else recv
        if r.map.family == "events":
            ev = r.events
            if base == "receive" and len(stamps):  # decoders give the header clock: shift to receive time
                ev["t_ns"] += int(recv[0] - stamps[0])
            if len(ev) > 1 and np.any(ev["t_ns"][1:] < ev["t_ns"][:-1]):  # in order already, as a rule
                ev = ev[np.argsort(ev["t_ns"], kind="stable")]
            r.events, r.t = ev, np.ascontiguousarray(ev["t_ns"])


def _continuous(recs: dict[str, _Topic]) -> list[_Topic]:
    return [r for r in recs.values() if r.map.family in ("images", "lowdim")]


def _sorted_times(r: _Topic) -> np.ndarray:
    """A stream's sample times (ns), sorted (events are kept sorted)."""
    return r.t if r.map.family == "events" else np.sort(r.times)


def _segments(recs: dict[str, _Topic], split: str, gap_s: float) -> list[tuple[int, int]]:
    """(start, end) ns of each stretch of the group's samples; ``gap``: cut where no stream has a
    sample for more than ``gap_s`` (each stream's runs, merged: the samples are never merged)."""
    streams = [t for r in recs.values() if r.map.family in ("images", "lowdim", "events")
               if len(t := _sorted_times(r))]
    if not streams:
        return []
    if split == "gap":
        return align.merge_runs([run for t in streams for run in align.split_at_gaps(t, gap_s * 1e9)], gap_s * 1e9)
    return [(min(int(t[0]) for t in streams), max(int(t[-1]) for t in streams))]


def _event_slice(t: np.ndarray, after: int, upto: int) -> tuple[int, int]:
    """[lo, hi) of the sorted event times ``t`` with ``after < t <= upto`` (ns)."""
    return (int(np.searchsorted(t, np.int64(after), side="right")),
            int(np.searchsorted(t, np.int64(upto), side="right")))


def _span(recs: dict[str, _Topic], seg: tuple[int, int]) -> tuple[int, int] | None:
    """(t0, t_end) of an episode inside segment ``seg``: where every continuous stream has data."""
    a, b = seg
    cont = _continuous(recs)
    if not cont:
        ev = [(r.t, *_event_slice(r.t, a - 1, b)) for r in recs.values() if r.map.family == "events"]
        ev = [(t[lo], t[hi - 1]) for t, lo, hi in ev if hi > lo]
        return (min(int(e[0]) for e in ev), max(int(e[1]) for e in ev)) if ev else None
    firsts, lasts = [], []
    for r in cont:
        t = r.times[(r.times >= a) & (r.times <= b)]
        if not len(t):
            return None
        firsts.append(int(t.min()))
        lasts.append(int(t.max()))
    t0, t_end = max(firsts), min(lasts)
    return (t0, t_end) if t_end >= t0 else None


# ---- the import -------------------------------------------------------------------------------
def _resolve_map(cfg: ImportConfig, paths: list[Path]) -> tuple[ImportMap, dict[str, str], bool]:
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
    return imap, topics, cfg.map is None


def _mmds_metadata(paths: list[Path]) -> dict | None:
    """The ``mmds.episode`` record of an MCAP written by ``mmds collect`` (None for other bags)."""
    from mcap.reader import make_reader

    files = [p for q in paths for p in ([q] if q.suffix == ".mcap" else sorted(q.glob("*.mcap")) if q.is_dir() else [])]
    for f in files:
        with contextlib.suppress(Exception), open(f, "rb") as fh:
            for m in make_reader(fh).iter_metadata():
                if m.name == "mmds.episode":
                    return {k: json.loads(v) if k in ("spec", "episode_index", "seed", "fps") else v
                            for k, v in m.metadata.items()}
    return None


def _prepare_out(root: Path, cfg: ImportConfig) -> bool:
    """Make ``root`` ready (an interrupted import there, with no committed dataset, is replaced)."""
    interrupted = (layout.state_dir(root) / "import.json").is_file() and layout.read_mmds_json(root) is None
    if interrupted and {p.name for p in root.iterdir()} <= {".mmds", "meta", "data", "videos", "images", "events"}:
        shutil.rmtree(root)
    if root.exists() and (not root.is_dir() or any(root.iterdir())):
        raise MmdsError(f"output folder {root} is not empty: choose a new --out")
    created = not root.exists()
    layout.staging_dir(root).mkdir(parents=True, exist_ok=True)
    layout.write_json_atomic(layout.state_dir(root) / "import.json", {"config": cfg.to_dict(), "command": sys.argv})
    return created


def import_bags(cfg: ImportConfig, progress=None) -> dict:
    """Import ``cfg.bags`` into ``cfg.out``; returns the summary (with the alignment report)."""
    t_start = time.perf_counter()
    if not cfg.bags:
        raise MmdsError("give at least one bag")
    if cfg.time not in TIME_BASES:
        raise MmdsError(f"--time {cfg.time!r}: choose auto, header or receive")
    if cfg.fps is not None and not cfg.fps > 0:
        raise MmdsError(f"--fps must be positive, got {cfg.fps}")
    if not (cfg.max_fps > 0 and cfg.max_frames >= 1):
        raise MmdsError(f"--max-fps and --max-frames must be positive, got {cfg.max_fps} and {cfg.max_frames}")
    if cfg.fps is not None and cfg.fps > cfg.max_fps:
        raise MmdsError(f"--fps {cfg.fps:g} is above the cap of {cfg.max_fps:g} frames/s: give a lower --fps, or "
                        "raise the cap with --max-fps")
    if cfg.codec not in lerobot_io.CODECS:
        raise MmdsError(f"unknown video codec {cfg.codec!r}: choose one of {', '.join(lerobot_io.CODECS)}")
    paths = [Path(b) for b in cfg.bags]
    imap, topics, automatic = _resolve_map(cfg, paths)
    own = _mmds_metadata(paths)
    root = Path(cfg.out)
    groups = [[p] for p in paths] if imap.split == "bag" else [paths]
    skipped: list[dict] = list(imap.skipped)
    firsts = [_first_pass(g, imap, cfg.skip_unknown, skipped, progress) for g in groups]
    if not any(firsts):
        raise MmdsError("every mapped topic was left out: " + "; ".join(f"{s['topic']}: {s['reason']}"
                                                                        for s in skipped))
    fps = cfg.fps or _default_fps(firsts, own, cfg.max_fps)
    if cfg.size is not None:
        if len(cfg.size) != 2 or min(cfg.size) < 1:
            raise MmdsError(f"--size {cfg.size}: expected N or WxH in pixels")
        for recs in firsts:
            for r in recs.values():
                r.resize = tuple(cfg.size) if r.map.family == "images" else None
    with dataset_writer(root, "mmds import"):  # an interrupted import is replaced: never one still running
        created = _prepare_out(root, cfg)
        try:
            return _write(cfg, root, imap, automatic, groups, firsts, fps, own, skipped, progress, t_start)
        except BaseException:
            gc.collect()
            if created:
                shutil.rmtree(root, ignore_errors=True)
            else:
                for p in list(root.iterdir()):
                    shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink()
            raise


def _default_fps(firsts: list[dict[str, _Topic]], own: dict | None, max_fps: float) -> float:
    """The frame rate (Hz): an mmds MCAP's own, else the first image topic's median receive rate;
    refused above ``max_fps`` (a corrupt clock would otherwise lay out billions of frames)."""
    if own and own.get("fps"):
        fps = own["fps"]
        if not (isinstance(fps, int | float) and 0 < fps <= max_fps):
            raise MmdsRuntimeError(f"the bag's mmds.episode record gives fps {fps!r}, not a frame rate in "
                                   f"(0, {max_fps:g}]: give --fps F")
        return float(fps)
    for recs in firsts:
        for r in recs.values():
            if r.map.family == "images" and len(r.recv) > 1:
                gap = float(np.median(np.diff(np.sort(r.recv))))
                if gap <= 0 or 1e9 / gap > max_fps:
                    raise MmdsRuntimeError(
                        f"topic {r.map.topic}: its images arrive {gap:g} ns apart (median), "
                        f"{'infinitely many' if gap <= 0 else f'{1e9 / gap:.3g}'} frames/s, above the cap of "
                        f"{max_fps:g}: the bag's receive times look corrupt; give --fps F (the frame rate to align "
                        "to), or raise the cap with --max-fps")
                return round(1e9 / gap, 3)
    raise MmdsError("give --fps (the frame rate to align every stream to): there is no image stream to take it from")


@dataclass
class _Episode:
    group: int
    frame_t: np.ndarray
    holds: dict[str, np.ndarray]  # image topic -> message index (bag order) per frame
    lowdim: dict[str, np.ndarray]  # stream -> (K, D)
    events: dict[str, np.ndarray]  # camera -> its events (a view, sorted by t_ns)
    bag: str


def _write(cfg, root, imap, automatic, groups, firsts, fps, own, skipped, progress, t_start) -> dict:
    topics = [t for t in imap.topics if any(t.topic in recs for recs in firsts)]
    report = {t.topic: {"topic": t.topic, "stream": t.stream, "type": t.msgtype, "messages": 0, "used": 0,
                        "align": {"images": "hold", "events": "window", "lowdim": t.align}.get(t.family, "spec"),
                        "errors_ns": [], "events": 0, "events_dropped": 0, "events_outside": 0} for t in topics}
    bases, episodes = [], []
    for gi, recs in enumerate(firsts):
        base = _choose_time_base(recs, cfg.time)
        _apply_time_base(recs, base)
        bases.append(base)
        for name in [t.topic for t in topics]:
            if name not in recs:
                raise MmdsError(f"{', '.join(map(str, groups[gi]))} has no message on topic {name} (stream "
                                f"{report[name]['stream']}): import that bag separately or leave the topic out")
            report[name]["messages"] += len(recs[name].recv)
        for seg in _segments(recs, imap.split, imap.gap_s):
            span = _span(recs, seg)
            if span is None:
                continue
            episodes.append(_plan_episode(gi, recs, span, fps, report, ", ".join(map(str, groups[gi])),
                                          cfg.max_frames, base))
        for name, r in recs.items():
            if r.map.family == "events":
                rep = report[name]
                rep["used"] += len(r.recv)
                rep["events_dropped"] += len(r.events) - _covered(r.spans) + r.outside
                rep["events_outside"] += r.outside
    if not episodes:
        raise MmdsError("no episode has data on every mapped stream at once (the streams' time ranges do not "
                        "overlap: try --time receive, or map fewer topics)")
    depth_max = _depth_max(cfg, own)
    _, features, spec = _describe(firsts, topics, fps, own, cfg, depth_max)
    task = cfg.task or (own["spec"]["env"].split(":", 1)[-1] if own else Path(cfg.bags[0]).stem)
    sink = _Sink(root, fps, features, cfg.codec, depth_max, task)
    for gi, recs in enumerate(firsts):
        eps = [e for e in episodes if e.group == gi]
        if eps:
            _second_pass(groups[gi], recs, eps, sink, progress)
    rows = [_report_row(r) for r in report.values()]
    meta = {"format": "mmds-dataset/1", "spec": spec, "formats": ["lerobot"], "config": cfg.to_dict() | {"seed": None},
            "policy": None, "command": sys.argv, "versions": versions(), "features": sorted(features),
            "import": {"bags": [str(p) for p in cfg.bags], "map": imap.to_dict(), "map_source":
                       "by message type" if automatic else str(cfg.map), "time_base": sorted(set(bases)),
                       "fps": fps, "streams": rows, "skipped": skipped, "unmapped": imap.unmapped}}
    layout.commit(root, meta, True)
    committed = layout.committed_episodes(root)
    return {"out": str(root.resolve()), "episodes": len(committed), "frames": sum(e["frames"] for e in committed),
            "events": sum(sum(e["events"].values()) for e in committed),
            "events_outside": sum(r["events_outside"] for r in rows), "fps": fps, "time_base": sorted(set(bases)),
            "map": imap.to_dict(), "map_source": meta["import"]["map_source"], "streams": rows, "skipped": skipped,
            "unmapped": imap.unmapped,
            "bytes": lerobot_io.dir_size(root), "seconds": round(time.perf_counter() - t_start, 2)}


def _report_row(r: dict) -> dict:
    row = {k: v for k, v in r.items() if k != "errors_ns"}
    row["error"] = align.error_stats(np.concatenate(r["errors_ns"]) if r["errors_ns"] else np.zeros(0))
    return row


def _covered(spans: list[tuple[int, int]]) -> int:
    """How many indices the ``[lo, hi)`` ranges cover together (overlaps counted once)."""
    n, end = 0, 0
    for lo, hi in sorted(spans):
        lo = max(lo, end)
        if hi > lo:
            n, end = n + hi - lo, hi
    return n


def _iso(t_ns: int) -> str:
    import datetime

    try:
        return datetime.datetime.fromtimestamp(t_ns / 1e9, datetime.UTC).strftime("%Y-%m-%d %H:%M:%S")
    except (OverflowError, OSError, ValueError):
        return f"{t_ns} ns"


def _largest_jump(recs: dict[str, _Topic], span: tuple[int, int]) -> tuple[str, int, int]:
    """(topic, from ns, to ns) of the longest silence of any stream inside ``span``."""
    best = ("", span[0], span[0])
    for r in recs.values():
        if r.map.family in ("images", "lowdim", "events"):
            t = _sorted_times(r)
            t = t[(t >= span[0]) & (t <= span[1])]
            if len(t) > 1:
                i = int(np.argmax(np.diff(t)))
                if t[i + 1] - t[i] > best[2] - best[1]:
                    best = (r.map.topic, int(t[i]), int(t[i + 1]))
    return best


def _too_many_frames(recs: dict[str, _Topic], span: tuple[int, int], fps: float, n: int, cap: int, bag: str,
                     base: str) -> MmdsRuntimeError:
    topic, a, b = _largest_jump(recs, span)
    jump = f"; topic {topic} jumps {(b - a) / 1e9:,.0f} s, from {_iso(a)} to {_iso(b)} (a corrupt stamp?)" \
        if topic else ""
    other = "receive" if base == "header" else "header"
    return MmdsRuntimeError(f"{bag}: an episode of {n:,} frames ({(span[1] - span[0]) / 1e9:,.0f} s at {fps:g} "
                            f"fps, {base} time), more than the cap of {cap:,}{jump}: cut it at gaps (--split gap), "
                            f"try --time {other}, lower --fps, or raise the cap with --max-frames")


def _plan_episode(gi: int, recs: dict[str, _Topic], span: tuple[int, int], fps: float, report: dict,
                  bag: str, max_frames: int = MAX_FRAMES, base: str = "header") -> _Episode:
    cover = not _continuous(recs)
    n = align.frame_count(span[0], span[1], fps, cover)
    if n > max_frames:  # before any array of that length exists
        raise _too_many_frames(recs, span, fps, n, max_frames, bag, base)
    frame_t = align.frame_times(span[0], span[1], fps, cover)
    tol = align.tolerance_ns(fps)
    holds, lowdim, events, parts = {}, {}, {}, {}
    for topic, r in recs.items():
        fam, rep = r.map.family, report[topic]
        if fam == "images":
            order = np.argsort(r.times, kind="stable")
            idx, age = align.hold(r.times[order], frame_t, tol)
            holds[topic] = order[idx]
            rep["used"] += len(np.unique(idx))
            rep["errors_ns"].append(age)
        elif fam == "lowdim":
            order = np.argsort(r.times, kind="stable")
            t, v = r.times[order], r.values[order]
            if r.map.align == "hold":
                idx, err = align.hold(t, frame_t, tol)
                vals = v[np.maximum(idx, 0)]
                rep["used"] += len(np.unique(idx))
            else:
                vals, err = align.interpolate(t, v, frame_t, tol)
                rep["used"] += int(np.sum((t >= frame_t[0] - 1) & (t <= frame_t[-1] + 1)))
            rep["errors_ns"].append(err)
            parts.setdefault(r.map.stream, []).append(vals)
        elif fam == "events":  # the windows (t_0 - 1/fps, t_{K-1}]: a slice of the sorted events
            after = int(frame_t[0]) - math.ceil(align.frame_period_ns(fps))  # exact in integers: t > t_0 - 1/fps
            lo, hi = _event_slice(r.t, after, int(frame_t[-1]))
            events[stream_name_of(r.map)] = r.events[lo:hi]
            r.spans.append((lo, hi))
            rep["events"] += hi - lo
    for stream, vals in parts.items():
        lowdim[stream] = np.concatenate(vals, axis=1)
    return _Episode(gi, frame_t, holds, lowdim, events, bag)


def stream_name_of(tm: TopicMap) -> str:
    """The camera name of an image / events / camera_info stream (``images.front_depth`` -> ``front``)."""
    name = tm.stream.split(".", 1)[1] if "." in tm.stream else stream_name(tm.topic)
    return name[: -len("_depth")] if name.endswith("_depth") else name


def _depth_max(cfg: ImportConfig, own: dict | None) -> float:
    if cfg.depth_max:
        return float(cfg.depth_max)
    if own:
        for s in own["spec"].get("streams", []):
            if s["modality"] == "depth" and "max" in s.get("normaliser", {}):
                return float(s["normaliser"]["max"])
    return DEFAULT_DEPTH_MAX


def _describe(firsts, topics: list[TopicMap], fps: float, own: dict | None, cfg: ImportConfig, depth_max: float):
    """(streams, LeRobot features, spec) from what pass 1 saw."""
    recs = {k: v for f in firsts for k, v in f.items()}
    for f in firsts[1:]:
        for k, r in f.items():
            ref = firsts[0].get(k, r)
            if r.out_shape != ref.out_shape:
                raise MmdsRuntimeError(f"topic {k}: images are {ref.out_shape} in one bag and {r.out_shape} in another "
                                "(--size makes them one size)")
            if r.size != ref.size:
                raise MmdsRuntimeError(f"topic {k}: the event sensor is {ref.size} (height, width) in one bag and "
                                       f"{r.size} in another: import the bags separately")
            if r.names != ref.names:
                raise MmdsRuntimeError(f"topic {k}: values {ref.names} in one bag and {r.names} in another: import the "
                                "bags separately")
    own_streams = {s["key"]: s for s in own["spec"]["streams"]} if own else {}
    streams, cameras = [], {}
    lowdim_names: dict[str, list[str]] = {}
    for t in topics:
        r, fam = recs[t.topic], t.family
        if fam == "images":
            cam = stream_name_of(t)
            h, w = r.out_shape[:2]
            cameras.setdefault(cam, {"name": cam, "id": -1, "height": h, "width": w, "topics": []})["topics"].append(
                t.topic)
            if r.kind == "rgb":
                streams.append(StreamSpec(t.stream, "rgb", (h, w, 3), "uint8", "intensity (0-255)",
                                          {"kind": "scale", "scale": 1 / 255}, cam))
            elif r.kind == "depth":
                streams.append(StreamSpec(t.stream, "depth", (h, w), "float32", "m",
                                          {"kind": "clip_scale", "min": 0.0, "max": depth_max}, cam))
            else:
                streams.append(StreamSpec(t.stream, "segmentation", (h, w), "int32", "label", {"kind": "none"}, cam))
        elif fam == "events":
            cam = stream_name_of(t)
            h, w = r.size
            cameras.setdefault(cam, {"name": cam, "id": -1, "height": h, "width": w, "topics": []})["topics"].append(
                t.topic)
            streams.append(StreamSpec(t.stream, "events", (EVENT_BINS, h, w), "float32", "events (voxel)",
                                      {"kind": "event_voxel", "bins": EVENT_BINS}, cam))
        elif fam == "lowdim":
            prefix = stream_name(t.topic)
            names = r.names if sum(x.stream == t.stream for x in topics) == 1 else [f"{prefix}.{n}" for n in r.names]
            lowdim_names.setdefault(t.stream, []).extend(names)
    tf = {k: v for t in topics if t.family == "tf" for k, v in recs[t.topic].transforms.items()}
    for t in topics:
        if t.family == "camera_info":
            info = recs[t.topic].info
            if cfg.size and (info["height"], info["width"]) != tuple(cfg.size):
                info = decode.scale_camera_info(info, tuple(cfg.size))
            cam = cameras.setdefault(stream_name_of(t), {"name": stream_name_of(t), "id": -1, "height": info["height"],
                                                         "width": info["width"], "topics": []})
            cam.update({k: v for k, v in info.items() if k not in ("height", "width")}, camera_info_topic=t.topic)
            for pair, pose in tf.items():
                if pair.endswith("->" + info["frame_id"]) and info["frame_id"]:
                    cam["T_parent_camera"] = {"parent": pair.split("->")[0], "xyz_qxyzw": pose}
    action_dim = 0
    for stream, names in lowdim_names.items():
        if own_streams.get(stream, {}).get("names") and len(own_streams[stream]["names"]) == len(names):
            names = own_streams[stream]["names"]
        if stream == "action":
            action_dim = len(names)
        elif stream in ("state", "physics"):
            streams.append(StreamSpec(stream, stream, (len(names),), "float32" if stream == "state" else "float64",
                                      own_streams.get(stream, {}).get("unit", "message units"), {"kind": "none"},
                                      None, names))
    if own_streams:  # a bag mmds wrote: its streams in the collection's order
        order = list(own_streams)
        streams.sort(key=lambda st: order.index(st.key) if st.key in order else len(order))
    features = lerobot_features(streams, max(action_dim, 1))
    if not action_dim:
        del features["action"]
    elif not own:  # mmds' own bags keep collect's action[i] names
        features["action"]["names"] = lowdim_names["action"]
    if "reward" not in lowdim_names:
        del features["next.reward"]
    features["t_ns"] = {"dtype": "int64", "shape": (1,), "names": None}
    if own:
        spec = {k: v for k, v in own["spec"].items() if k not in ("streams", "fps")}
    else:
        spec = {"env": f"ros:{Path(cfg.bags[0]).name}", "condition": {"name": "real"}, "profile": "real",
                "cameras": list(cameras.values()), "tf": tf,
                "action": {"shape": [action_dim], "names": lowdim_names.get("action")} if action_dim else None,
                "events": {"representation": "voxel", "bins": EVENT_BINS} if any(s.modality == "events"
                                                                                 for s in streams) else None}
    spec.update(streams=[s.to_dict() for s in streams], fps=fps, lerobot_fps=lerobot_io.lerobot_fps(fps),
                source="ros", modalities=sorted({s.modality for s in streams}))
    spec["depth_encoding"] = lerobot_io.depth_encoding(depth_max)
    return streams, features, spec


# ---- pass 2 and writing -----------------------------------------------------------------------
class _Sink:
    """Writes planned episodes frame by frame into staging, then renames each when complete."""

    def __init__(self, root: Path, fps: float, features: dict, codec: str, depth_max: float, task: str):
        self.root, self.fps, self.features, self.codec, self.depth_max = root, fps, features, codec, depth_max
        self.task = task
        self.index = 0

    def write(self, ep: _Episode, images) -> None:
        """``images(k)`` -> {topic: array} for frame ``k`` of ``ep`` (called in order)."""
        name = layout.episode_name(self.index)
        partial = layout.staging_dir(self.root) / f"{name}.partial"
        partial.mkdir(parents=True)
        lr = FastEpisodeDataset(partial / "lerobot", self.fps, self.features, self.codec, self.depth_max,
                                robot_type="ros")
        try:
            n = len(ep.frame_t)
            for k in range(n):
                obs = images(k)
                for stream, dtype in (("state", np.float32), ("physics", np.float64)):
                    if stream in ep.lowdim:
                        obs[stream] = ep.lowdim[stream][k].astype(dtype)
                action = ep.lowdim["action"][k] if "action" in ep.lowdim else np.zeros(0)
                reward = float(ep.lowdim["reward"][k][0]) if "reward" in ep.lowdim else 0.0
                frame = to_frame(obs, action, reward, k == n - 1, self.features, self.task)
                frame["t_ns"] = np.array([ep.frame_t[k]], np.int64)
                lr.add(frame)
            lr.close()
        except BaseException as exc:
            lr.abort()
            import av

            if isinstance(exc, av.error.FFmpegError):  # e.g. images below the encoder's minimum size
                why = str(exc).rsplit(";", 1)[-1].strip()[:120]
                raise MmdsRuntimeError(f"the video encoder refused the images ({exc.strerror}; {why}): choose another "
                                "--size or --codec") from None
            raise
        counts = {cam: write_sidecar(partial / "events" / f"{cam}.parquet", ev, ep.frame_t)
                  for cam, ev in ep.events.items()}
        record = {"episode_index": self.index, "seed": None, "frames": int(n), "t_ns_first": int(ep.frame_t[0]),
                  "t_ns_last": int(ep.frame_t[-1]), "event_cameras": sorted(ep.events), "mcap": False,
                  "events": counts, "bag": ep.bag, "bytes": lerobot_io.dir_size(partial)}
        layout.write_json_atomic(partial / "episode.json", record)
        lerobot_io.fsync_tree(partial)
        os.replace(partial, partial.with_name(name))
        self.index += 1


def _second_pass(paths: list[Path], recs: dict[str, _Topic], episodes: list[_Episode], sink: _Sink, progress) -> None:
    """Decode the shown images in bag order and write each episode as its frames complete."""
    image_topics = [t for t, r in recs.items() if r.map.family == "images"]
    if not image_topics:
        for ep in episodes:
            sink.write(ep, lambda k: {})
        return
    last_use: dict[tuple[str, int], tuple[int, int]] = {}  # image -> (episode, frame) of its last showing
    for e, ep in enumerate(episodes):
        for t in image_topics:
            for k, i in enumerate(ep.holds[t]):
                last_use[(t, int(i))] = (e, k)
    need: dict[str, set[int]] = {t: set() for t in image_topics}  # the images some frame shows
    for t, i in last_use:
        need[t].add(i)
    reader = open_reader(paths)
    cache: dict[tuple[str, int], np.ndarray] = {}
    try:
        conns = [c for c in reader.connections if c.topic in need]
        stream = _decoded_images(reader, paths, conns, recs, need, progress)
        for e, ep in enumerate(episodes):
            def images(k, e=e, ep=ep):
                out = {}
                for t in image_topics:
                    key = (t, int(ep.holds[t][k]))
                    while key not in cache:  # decode ahead (bag order) until this frame's image is in
                        topic, i, arr = next(stream)
                        cache[(topic, i)] = arr
                    out[recs[t].map.stream] = cache[key]
                    if last_use[key] == (e, k):
                        del cache[key]
                return out

            sink.write(ep, images)
    finally:
        reader.close()


def _decoded_images(reader, paths, conns, recs, need, progress):
    counters = {c.topic: -1 for c in conns}
    try:
        for c, _t, raw in reader.messages(connections=conns):
            counters[c.topic] += 1
            i = counters[c.topic]
            if progress:
                progress(1)
            if i not in need[c.topic]:
                continue
            tm = recs[c.topic].map
            rec = recs[c.topic]
            kind, arr = _image(tm, reader.deserialize(raw, c.msgtype))
            if arr.shape != rec.shape:
                raise MmdsRuntimeError(f"topic {c.topic}: image {i} is {arr.shape}, the first was {rec.shape}")
            yield c.topic, i, decode.resize(kind, arr, rec.resize) if rec.resize else arr
    except MmdsError:
        raise
    except Exception as exc:  # noqa: BLE001
        raise _bag_error(paths, exc) from None
