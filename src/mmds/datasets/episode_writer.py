"""Fast path for writing one LeRobot v3 episode: same files as lerobot's writer, a fraction of the CPU.

``LeRobotDataset.add_frame`` / ``save_episode`` cost ~6 ms per 84x84 RGB + depth frame here: the
streaming encoder updates histogram-based running quantiles on every frame (holding the GIL), and
the data parquet goes through ``datasets.Dataset.from_dict`` + ``embed_images`` (~0.25 s per
episode). This writer keeps lerobot's own pieces where they are cheap and replaces only those two:

* metadata through lerobot's ``LeRobotDatasetMetadata`` (``create``, ``save_episode_tasks``,
  ``update_video_info``, ``save_episode``, ``finalize``): ``meta/`` is written by lerobot itself;
* videos with PyAV in the caller's thread, with the codec options of lerobot's ``RGBEncoderConfig``
  / ``DepthEncoderConfig`` and lerobot's ``quantize_depth``: the same encoder settings and pixels as
  lerobot's streaming encoder (usually bit-identical files). Encoding is single-threaded on purpose: a
  worker is one core (threads handing the GIL across cores measured slower here, and workers then
  scale with cores);
* the data parquet with pyarrow straight from stacked numpy columns, in the Arrow schema of
  lerobot's ``get_hf_features_from_features`` (so the Hugging Face feature metadata is the same);
* episode stats with lerobot's ``compute_episode_stats`` (numeric columns) and, for videos, the
  statistics of lerobot's streaming encoder computed as the frames arrive (:class:`VideoStats`:
  no frame is kept), with exact quantiles where it estimates them from histograms (8-bit video
  always; depth while it has at most 2^18 distinct values, else within 2^-11 relative).

``tests/test_episode_writer.py`` checks that data, decoded videos, ``info.json`` and episode
metadata equal what ``LeRobotDataset``'s own API writes (videos decoded) for the same frames;
``benchmarks/bench_collect.py`` measures the collection speed it gives.
"""

from __future__ import annotations

import contextlib
from fractions import Fraction
from pathlib import Path

import numpy as np

from mmds.datasets.lerobot_io import REPO_ID, encoders, lerobot_fps, quiet_lerobot

DATA_FILE = "data/chunk-000/file-000.parquet"


def _video_file(key: str) -> str:
    return f"videos/{key}/chunk-000/file-000.mp4"


class _VideoEncoder:
    """Encodes frames (H, W, 3) uint8 or (H, W, 1) metres into one MP4, in the caller's thread."""

    def __init__(self, path: Path, fps: int, config, is_depth: bool):
        self.path, self.fps, self.config, self.is_depth = path, fps, config, is_depth
        self.container = self.stream = None
        self.count = 0

    def put(self, frame: np.ndarray) -> None:
        import av
        from lerobot.datasets.depth_utils import quantize_depth

        cfg = self.config
        if self.container is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.container = av.open(str(self.path), "w")
            self.stream = self.container.add_stream(cfg.vcodec, self.fps,
                                                    options=cfg.get_codec_options(1, as_strings=True))
            self.stream.pix_fmt = cfg.pix_fmt
            self.stream.height, self.stream.width = frame.shape[:2]
            self.stream.time_base = Fraction(1, self.fps)
        if self.is_depth:
            vf = quantize_depth(frame, depth_min=cfg.depth_min, depth_max=cfg.depth_max, shift=cfg.shift,
                                use_log=cfg.use_log, video_backend=cfg.video_backend)
        else:
            vf = av.VideoFrame.from_ndarray(frame, format="rgb24")
        vf.pts, vf.time_base = self.count, Fraction(1, self.fps)
        self.container.mux(self.stream.encode(vf))
        self.count += 1

    def finish(self) -> None:
        if self.container is not None:
            try:
                self.container.mux(self.stream.encode())
            finally:
                self.abort()

    def abort(self) -> None:
        if self.container is not None:
            with contextlib.suppress(Exception):
                self.container.close()
            self.container = None


class FastEpisodeDataset:
    """A one-episode LeRobot v3 dataset under ``root`` (which must not exist yet).

    Same interface as :class:`mmds.datasets.lerobot_io.EpisodeDataset`: ``add(frame)`` with
    ``add_frame``'s frame dicts, ``close()``, ``abort()``. Video and plain array features only
    (lossless ``image`` features go through lerobot's writer).
    """

    def __init__(self, root: Path, fps: float, features: dict, codec: str, depth_max: float, max_frames: int = 0,
                 robot_type: str = "mujoco"):
        from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

        if any(ft["dtype"] == "image" for ft in features.values()):
            raise ValueError("FastEpisodeDataset writes video and array features only")
        self.root = Path(root)
        self.fps = lerobot_fps(fps)
        self.rgb_config, self.depth_config = encoders(codec, depth_max)
        with quiet_lerobot():
            self.meta = LeRobotDatasetMetadata.create(REPO_ID, fps=self.fps, features=features, root=self.root,
                                                      robot_type=robot_type,
                                                      use_videos=any(f["dtype"] == "video" for f in features.values()))
        self.video_keys = list(self.meta.video_keys)
        self.depth_keys = set(self.meta.depth_keys)
        self.columns: dict[str, list] = {k: [] for k, ft in self.meta.features.items()
                                         if ft["dtype"] != "video" and k not in _AUTO}
        self.stats = {k: VideoStats() for k in self.video_keys}  # streamed: memory does not grow with frames
        self.videos: dict[str, _VideoEncoder] = {}
        self.tasks: list[str] = []
        self.frames = 0

    def add(self, frame: dict) -> None:
        """Append one frame (the dict ``LeRobotDataset.add_frame`` takes)."""
        if self.frames == 0:
            self._start(frame)
        self.tasks.append(frame["task"])
        for key, col in self.columns.items():
            col.append(frame[key])
        for key in self.video_keys:
            image = np.asarray(frame[key])
            self.videos[key].put(image)
            self.stats[key].add(image)
        self.frames += 1

    def _start(self, frame: dict) -> None:
        from lerobot.datasets.depth_utils import infer_depth_unit

        for key in self.depth_keys:  # as add_frame does on an episode's first frame
            info = self.meta.features[key].setdefault("info", {})
            if info.get("depth_unit") is None:
                info["depth_unit"] = infer_depth_unit(np.asarray(frame[key]).dtype)
        for key in self.video_keys:
            cfg = self.depth_config if key in self.depth_keys else self.rgb_config
            self.videos[key] = _VideoEncoder(self.root / _video_file(key), self.fps, cfg, key in self.depth_keys)

    def close(self) -> None:
        """Write the data parquet, finish the videos and write the episode's metadata."""
        if self.frames == 0:
            raise ValueError("an episode needs at least one frame")
        import pyarrow.parquet as pq
        from lerobot.datasets.compute_stats import compute_episode_stats
        from lerobot.datasets.io_utils import write_info
        from lerobot.datasets.video_utils import get_video_duration_in_s

        n, meta = self.frames, self.meta
        episode_tasks = list(dict.fromkeys(self.tasks))
        with quiet_lerobot():
            meta.save_episode_tasks(episode_tasks)
        columns = {k: np.stack(v) for k, v in self.columns.items()}
        columns.update(timestamp=np.arange(n) / self.fps, frame_index=np.arange(n),  # float64, as lerobot's stats
                       episode_index=np.zeros(n, np.int64), index=np.arange(n),
                       task_index=np.array([meta.get_task_index(t) for t in self.tasks], np.int64))
        features = meta.features
        table = _arrow_table(columns, features)
        path = self.root / DATA_FILE
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path, compression="snappy", use_dictionary=True)
        ep_stats = compute_episode_stats(columns, {k: features[k] for k in columns})
        ep_meta = {"data/chunk_index": 0, "data/file_index": 0, "dataset_from_index": 0, "dataset_to_index": n}
        for key in self.video_keys:
            self.videos[key].finish()
            ep_stats[key] = self.stats[key].result(depth=key in self.depth_keys)
            ep_meta.update({f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": 0,
                            f"videos/{key}/from_timestamp": 0.0,
                            f"videos/{key}/to_timestamp": get_video_duration_in_s(self.root / _video_file(key))})
            cfg = self.depth_config if key in self.depth_keys else self.rgb_config
            meta.update_video_info(key, video_encoder=cfg)
        if self.video_keys:
            write_info(meta.info, meta.root)
        with quiet_lerobot():
            meta.save_episode(0, n, episode_tasks, ep_stats, ep_meta)
            meta.finalize()

    def abort(self) -> None:
        """Stop the encoder threads and drop buffered metadata (before the folder is deleted)."""
        for stream in self.videos.values():
            with contextlib.suppress(BaseException):
                stream.abort()
        with contextlib.suppress(Exception):
            self.meta._metadata_buffer.clear()
            self.meta._finalized = True


_AUTO = ("timestamp", "frame_index", "episode_index", "index", "task_index")


def _arrow_table(columns: dict[str, np.ndarray], features: dict):
    """Columns -> Arrow table in the schema lerobot's writer uses (with its HF feature metadata)."""
    import pyarrow as pa
    from lerobot.datasets.feature_utils import get_hf_features_from_features

    schema = get_hf_features_from_features(features).arrow_schema
    arrays = []
    for field in schema:
        values = columns[field.name]
        if pa.types.is_fixed_size_list(field.type):
            flat = pa.array(values.reshape(len(values), -1).ravel(), type=field.type.value_type)
            arrays.append(pa.FixedSizeListArray.from_arrays(flat, field.type.list_size))
        elif pa.types.is_list(field.type):
            flat = pa.array(values.reshape(len(values), -1).ravel(), type=field.type.value_type)
            offsets = pa.array(np.arange(len(values) + 1, dtype=np.int32) * values[0].size)
            arrays.append(pa.ListArray.from_arrays(offsets, flat))
        else:
            arrays.append(pa.array(values.reshape(len(values)), type=field.type))
    return pa.Table.from_arrays(arrays, schema=schema)


def video_stats(frames: list[np.ndarray], depth: bool) -> dict:
    """Per-channel stats of every frame, as lerobot's streaming encoder defines them (``count`` =
    pixels, RGB divided by 255, shapes (C, 1, 1)): :class:`VideoStats` fed every frame."""
    acc = VideoStats()
    for f in frames:
        acc.add(f)
    return acc.result(depth)


class VideoStats:
    """Running per-channel stats of a video's frames, in memory that does not grow with the count.

    8-bit frames: a 256-bin histogram per channel, which gives every statistic exactly (numpy's
    linear-interpolation quantiles). Other dtypes (depth in metres): min / max exact, mean and std
    by Chan's pairwise merge of per-frame float64 moments (equal to a whole-episode reduction to
    ~1e-12 relative), quantiles exact from a table of (value, count) while the episode has at most
    :data:`EXACT_VALUES` distinct values per channel (16-bit depth: at most 65,536), else from a
    2^20-bin histogram of the values' float32 bit patterns: within 2^-11 of the value, relative.
    A NaN anywhere makes every statistic of its channel NaN, as numpy's reductions do."""

    def __init__(self) -> None:
        self.channels: list[_ChannelStats] | None = None
        self.pixels = 0  # per channel

    def add(self, frame: np.ndarray) -> None:
        """One frame, (H, W, C)."""
        frame = np.asarray(frame)
        if self.channels is None:
            self.channels = [_ChannelStats(frame.dtype == np.uint8) for _ in range(frame.shape[-1])]
        for c, acc in enumerate(self.channels):
            acc.add(np.ascontiguousarray(frame[..., c]).ravel())
        self.pixels += frame[..., 0].size

    def result(self, depth: bool) -> dict:
        """lerobot's per-video stats dict: min, max, mean, std, q01..q99 as (C, 1, 1), count (1,)."""
        from lerobot.datasets.compute_stats import DEFAULT_QUANTILES

        if not self.channels:
            raise ValueError("no frames")
        rows = [c.result(DEFAULT_QUANTILES) for c in self.channels]
        factor = 1.0 if depth else 255.0
        out = {k: np.array([r[k] for r in rows], np.float64).reshape(-1, 1, 1) / factor for k in rows[0]}
        out["count"] = np.array([self.pixels])
        return out


EXACT_VALUES = 1 << 18  # distinct values per channel kept exactly (2 x 2 MiB) before the histogram
_HIST_SHIFT = 12  # float32 key bits dropped per histogram bin: 2^20 bins, 2^11 per binade


class _ChannelStats:
    """One channel's running stats (see :class:`VideoStats`)."""

    def __init__(self, uint8: bool):
        self.uint8 = uint8
        self.counts = np.zeros(256, np.int64) if uint8 else None  # 8-bit: the histogram
        self.n, self.mean, self.m2 = 0, 0.0, 0.0  # float64 moments (other dtypes)
        self.lo, self.hi, self.nan = np.inf, -np.inf, False
        self.values: np.ndarray | None = np.zeros(0)  # sorted distinct values (exact quantiles) ...
        self.value_counts = np.zeros(0, np.int64)
        self.hist: np.ndarray | None = None  # ... or, past EXACT_VALUES, the bit-pattern histogram

    def add(self, v: np.ndarray) -> None:
        if self.uint8:
            if v.dtype != np.uint8:
                raise ValueError(f"a video's frames change dtype (uint8, then {v.dtype})")
            self.counts += np.bincount(v, minlength=256)
            return
        if v.size == 0:
            return
        v64 = v.astype(np.float64)
        finite = v64[~np.isnan(v64)]
        self.nan = self.nan or finite.size < v64.size
        if finite.size == 0:
            return
        m, n = finite.mean(), finite.size
        m2 = float(((finite - m) ** 2).sum())
        delta, total = m - self.mean, self.n + n
        self.mean += delta * n / total
        self.m2 += m2 + delta * delta * self.n * n / total
        self.n = total
        self.lo, self.hi = min(self.lo, finite.min()), max(self.hi, finite.max())
        self._add_quantile_values(finite)

    def _add_quantile_values(self, v: np.ndarray) -> None:
        if self.hist is None:
            u, c = np.unique(v, return_counts=True)
            allv, inv = np.unique(np.concatenate([self.values, u]), return_inverse=True)
            cnt = np.zeros(len(allv), np.int64)
            np.add.at(cnt, inv, np.concatenate([self.value_counts, c]))
            self.values, self.value_counts = allv, cnt
            if len(allv) <= EXACT_VALUES:
                return
            v, weights = allv, cnt  # too many distinct values: move them into the histogram
            self.values = None
            self.hist = np.zeros(1 << (32 - _HIST_SHIFT), np.int64)
        else:
            weights = None
        bins = _float_key(v) >> _HIST_SHIFT
        self.hist += np.bincount(bins, weights=weights, minlength=len(self.hist)).astype(np.int64)

    def result(self, quantiles: list[float]) -> dict:
        if self.uint8:
            return _hist_stats(self.counts, np.arange(256, dtype=np.float64), quantiles)
        names = ["min", "max", "mean", "std"] + [_qname(q) for q in quantiles]
        if self.nan or self.n == 0:
            return dict.fromkeys(names, np.nan)
        stats = {"min": self.lo, "max": self.hi, "mean": self.mean, "std": np.sqrt(self.m2 / self.n)}
        if self.hist is None:
            stats.update(_hist_stats(self.value_counts, self.values, quantiles, moments=False))
            return stats
        at = np.flatnonzero(self.hist)
        mid = np.clip(_key_float((at.astype(np.uint32) << _HIST_SHIFT) | (1 << (_HIST_SHIFT - 1))), self.lo, self.hi)
        stats.update(_hist_stats(self.hist[at], mid, quantiles, moments=False))
        return stats


def _float_key(v: np.ndarray) -> np.ndarray:
    """Order-preserving uint32 keys of ``v`` as float32 (negative: all bits flipped; else the sign bit set)."""
    bits = np.ascontiguousarray(v, np.float32).view(np.uint32)
    return np.where(bits >> 31, ~bits, bits | np.uint32(0x80000000)).astype(np.int64)


def _key_float(key: np.ndarray) -> np.ndarray:
    """The float64 value of order-preserving float32 keys (:func:`_float_key`'s inverse)."""
    key = key.astype(np.uint32)
    bits = np.where(key >> 31, key & np.uint32(0x7FFFFFFF), ~key).astype(np.uint32)
    return bits.view(np.float32).astype(np.float64)


def _qname(q: float) -> str:
    return f"q{int(round(q * 100)):02d}"


def _hist_stats(counts: np.ndarray, values: np.ndarray, quantiles: list[float], moments: bool = True) -> dict:
    """Stats of a sample given as sorted distinct ``values`` with their ``counts``; ``moments``
    False: the quantiles only."""
    counts = counts.astype(np.float64)
    n = counts.sum()
    stats = {}
    if moments:
        mean = (counts * values).sum() / n
        nonzero = np.flatnonzero(counts)
        stats = {"min": values[nonzero[0]], "max": values[nonzero[-1]], "mean": mean,
                 "std": np.sqrt((counts * (values - mean) ** 2).sum() / n)}
    cum = np.cumsum(counts)
    for q in quantiles:  # the sorted sample's values at floor/ceil of q (n - 1), interpolated
        pos = q * (n - 1)
        lo, hi = np.searchsorted(cum, [np.floor(pos), np.ceil(pos)], side="right")
        stats[_qname(q)] = values[lo] + (values[hi] - values[lo]) * (pos - np.floor(pos))
    return stats
