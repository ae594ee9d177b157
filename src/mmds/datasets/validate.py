"""``mmds validate``: check a dataset folder against ``meta/mmds.json``; ``--repair`` truncates it.

Checks: a pending (interrupted) commit; ``meta/mmds.json``; LeRobot schema vs the spec's feature
list; episodes and frames per episode; video frame counts; timestamps (frame index / fps and the
exact ``t_ns``, strictly increasing); NaN / inf in float columns; the event sidecar (present,
frame indices in range, counts as recorded, times inside the episode); every MCAP file readable
to its end with one message per frame on each image topic and its metadata record; leftovers
(unmerged or partial episodes, orphan files).

A problem in episode ``k`` makes ``k`` and everything after it invalid: ``repair`` keeps the
longest valid prefix of episodes (merging finished staged episodes first).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mmds import fsio
from mmds.datasets import layout, lerobot_io
from mmds.datasets import untrusted as U
from mmds.datasets.cache_video import VIDEO_SLACK
from mmds.datasets.lerobot_read import Tables, read_table
from mmds.datasets.meta import DATASET_FORMAT
from mmds.datasets.sidecar import read_events, sidecar_path
from mmds.datasets.writelock import dataset_writer
from mmds.errors import MmdsError, MmdsRuntimeError


@dataclass
class Report:
    """Problems found; ``first_bad_episode`` is the first episode that fails (None if all pass)."""

    root: str
    errors: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    episodes: int = 0
    frames: int = 0
    first_bad_episode: int | None = None

    @property
    def ok(self) -> bool:
        return not self.errors

    def bad(self, episode: int | None, message: str) -> None:
        self.errors.append(message if episode is None else f"episode {episode}: {message}")
        if episode is not None and (self.first_bad_episode is None or episode < self.first_bad_episode):
            self.first_bad_episode = episode

    def to_dict(self) -> dict:
        return {"root": self.root, "ok": self.ok, "episodes": self.episodes, "frames": self.frames,
                "first_bad_episode": self.first_bad_episode, "errors": self.errors, "warnings": self.warnings}


def validate(root: str | Path) -> Report:
    """Check everything; never writes."""
    root = Path(root)
    rep = Report(str(root))
    if not root.is_dir():
        rep.bad(None, f"{root} is not a folder")
        return rep
    if (layout.state_dir(root) / "swap.json").is_file():
        rep.bad(None, "an interrupted commit is pending: run `mmds validate --repair` or `mmds collect --resume`")
    try:
        meta = layout.read_mmds_json(root)
    except MmdsRuntimeError as exc:  # damaged or mistyped: reported, like every other problem
        rep.bad(None, str(exc))
        return rep
    staged = layout.finished_staged(root)
    partial = list(layout.staging_dir(root).glob("*.partial")) if layout.staging_dir(root).is_dir() else []
    if staged:
        rep.warnings.append(f"{len(staged)} finished episodes are not merged yet (indices {list(staged)[:8]}): "
                            "run `mmds collect --resume` or `mmds validate --repair`")
    if partial:
        rep.warnings.append(f"{len(partial)} partial episodes from an interrupted run will be discarded")
    if meta is None and (layout.state_dir(root) / "import.json").is_file():
        rep.bad(None, "no meta/mmds.json: an interrupted `mmds import` (run the same import again: it replaces the "
                      "folder)")
        return rep
    if meta is None:
        rep.bad(None, "no meta/mmds.json: not a committed mmds dataset (interrupted before its first commit? "
                      "run `mmds collect --resume` or `mmds validate --repair`)")
        return rep
    episodes = meta.get("episodes", [])
    rep.episodes, rep.frames = len(episodes), sum(e["frames"] for e in episodes)
    for i, e in enumerate(episodes):
        if e["episode_index"] != i:
            rep.bad(i, f"listed as episode {e['episode_index']}: episodes must be numbered 0..n-1")
    if "lerobot" in meta.get("formats", []):
        try:  # before lerobot reads through it: templates inside the dataset, bounded shapes
            info = U.read_info(root)
        except MmdsError as exc:
            rep.bad(None, str(exc))
        else:
            _check_lerobot(root, meta, info, rep)
    _check_sidecars(root, meta, rep)
    if "mcap" in meta.get("formats", []):
        _check_mcap(root, meta, rep)
    _check_orphans(root, episodes, rep)
    return rep


def _check_lerobot(root: Path, meta: dict, info: dict, rep: Report) -> None:
    """The LeRobot part as LeRobotDataset reads it (its tables, tasks and videos), through pyarrow and PyAV
    (:mod:`mmds.datasets.lerobot_read`: no torch to import)."""
    try:
        tables = Tables(root)
        read_table(root, "meta/tasks.parquet")
        stats = root / "meta" / "stats.json"
        if stats.exists():  # LeRobotDataset loads it too (lerobot's json writes NaN for an undefined statistic)
            try:
                json.loads(U.read_capped(stats, U.MAX_INFO_JSON, root))
            except (ValueError, RecursionError):
                raise U.damaged(stats, "not readable JSON") from None
    except MmdsError as exc:
        rep.bad(None, f"LeRobot dataset does not read: {exc}")
        return
    try:  # a value the checks above leave unchecked is a finding, not a crash
        _check_lerobot_content(meta, tables, rep)
    except Exception as exc:  # noqa: BLE001
        rep.bad(None, f"LeRobot dataset does not read: {type(exc).__name__}: {str(exc).splitlines()[0][:200]}")


def _check_lerobot_content(meta: dict, tables: Tables, rep: Report) -> None:
    episodes, features = meta["episodes"], tables.features
    want = set(meta.get("features", []))
    have = set(features) - {"timestamp", "frame_index", "episode_index", "index", "task_index"}
    if want and want != have:
        rep.bad(None, f"LeRobot features {sorted(have ^ want)} differ from meta/mmds.json")
    total = len(tables.episodes)
    if total != len(episodes):
        rep.bad(min(total, len(episodes)), f"LeRobot has {total} episodes, meta/mmds.json lists {len(episodes)}")
    floats = [k for k, ft in features.items() if ft["dtype"] in ("float32", "float64")]
    for e in episodes[:total]:
        i = e["episode_index"]
        length = tables.episodes[i]["length"]
        if length != e["frames"]:
            rep.bad(i, f"{length} LeRobot frames, {e['frames']} recorded")
            continue
        if not np.array_equal(tables.values("episode_index", i).reshape(-1), np.full(length, i)) or \
                not np.array_equal(tables.values("frame_index", i).reshape(-1), np.arange(length)):
            rep.bad(i, "frame indices are not 0..n-1 in order")
            continue
        if "t_ns" in features:
            t = tables.values("t_ns", i).reshape(-1)
            if np.any(np.diff(t) <= 0) or t[0] != e["t_ns_first"] or t[-1] != e["t_ns_last"]:
                rep.bad(i, "t_ns timestamps are not strictly increasing from the recorded first to last")
        for k in floats:
            if not np.isfinite(np.asarray(tables.values(k, i), dtype=np.float64)).all():
                rep.bad(i, f"{k} has NaN or inf")
    _check_videos(tables, rep)


def _check_videos(tables: Tables, rep: Report) -> None:
    import av

    root, info = tables.root, tables.info
    for key in tables.video_keys:
        need: dict[Path, int] = {}
        for i, e in enumerate(tables.episodes):
            try:
                path = U.video_file(root, info, key, e.get(f"videos/{key}/chunk_index"),
                                    e.get(f"videos/{key}/file_index"), root / "meta" / "episodes")
            except MmdsError as exc:
                rep.bad(i, f"video of {key}: {exc}")
                continue
            need[path] = need.get(path, 0) + int(e["length"])
        h, w = info["features"][key]["shape"][:2]
        for path, n in need.items():
            if not path.is_file():
                rep.bad(None, f"missing video {path.relative_to(root)}")
                continue
            try:
                with av.open(str(path)) as c:
                    size = (c.streams.video[0].codec_context.height, c.streams.video[0].codec_context.width)
                    frames = sum(1 for _ in c.demux(c.streams.video[0]) if _.size)
            except Exception as exc:  # a truncated or corrupt video
                rep.bad(None, f"video {path.relative_to(root)} is unreadable ({type(exc).__name__})")
                continue
            if size != (h, w):
                rep.bad(None, f"video {path.relative_to(root)} is {size[1]}x{size[0]} px, meta/info.json declares "
                              f"{w}x{h}")
            if frames < n:
                rep.bad(None, f"video {path.relative_to(root)} has {frames} frames, episodes need {n}")
            elif frames > n + VIDEO_SLACK:
                rep.bad(None, f"video {path.relative_to(root)} has {frames} frames, its episodes declare {n}")


def _check_sidecars(root: Path, meta: dict, rep: Report) -> None:
    cams = {c["name"]: (c["height"], c["width"]) for c in meta["spec"].get("cameras", [])}
    for e in meta["episodes"]:
        i = e["episode_index"]
        for cam in e.get("event_cameras", []):
            try:
                p = sidecar_path(root, cam, i)
                if not p.is_file():
                    raise MmdsRuntimeError(f"event sidecar {p.relative_to(root)} is missing")
                if cam not in e.get("events", {}):
                    raise MmdsRuntimeError(f"event sidecar {cam} has no recorded event count")
                if cam not in cams:
                    raise MmdsRuntimeError(f"event camera {cam} is not among spec.cameras")
                ev, fi = read_events(p, frames=e["frames"], count=e["events"][cam], sensor=cams[cam])
            except MmdsError as exc:
                rep.bad(i, str(exc))
                continue
            if len(ev) and (ev["t_ns"].min() < e["t_ns_first"] - 10**10 or ev["t_ns"].max() > e["t_ns_last"]):
                rep.bad(i, f"event sidecar {cam} has times outside the episode")


def _check_mcap(root: Path, meta: dict, rep: Report) -> None:
    from mcap.reader import make_reader

    from mmds.datasets.bounded_io import check_mcap

    for e in meta["episodes"]:
        i = e["episode_index"]
        p = layout.mcap_path(root, i)
        if not p.is_file():
            rep.bad(i, f"missing {p.relative_to(root)}")
            continue
        try:
            check_mcap(p)  # an untrusted file: its chunks inflate within bounds before mcap reads them
            with open(p, "rb") as fh:
                reader = make_reader(fh)
                summary = reader.get_summary()
                if summary is None or summary.statistics is None:
                    raise ValueError("no summary section (truncated)")
                counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
                fh.seek(0)
                n_read = sum(1 for _ in make_reader(fh).iter_messages())
                fh.seek(0)
                records = [m.metadata for m in make_reader(fh).iter_metadata() if m.name == "mmds.episode"]
        except MmdsRuntimeError as exc:  # refused by check_mcap
            rep.bad(i, str(exc).replace(str(p), str(p.relative_to(root)), 1))
            continue
        except Exception as exc:
            rep.bad(i, f"{p.relative_to(root)} is not a complete MCAP file ({type(exc).__name__}: {str(exc)[:120]})")
            continue
        if n_read != summary.statistics.message_count:
            rep.bad(i, f"{p.relative_to(root)}: {n_read} messages readable, summary says "
                       f"{summary.statistics.message_count}")
        short = [t for t, n in counts.items() if t.endswith("image_raw") and n != e["frames"]]
        if short:
            rep.bad(i, f"{p.relative_to(root)}: {short[0]} has {counts[short[0]]} messages for {e['frames']} frames")
        if not records:
            rep.bad(i, f"{p.relative_to(root)} lacks its mmds.episode metadata record")
        for problem in _episode_record_problems(records[0] if records else {}, i):
            rep.bad(i, f"{p.relative_to(root)}: mmds.episode {problem}")


def _episode_record_problems(record: dict, index: int) -> list[str]:
    """What is wrong with an MCAP file's ``mmds.episode`` record (text values, some of them JSON):
    ``episode_index`` (this episode's), ``seed`` (whole or null), ``env`` / ``condition`` (text),
    ``fps`` (a rate in Hz), ``spec`` (a JSON mapping)."""
    if not record:
        return []
    out, kinds = [], {"episode_index": "json", "seed": "json", "env": "text", "condition": "text", "fps": "json",
                      "spec": "json"}
    for k, kind in kinds.items():
        v = record.get(k)
        if not isinstance(v, str) or len(v) > 1 << 22:
            out.append(f"{k} is missing")
            continue
        if kind == "json":
            try:
                v = json.loads(v)
            except (ValueError, RecursionError):
                out.append(f"{k} {v[:40]!r} is not JSON")
                continue
        if k == "episode_index" and (not U.is_int(v) or v != index):
            out.append(f"episode_index {str(v)[:20]} is not {index}")
        elif k == "seed" and v is not None and not U.is_int(v):
            out.append(f"seed {str(v)[:20]} is not a whole number")
        elif k == "fps" and (not U.is_number(v) or not 0 < v <= U.MAX_FPS):
            out.append(f"fps {str(v)[:20]} is not a frame rate in Hz")
        elif k == "spec" and not isinstance(v, dict):
            out.append("spec is not a mapping")
    return out


def _episode_files(root: Path) -> list[Path]:
    """The per-episode files (``mcap/episode-*.mcap``, ``events/<cam>/episode-*.parquet``) in the dataset's
    own folders (a linked folder is refused: :func:`layout.episode_file_dirs`); links are listed, not followed."""
    out = []
    for folder in layout.episode_file_dirs(root):
        out += sorted(folder.glob("episode-*.mcap" if folder.name == "mcap" and folder.parent == root
                                  else "episode-*.parquet"))
    return out


def _check_orphans(root: Path, episodes: list[dict], rep: Report) -> None:
    n = len(episodes)
    try:
        files = _episode_files(root)
    except MmdsError as exc:  # a linked mcap/ or events/<cam>/: reported, never listed
        rep.bad(None, str(exc))
        return
    orphans = [p for p in files if (i := layout.episode_index(p.stem)) is None or i >= n]
    if orphans:
        rep.warnings.append(f"{len(orphans)} files belong to no committed episode (e.g. "
                            f"{orphans[0].relative_to(root)}): `--repair` removes them")


def repair(root: str | Path) -> dict:
    """Finish or discard interrupted work and truncate to the longest valid prefix of episodes."""
    with dataset_writer(root, "mmds validate --repair"):
        return _repair(Path(root))


def _repair(root: Path) -> dict:
    removed = layout.clean_interrupted(root)
    merged: list[int] = []
    meta = _commit_meta(root) if layout.finished_staged(root) else None
    if meta is not None:
        merged = layout.commit(root, meta, "lerobot" in meta.get("formats", ()))
    rep = validate(root)
    kept = rep.episodes
    if rep.first_bad_episode is not None:
        kept = rep.first_bad_episode
        _truncate(root, kept)
    episodes = len(layout.committed_episodes(root))
    for p in _episode_files(root):  # the dataset's own folders only; a link is removed, never followed
        i = layout.episode_index(p.stem)
        if i is None or i >= episodes:
            layout.unlink_entry(p)
            removed.append(str(p.relative_to(root)))
    return {"merged": merged, "kept_episodes": kept, "removed": removed, "report": validate(root).to_dict()}


def _commit_meta(root: Path) -> dict | None:
    """The metadata to commit staged episodes with: the dataset's own, else the one its collection
    saved in ``.mmds/collect.json`` before recording (None: leave them for ``mmds collect --resume``)."""
    meta = layout.read_mmds_json(root)
    if meta is None:
        saved = layout.state_dir(root) / "collect.json"
        try:
            meta = json.loads(U.read_capped(saved, U.MAX_MMDS_JSON)).get("dataset") if saved.is_file() else None
        except (MmdsError, ValueError, RecursionError, AttributeError):
            meta = None
    if not isinstance(meta, dict) or meta.get("format") != DATASET_FORMAT:
        return None
    return {k: v for k, v in meta.items() if k != "episodes"}


def _truncate(root: Path, keep: int) -> None:
    """Keep episodes 0..keep-1 (LeRobot part through lerobot's own delete_episodes)."""
    meta = layout.read_mmds_json(root)
    n = len(meta["episodes"])
    if "lerobot" in meta.get("formats", []) and keep < n:
        from lerobot.datasets.dataset_tools import delete_episodes

        new = layout.state_dir(root) / "merge.tmp"
        ds = lerobot_io.open_dataset(root)
        with lerobot_io.quiet_lerobot():
            if keep == 0:
                new.mkdir(parents=True)
            else:
                delete_episodes(ds, list(range(keep, ds.meta.total_episodes)), output_dir=new,
                                repo_id=lerobot_io.REPO_ID)
        meta["episodes"] = meta["episodes"][:keep]
        layout.write_mmds_json(new / "meta" / "mmds.json", meta)
        fsio.write_json_atomic(layout.state_dir(root) / "swap.json", {"new": str(new)})
        layout.roll_forward(root)
        if keep == 0:
            for name in layout.LEROBOT_DIRS:
                shutil.rmtree(root / name, ignore_errors=True)
    else:
        meta["episodes"] = meta["episodes"][:keep]
        layout.write_mmds_json(layout.mmds_json_path(root), meta)
