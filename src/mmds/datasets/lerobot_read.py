"""LeRobot v3 read without torch: the tables through pyarrow, one episode's frames through PyAV.

``mmds validate`` and ``mmds view`` check and show a dataset. Opening it through ``LeRobotDataset``
costs them lerobot's import (torch, torchvision, datasets: 6.0 s of start-up on the 2-vCPU dev VM)
for what pyarrow and PyAV do directly: read the parquet tables and decode frames. So they read here,
every value checked as the training cache checks it (:mod:`mmds.datasets.cache` shares these
helpers); tests check that what they read equals ``LeRobotDataset``'s items frame for frame.
Training reads through the decoded cache, users' own code through ``LeRobotDataset``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mmds.datasets import cache_video
from mmds.datasets import untrusted as U
from mmds.errors import MmdsError

# lerobot.datasets.depth_utils.DEPTH_QMAX: the largest 12-bit depth code (a test checks they agree)
DEPTH_QMAX = 4095


def read_table(root: Path, pattern: str):
    """The parquet files ``root/pattern`` (each resolved inside the dataset) as one pyarrow table."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    paths = [U.inside(root, str(p.relative_to(root)), root, "a parquet file") for p in sorted(root.glob(pattern))]
    if not paths:
        raise MmdsError(f"the dataset has no {pattern} (LeRobot v3 files): is it empty or still being written?")
    try:
        return pa.concat_tables([pq.read_table(p) for p in paths])
    except (OSError, pa.ArrowException) as exc:
        raise U.damaged(root / pattern, f"not readable parquet files of one schema ({type(exc).__name__})") from None


def column(table, name: str, where: Path):
    if name not in table.column_names:
        raise U.damaged(where, f"no column {name!r}, which meta/info.json declares")
    return table.column(name)


def episode_rows(episodes, n: int, where: Path) -> list[dict]:
    """LeRobot's episode rows, sorted, each checked: indices 0..E-1, rows ``[from, to)`` tiling ``0..n``,
    ``length = to - from``."""
    need = ("episode_index", "dataset_from_index", "dataset_to_index", "length")
    missing = [k for k in need if k not in episodes.column_names]
    if missing:
        raise U.damaged(where, f"no column {missing[0]!r}")
    rows = sorted(episodes.to_pylist(), key=lambda e: e["episode_index"] if U.is_int(e["episode_index"]) else -1)
    at = 0
    for i, e in enumerate(rows):
        if not all(U.is_int(e[k]) for k in need) or e["episode_index"] != i or e["dataset_from_index"] != at \
                or not at < e["dataset_to_index"] <= n or e["length"] != e["dataset_to_index"] - at:
            raise U.damaged(where, f"episode row {i} ({', '.join(f'{k} {str(e[k])[:12]}' for k in need)}) does not "
                                   f"follow the rows before it within the {n} data rows")
        at = e["dataset_to_index"]
    if at != n:
        raise U.damaged(where, f"episodes cover {at} of the {n} data rows")
    return rows


def numeric(col) -> np.ndarray:
    """An Arrow column (scalars or fixed-size lists) -> (N, D) or (N,) numpy array."""
    import pyarrow as pa

    if pa.types.is_fixed_size_list(col.type) or pa.types.is_list(col.type):
        flat = col.flatten().to_numpy(zero_copy_only=False)
        return flat.reshape(len(col), -1)
    return col.to_numpy(zero_copy_only=False)


class Tables:
    """A LeRobot v3 dataset's ``meta/info.json`` (checked), data rows (sorted by ``index``) and episode rows."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.info = U.read_info(self.root)  # templates inside the dataset, bounded shapes, finite depth ranges
        data = read_table(self.root, "data/*/*.parquet")
        order = np.argsort(column(data, "index", self.root / "data").to_numpy(), kind="stable")
        self.data = data.take(order)
        self.episodes = episode_rows(read_table(self.root, "meta/episodes/*/*.parquet"), data.num_rows,
                                     self.root / "meta" / "episodes")

    @property
    def features(self) -> dict:
        return self.info["features"]

    @property
    def video_keys(self) -> list[str]:
        return [k for k, ft in self.features.items() if ft["dtype"] == "video"]

    def values(self, key: str, episode: int) -> np.ndarray:
        """Column ``key`` over episode ``episode``'s rows: (frames, ...) as numpy."""
        e = self.episodes[episode]
        lo, hi = e["dataset_from_index"], e["dataset_to_index"]
        return numeric(column(self.data, key, self.root / "data").slice(lo, hi - lo).combine_chunks())

    def frames(self, key: str, episode: int) -> np.ndarray:
        """Video feature ``key`` over episode ``episode``: RGB ``uint8 (T, 3, H, W)``, depth 12-bit codes
        ``uint16 (T, 1, H, W)``; frame ``i`` is the one at ``from_timestamp + timestamp[i]`` (as lerobot picks it)."""
        times = self.values("timestamp", episode).astype(np.float64).reshape(-1)
        return cache_video.decode_episode(self.root, self.info, key, self.features[key], self.episodes[episode], times)


def depth_params(ft: dict) -> dict:
    """A depth video feature's quantisation (metres) from its ``info``, as lerobot reads it."""
    return cache_video.depth_params(ft.get("info") or {})


def depth_metres(codes: np.ndarray, p: dict) -> np.ndarray:
    """12-bit codes ``(..., H, W)`` -> float32 metres, the inverse of lerobot's ``quantize_depth`` as its
    ``dequantize_depth(output_unit="m")`` computes it (linear or log codes; parameters of :func:`depth_params`)."""
    lo, hi = float(p["depth_min"]), float(p["depth_max"])
    shift = float(p.get("shift") or 0.0)
    if p["use_log"]:
        scale, offset = (np.log(hi + shift) - np.log(lo + shift)) / DEPTH_QMAX, float(np.log(lo + shift))
    else:
        scale, offset = (hi - lo) / DEPTH_QMAX, lo
    buf = np.empty(codes.shape, dtype=np.float32)
    np.multiply(codes, float(scale), out=buf)
    np.add(buf, offset, out=buf)
    if p["use_log"]:
        np.exp(buf, out=buf)
        np.subtract(buf, shift, out=buf)
    return np.clip(buf, lo, hi, out=buf)
