"""The episode plan of ``mmds import``: from the frozen pass-one topics of a bag group to episodes
— their frame clock and, per frame, which image message it shows, the low-dimensional values and
the slice of events — with no I/O (pure functions of arrays; all times int64 ns).

- The frame rate: the bag's own (an mmds MCAP's record, else the first image topic's median
  receive rate), capped.
- Segments: the group's whole time range (``split: bag``), or the stretches between silences of
  every stream longer than ``gap_s`` (``split: gap``).
- An episode's span inside a segment: where every image and low-dimensional stream has data
  (events alone: from the first to the last event), see :mod:`mmds.rosimport.align`; its frame
  count is checked against a cap before any frame time exists.
- Per frame: images hold the previous sample, low-dimensional streams hold or interpolate, events
  take the windows ``(t_0 - 1/fps, t_{K-1}]`` — a slice of the sorted events (a view, no copy).
"""

from __future__ import annotations

import datetime
import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from mmds.errors import MmdsError, MmdsRuntimeError
from mmds.rosimport import align
from mmds.rosimport.config import MAX_FRAMES
from mmds.rosimport.mapping import camera_name
from mmds.rosimport.topics import TopicData

Span = tuple[int, int]  # (first, last) ns, both included
SAMPLED = ("images", "lowdim", "events")  # the families with samples in time


@dataclass(frozen=True)
class TopicUse:
    """What one episode takes of one topic (for the alignment report)."""

    used: int  # samples some frame shows (images, hold), or that lie inside the frames (interpolate)
    errors_ns: np.ndarray  # (K,) int64 alignment error per frame (empty for events)
    events: int = 0  # events in the episode's windows
    span: tuple[int, int] | None = None  # events: [lo, hi) indices into the topic's sorted events


@dataclass(frozen=True)
class Episode:
    """One planned episode of bag group ``group``: K frames and what each shows."""

    group: int
    bag: str  # the group's bags, for the episode record
    frame_t: np.ndarray  # (K,) int64 ns
    holds: Mapping[str, np.ndarray]  # image topic -> (K,) int64 message index (bag order) per frame
    lowdim: Mapping[str, np.ndarray]  # stream -> (K, D) float64 (topics of one stream concatenated)
    events: Mapping[str, np.ndarray]  # camera -> its events in the windows (a view, sorted by t_ns)
    usage: Mapping[str, TopicUse]  # topic -> what the episode takes of it


# ---- the frame clock -------------------------------------------------------------------------
def default_fps(groups: list[Mapping[str, TopicData]], own: dict | None, max_fps: float) -> float:
    """The frame rate (Hz): an mmds MCAP's own (``own``: its ``mmds.episode`` record), else the first
    image topic's median receive rate (rounded to 0.001 Hz); refused above ``max_fps`` (a corrupt
    clock would otherwise lay out billions of frames)."""
    if own and own.get("fps"):
        fps = own["fps"]
        if not (isinstance(fps, int | float) and 0 < fps <= max_fps):
            raise MmdsRuntimeError(f"the bag's mmds.episode record gives fps {fps!r}, not a frame rate in "
                                   f"(0, {max_fps:g}]: give --fps F")
        return float(fps)
    for topics in groups:
        for r in topics.values():
            if r.family == "images" and len(r.recv) > 1:
                gap = float(np.median(np.diff(np.sort(r.recv))))
                if gap <= 0 or 1e9 / gap > max_fps:
                    raise MmdsRuntimeError(
                        f"topic {r.map.topic}: its images arrive {gap:g} ns apart (median), "
                        f"{'infinitely many' if gap <= 0 else f'{1e9 / gap:.3g}'} frames/s, above the cap of "
                        f"{max_fps:g}: the bag's receive times look corrupt; give --fps F (the frame rate to align "
                        "to), or raise the cap with --max-fps")
                return round(1e9 / gap, 3)
    raise MmdsError("give --fps (the frame rate to align every stream to): there is no image stream to take it from")


# ---- segments and spans ----------------------------------------------------------------------
def segments(times: list[np.ndarray], split: str, gap_s: float) -> list[Span]:
    """(start, end) ns of each stretch of the streams' sorted sample ``times``: one over all of them
    (``split`` bag), or cut where no stream has a sample for more than ``gap_s`` seconds (``gap``:
    each stream's runs, merged; the samples themselves are never merged)."""
    streams = [t for t in times if len(t)]
    if not streams:
        return []
    if split == "gap":
        return align.merge_runs([run for t in streams for run in align.split_at_gaps(t, gap_s * 1e9)], gap_s * 1e9)
    return [(min(int(t[0]) for t in streams), max(int(t[-1]) for t in streams))]


def event_slice(t: np.ndarray, after: int, upto: int) -> tuple[int, int]:
    """[lo, hi) of the sorted event times ``t`` with ``after < t <= upto`` (ns)."""
    return (int(np.searchsorted(t, np.int64(after), side="right")),
            int(np.searchsorted(t, np.int64(upto), side="right")))


def episode_span(continuous: list[np.ndarray], events: list[np.ndarray], seg: Span) -> Span | None:
    """(t0, t_end) ns of an episode inside segment ``seg``: where every continuous stream (its sample
    times ``continuous``, any order) has data; with none, from the first to the last of the sorted
    ``events`` times in ``seg``. None when the streams do not overlap there."""
    a, b = seg
    if not continuous:
        ends = []
        for t in events:
            lo, hi = event_slice(t, a - 1, b)
            if hi > lo:
                ends.append((int(t[lo]), int(t[hi - 1])))
        return (min(e[0] for e in ends), max(e[1] for e in ends)) if ends else None
    firsts, lasts = [], []
    for times in continuous:
        t = times[(times >= a) & (times <= b)]
        if not len(t):
            return None
        firsts.append(int(t.min()))
        lasts.append(int(t.max()))
    t0, t_end = max(firsts), min(lasts)
    return (t0, t_end) if t_end >= t0 else None


def largest_jump(times: Mapping[str, np.ndarray], span: Span) -> tuple[str, int, int]:
    """(name, from ns, to ns) of the longest silence of any of the sorted ``times`` (name -> (N,))
    inside ``span``; ``("", span[0], span[0])`` when none has two samples there."""
    best = ("", span[0], span[0])
    for name, t in times.items():
        t = t[(t >= span[0]) & (t <= span[1])]
        if len(t) > 1:
            i = int(np.argmax(np.diff(t)))
            if t[i + 1] - t[i] > best[2] - best[1]:
                best = (name, int(t[i]), int(t[i + 1]))
    return best


def _iso(t_ns: int) -> str:
    try:
        return datetime.datetime.fromtimestamp(t_ns / 1e9, datetime.UTC).strftime("%Y-%m-%d %H:%M:%S")
    except (OverflowError, OSError, ValueError):  # datetime's own range errors: not an mmds error
        return f"{t_ns} ns"


def too_many_frames(times: Mapping[str, np.ndarray], span: Span, fps: float, n: int, cap: int, bag: str,
                    base: str) -> MmdsRuntimeError:
    """The error for an episode of ``n`` frames over the ``cap``, naming the largest jump of ``times``."""
    topic, a, b = largest_jump(times, span)
    jump = f"; topic {topic} jumps {(b - a) / 1e9:,.0f} s, from {_iso(a)} to {_iso(b)} (a corrupt stamp?)" \
        if topic else ""
    other = "receive" if base == "header" else "header"
    return MmdsRuntimeError(f"{bag}: an episode of {n:,} frames ({(span[1] - span[0]) / 1e9:,.0f} s at {fps:g} "
                            f"fps, {base} time), more than the cap of {cap:,}{jump}: cut it at gaps (--split gap), "
                            f"try --time {other}, lower --fps, or raise the cap with --max-frames")


# ---- per-frame samples -------------------------------------------------------------------------
def image_hold(times: np.ndarray, frame_t: np.ndarray, tol_ns: int) -> tuple[np.ndarray, np.ndarray, int]:
    """(message index in bag order per frame (K,), age ns (K,), how many messages are shown) for an
    image topic with message ``times`` (bag order, (N,)): previous-sample hold."""
    order = np.argsort(times, kind="stable")
    idx, age = align.hold(times[order], frame_t, tol_ns)
    return order[idx], age, len(np.unique(idx))


def lowdim_values(times: np.ndarray, values: np.ndarray, frame_t: np.ndarray, tol_ns: int,
                  mode: str) -> tuple[np.ndarray, np.ndarray, int]:
    """((K, D) values at the frames, error ns (K,), samples used) of a low-dimensional topic
    (``times`` (N,) and ``values`` (N, D) in bag order); ``mode``: hold | interpolate."""
    order = np.argsort(times, kind="stable")
    t, v = times[order], values[order]
    if mode == "hold":
        idx, err = align.hold(t, frame_t, tol_ns)
        return v[np.maximum(idx, 0)], err, len(np.unique(idx))
    vals, err = align.interpolate(t, v, frame_t, tol_ns)
    return vals, err, int(np.sum((t >= frame_t[0] - 1) & (t <= frame_t[-1] + 1)))


def event_windows(t: np.ndarray, frame_t: np.ndarray, fps: float) -> tuple[int, int]:
    """[lo, hi) of the sorted event times ``t`` inside the frames' windows ``(t_0 - 1/fps, t_{K-1}]``."""
    after = int(frame_t[0]) - math.ceil(align.frame_period_ns(fps))  # exact in integers: t > t_0 - 1/fps
    return event_slice(t, after, int(frame_t[-1]))


def covered(spans: list[tuple[int, int]]) -> int:
    """How many indices the ``[lo, hi)`` ranges cover together (overlaps counted once)."""
    n, end = 0, 0
    for lo, hi in sorted(spans):
        lo = max(lo, end)
        if hi > lo:
            n, end = n + hi - lo, hi
    return n


# ---- episodes ----------------------------------------------------------------------------------
def plan_group(group: int, topics: Mapping[str, TopicData], fps: float, split: str = "bag", gap_s: float = 1.0,
               bag: str = "", max_frames: int = MAX_FRAMES, base: str = "header") -> list[Episode]:
    """The episodes of one bag group (``topics``: its frozen pass-one topics, map order) at ``fps``
    Hz: one per segment where every stream has data (``split`` / ``gap_s``: see :func:`segments`).
    ``bag`` and ``base`` (the time base) only name things in errors and records."""
    sampled = [r for r in topics.values() if r.family in SAMPLED]
    continuous = [r.times for r in sampled if r.family != "events"]
    event_t = [r.events.t for r in sampled if r.family == "events"]
    episodes = []
    for seg in segments([r.sample_times() for r in sampled], split, gap_s):
        span = episode_span(continuous, event_t, seg)
        if span is not None:
            episodes.append(plan_episode(group, topics, span, fps, bag, max_frames, base))
    return episodes


def plan_episode(group: int, topics: Mapping[str, TopicData], span: Span, fps: float, bag: str = "",
                 max_frames: int = MAX_FRAMES, base: str = "header") -> Episode:
    """The episode over ``span`` (ns) at ``fps`` Hz; refused over ``max_frames`` frames (counted
    before any frame time is laid out)."""
    cover = not any(r.family in ("images", "lowdim") for r in topics.values())  # events alone
    n = align.frame_count(span[0], span[1], fps, cover)
    if n > max_frames:  # before any array of that length exists
        sampled = {t: r.sample_times() for t, r in topics.items() if r.family in SAMPLED}
        raise too_many_frames(sampled, span, fps, n, max_frames, bag, base)
    frame_t = align.frame_times(span[0], span[1], fps, cover)
    tol = align.tolerance_ns(fps)
    holds, events, usage, parts = {}, {}, {}, {}
    no_error = np.zeros(0, np.int64)
    for topic, r in topics.items():
        if r.family == "images":
            holds[topic], age, used = image_hold(r.times, frame_t, tol)
            usage[topic] = TopicUse(used, age)
        elif r.family == "lowdim":
            vals, err, used = lowdim_values(r.times, r.lowdim.values, frame_t, tol, r.map.align)
            usage[topic] = TopicUse(used, err)
            parts.setdefault(r.map.stream, []).append(vals)
        elif r.family == "events":
            lo, hi = event_windows(r.events.t, frame_t, fps)
            events[camera_name(r.map)] = r.events.events[lo:hi]
            usage[topic] = TopicUse(0, no_error, hi - lo, (lo, hi))
    lowdim = {stream: np.concatenate(vals, axis=1) for stream, vals in parts.items()}
    return Episode(group, bag, frame_t, holds, lowdim, events, usage)
