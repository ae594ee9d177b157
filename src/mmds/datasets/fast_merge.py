"""Fast path for appending one-episode LeRobot v3 datasets to a dataset built the same way.

``lerobot.datasets.aggregate.aggregate_datasets`` loads every source's metadata through
``datasets.Dataset.from_parquet`` (~1.5 s per source here) and re-packs data and videos, so
merging N staged episodes costs seconds per episode. Our sources are all one-episode datasets
with identical features, and the merged dataset keeps **one data file and one video file per
episode** (``data/chunk-CCC/file-FFF.parquet`` with file = episode % 1000, chunk = episode // 1000,
the layout lerobot itself uses once files rotate). Appending is then: hard-link the videos,
rewrite the small data parquet with global ``index`` / ``episode_index``, append re-indexed rows
to ``meta/episodes``, update ``info.json`` totals, and combine stats with lerobot's own
``aggregate_stats``. Every file of the previous merged dataset is reused by link, so a crash-safe
commit still writes a complete new dataset beside the old one. ``benchmarks/bench_merge.py``
measures it against ``aggregate_datasets``; the tests check that plain ``LeRobotDataset`` reads it.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

CHUNK = 1000


def _file_of(episode: int) -> tuple[int, int]:
    return episode // CHUNK, episode % CHUNK


def _link_or_copy(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def _video_keys(info: dict) -> list[str]:
    return [k for k, ft in info["features"].items() if ft["dtype"] == "video"]


def merge_episodes(base: Path | None, sources: list[Path], out: Path) -> None:
    """Write at ``out`` the dataset ``base`` (or nothing) followed by the one-episode ``sources``."""
    from lerobot.datasets.compute_stats import aggregate_stats
    from lerobot.datasets.io_utils import load_stats, write_stats

    out = Path(out)
    first = Path(sources[0] if base is None else base)
    info = json.loads((first / "meta" / "info.json").read_text())
    vkeys = _video_keys(info)
    n_ep = info["total_episodes"] if base is not None else 0
    n_frames = info["total_frames"] if base is not None else 0
    rows = []
    stats = []
    if base is not None:
        base = Path(base)
        for p in sorted(base.glob("data/*/*.parquet")) + sorted(base.glob("videos/*/*/*.mp4")):
            _link_or_copy(p, out / p.relative_to(base))
        old = pa.concat_tables([pq.read_table(p) for p in sorted(base.glob("meta/episodes/*/*.parquet"))])
        for col in ("meta/episodes/chunk_index", "meta/episodes/file_index"):  # all rows go to one file
            i = old.schema.get_field_index(col)
            old = old.set_column(i, old.schema.field(col), pa.array(np.zeros(old.num_rows, np.int64),
                                                                    type=old.schema.field(col).type))
        rows.append(old)
        stats.append(load_stats(base))
    for src in map(Path, sources):
        src_info = json.loads((src / "meta" / "info.json").read_text())
        if src_info["features"] != info["features"] or src_info["fps"] != info["fps"]:
            raise ValueError(f"{src} has other features or fps than the dataset it is merged into")
        chunk, file = _file_of(n_ep)
        data = pq.read_table(src / "data" / "chunk-000" / "file-000.parquet")
        length = data.num_rows
        data = data.set_column(data.schema.get_field_index("index"), data.schema.field("index"),
                               pa.array(np.arange(n_frames, n_frames + length, dtype=np.int64)))
        data = data.set_column(data.schema.get_field_index("episode_index"), data.schema.field("episode_index"),
                               pa.array(np.full(length, n_ep, dtype=np.int64)))
        dst = out / info["data_path"].format(chunk_index=chunk, file_index=file)
        if dst.exists():
            raise ValueError(f"{dst} already exists in the merged dataset: its layout is not one file per episode")
        dst.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(data, dst)
        for key in vkeys:
            _link_or_copy(src / "videos" / key / "chunk-000" / "file-000.mp4",
                          out / info["video_path"].format(video_key=key, chunk_index=chunk, file_index=file))
        ep = pq.read_table(src / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
        updates = {"episode_index": n_ep, "data/chunk_index": chunk, "data/file_index": file,
                   "dataset_from_index": n_frames, "dataset_to_index": n_frames + length,
                   "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
        for key in vkeys:
            updates[f"videos/{key}/chunk_index"] = chunk
            updates[f"videos/{key}/file_index"] = file
        for col, value in updates.items():
            i = ep.schema.get_field_index(col)
            ep = ep.set_column(i, ep.schema.field(col), pa.array([value], type=ep.schema.field(col).type))
        rows.append(ep)
        stats.append(load_stats(src))
        n_ep += 1
        n_frames += length
    episodes = pa.concat_tables(rows, promote_options="none")
    (out / "meta" / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
    pq.write_table(episodes, out / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    shutil.copy2(first / "meta" / "tasks.parquet", out / "meta" / "tasks.parquet")
    info.update(total_episodes=n_ep, total_frames=n_frames, splits={"train": f"0:{n_ep}"})
    (out / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    agg = aggregate_stats([s for s in stats if s])  # keys from a set: sorted, so equal datasets are equal bytes
    write_stats({k: agg[k] for k in sorted(agg)}, out)
    assert pc.max(episodes.column("episode_index")).as_py() == n_ep - 1
