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


def read_events(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(events structured array, frame_index array) of one sidecar file."""
    t = pq.read_table(path)
    ev = np.zeros(t.num_rows, EVENT_DTYPE)
    for name in ("x", "y", "t_ns", "p"):
        ev[name] = t.column(name).to_numpy()
    return ev, t.column("frame_index").to_numpy()
