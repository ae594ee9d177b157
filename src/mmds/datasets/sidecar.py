"""Raw-event sidecar: ``events/<cam>/episode-XXXXXX.parquet`` beside the LeRobot dataset.

Columns: ``frame_index`` (int32: the frame whose interval the event belongs to, i.e. events
with ``t_ns`` in (t_{i-1}, t_i] carry frame index i), ``x``, ``y`` (uint16), ``t_ns``
(int64, simulation time), ``p`` (int8, +1 / -1). LeRobot keeps no asynchronous streams, so
exact event times live here (and in MCAP).
"""

from __future__ import annotations

import numbers
import os
import re
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from mmds.datasets.untrusted import MAX_EVENTS, damaged
from mmds.errors import MmdsRuntimeError
from mmds.sensors.events import EVENT_DTYPE

SCHEMA = pa.schema([("frame_index", pa.int32()), ("x", pa.uint16()), ("y", pa.uint16()), ("t_ns", pa.int64()),
                    ("p", pa.int8())])


def sidecar_path(root: str | Path, camera: str, episode: int) -> Path:
    """``root/events/<camera>/episode-XXXXXX.parquet``; ``camera`` (read from a dataset's JSON, which may
    come from anywhere) must be a plain name, never a path."""
    if not (isinstance(camera, str) and re.fullmatch(r"[A-Za-z0-9_]{1,64}", camera)) \
            or not isinstance(episode, numbers.Integral) or isinstance(episode, bool) or not 0 <= episode < 10**6:
        raise MmdsRuntimeError(f"{root}: event camera {str(camera)[:40]!r} / episode {str(episode)[:12]} is not a "
                               "plain name and index: the dataset's meta/mmds.json is damaged or hostile")
    return Path(root) / "events" / camera / f"episode-{episode:06d}.parquet"


def write_events(path: Path, per_frame: list[np.ndarray]) -> int:
    """Write the raw events of one episode (a list with one array per frame); atomic rename."""
    counts = [len(e) for e in per_frame]
    ev = np.concatenate(per_frame) if per_frame else np.zeros(0, EVENT_DTYPE)
    table = pa.table({"frame_index": np.repeat(np.arange(len(per_frame), dtype=np.int32), counts),
                      "x": ev["x"], "y": ev["y"], "t_ns": ev["t_ns"], "p": ev["p"]}, schema=SCHEMA)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    pq.write_table(table, tmp, compression="zstd")
    os.replace(tmp, path)
    return path.stat().st_size


def read_events(path: str | Path, frames: int | None = None, count: int | None = None,
                sensor: tuple[int, int] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(events structured array (E,), frame_index array (E,)) of one sidecar file.

    A sidecar from someone else is checked before it sizes anything: its schema, its row count
    against the declared ``count`` (from the file's footer, before any column is read), its frame
    indices within ``0..frames-1`` in order, and with ``sensor`` (height, width) px, every event on it.
    A failure is one :class:`MmdsRuntimeError` line naming the file."""
    try:
        pf = pq.ParquetFile(path)
        fields = {f.name: f.type for f in pf.schema_arrow}
        rows = pf.metadata.num_rows
        groups = [pf.metadata.row_group(g).num_rows for g in range(pf.metadata.num_row_groups)]
    except (OSError, ValueError, pa.ArrowException) as exc:
        raise damaged(path, f"not a readable event sidecar ({type(exc).__name__})") from None
    if any(fields.get(f.name) != f.type for f in SCHEMA):
        raise damaged(path, f"columns {', '.join(f'{k} {v}' for k, v in list(fields.items())[:6])} are not "
                            f"{', '.join(f'{f.name} {f.type}' for f in SCHEMA)}")
    if count is not None and rows != count:
        raise damaged(path, f"has {rows} events, meta/mmds.json declares {count}")
    if rows > MAX_EVENTS:
        raise damaged(path, f"has {rows} events, more than {MAX_EVENTS}")
    if sum(groups) != rows or min(groups, default=0) < 0:
        raise damaged(path, f"declares {rows} events, its row groups {sum(groups)}")
    try:  # sized from what is read, never from the footer's declarations
        fi = pf.read(columns=["frame_index"]).column("frame_index").to_numpy().astype(np.int64)
        if len(fi) != rows:
            raise damaged(path, f"holds {len(fi)} events, its footer declares {rows}")
        if frames is not None and rows and (fi.min() < 0 or fi.max() >= frames or np.any(np.diff(fi) < 0)):
            raise damaged(path, f"frame_index runs from {fi.min()} to {fi.max()}, not in order within the "
                                f"episode's frames 0..{frames - 1}")
        t = pf.read(columns=["x", "y", "t_ns", "p"])
        cols = {name: t.column(name).to_numpy() for name in ("x", "y", "t_ns", "p")}
    except (OSError, ValueError, MemoryError, pa.ArrowException) as exc:
        raise damaged(path, f"not a readable event sidecar ({type(exc).__name__})") from None
    if any(len(c) != len(fi) for c in cols.values()):
        raise damaged(path, f"columns of {sorted({len(c) for c in cols.values()})} events, frame_index {len(fi)}")
    ev = np.zeros(len(fi), EVENT_DTYPE)
    for name, col in cols.items():
        if sensor is not None and name in ("x", "y") and len(col) and col.max() >= sensor[name == "x"]:
            raise damaged(path, f"{name} reaches {col.max()}, off the {sensor[1]}x{sensor[0]} sensor")
        ev[name] = col
    return ev, fi.astype(np.int32)
