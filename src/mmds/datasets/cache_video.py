"""Streamed video decode of the training cache (:mod:`mmds.datasets.cache`): each video file of a feature
decoded once, frame by frame, into a memory-mapped array, every frame's size and count checked against
what ``meta/info.json`` and the episodes declare before it is converted."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mmds.datasets import untrusted as U
from mmds.errors import MmdsError

VIDEO_SLACK = 2  # frames a video file may hold beyond those its episodes declare


def safe_name(key: str) -> str:
    """A feature's file name in the cache folder."""
    return key.replace("/", "_")


def decode_video_feature(root: Path, info: dict, key: str, ft: dict, episodes: list[dict], n: int, out: Path,
                          progress) -> dict:
    """Decode every frame of video feature ``key`` into ``out/<key>.npy``; returns its cache entry.

    Streamed: each decoded frame goes straight into the memory-mapped array, so memory stays one
    frame whatever the file holds. Every frame's size is checked against the declared (H, W) before
    it is converted, and a file is refused once it holds more than :data:`VIDEO_SLACK` frames beyond
    those its episodes declare (a tiny hostile MP4 of many large frames is refused at its first
    frame, or a few frames past the declared count)."""
    h, w, c = ft["shape"]
    vinfo = ft.get("info") or {}
    is_depth = bool(vinfo.get("is_depth_map"))
    if c != (1 if is_depth else 3):
        raise U.damaged(root / "meta" / "info.json", f"features.{key}.shape {list(ft['shape'])}: a "
                        f"{'depth' if is_depth else 'colour'} video has {1 if is_depth else 3} channel(s)")
    dtype = np.uint16 if is_depth else np.uint8
    arr = np.lib.format.open_memmap(out / f"{safe_name(key)}.npy", mode="w+", dtype=dtype,
                                    shape=(n, 1 if is_depth else c, h, w))
    by_file: dict[tuple[int, int], list[dict]] = {}
    for e in episodes:
        by_file.setdefault((e.get(f"videos/{key}/chunk_index"), e.get(f"videos/{key}/file_index")), []).append(e)
    fps = info["fps"]
    for (chunk, file), eps in by_file.items():
        path = U.video_file(root, info, key, chunk, file, root / "meta" / "episodes")
        want, rows = [], []  # wanted frame times (s) and the cache rows they fill
        for e in eps:
            t0 = e.get(f"videos/{key}/from_timestamp")
            if not U.is_number(t0) or t0 < 0:
                raise U.damaged(root / "meta" / "episodes", f"episode {e['episode_index']}: "
                                f"videos/{key}/from_timestamp {str(t0)[:20]} is not a time")
            want.append(t0 + np.arange(e["length"]) / fps)
            rows.append(e["dataset_from_index"] + np.arange(e["length"]))
        want, rows = np.concatenate(want), np.concatenate(rows)
        order = np.argsort(want, kind="stable")
        want, rows = want[order], rows[order]
        _stream_frames(path, want, rows, arr, (h, w), is_depth, fps, eps)
        if progress:
            progress(len(want))
    arr.flush()
    entry: dict = {"shape": list(arr.shape[1:]), "dtype": str(np.dtype(dtype))}
    if is_depth:
        entry["depth"] = depth_params(vinfo)
    return entry


def depth_params(vinfo: dict) -> dict:
    """A depth video's quantisation (metres, log or linear codes) from its feature ``info``; lerobot's
    defaults where the dataset names none (as lerobot reads it)."""
    p = {k: vinfo.get(f"video.{k}", vinfo.get(k)) for k in ("depth_min", "depth_max", "shift", "use_log")}
    return p if p["depth_max"] is not None else _depth_params_from_info(vinfo)


#: frames decoded from the key frame before an episode's first one when seeking to it (lerobot's
#: encoders put a key frame every 2 frames; other encoders' groups of pictures are rarely longer than 600)
MAX_PREROLL = 1024


def decode_episode(root: Path, info: dict, key: str, ft: dict, episode: dict, times: np.ndarray) -> np.ndarray:
    """Video feature ``key``'s frames at ``from_timestamp + times`` (s) of LeRobot episode row ``episode``:
    RGB ``uint8 (T, 3, H, W)``, depth codes ``uint16 (T, 1, H, W)``. Seeks to the key frame before the
    episode and stops after its last frame; every frame's size is checked before it is converted."""
    h, w, c = ft["shape"]
    is_depth = bool((ft.get("info") or {}).get("is_depth_map"))
    path = U.video_file(root, info, key, episode.get(f"videos/{key}/chunk_index"),
                        episode.get(f"videos/{key}/file_index"), root / "meta" / "episodes")
    t0 = episode.get(f"videos/{key}/from_timestamp")
    if not U.is_number(t0) or t0 < 0 or not np.isfinite(times).all():
        raise U.damaged(root / "meta" / "episodes", f"episode {episode['episode_index']}: "
                        f"videos/{key}/from_timestamp {str(t0)[:20]} or its frames' timestamps are not times")
    want = t0 + times
    if np.any(np.diff(want) <= 0):
        raise U.damaged(root / "data", f"episode {episode['episode_index']}: timestamps do not increase")
    arr = np.empty((len(want), 1 if is_depth else 3, h, w), np.uint16 if is_depth else np.uint8)
    _stream_frames(path, want, np.arange(len(want)), arr, (h, w), is_depth, info["fps"], [episode], seek=True)
    return arr


def _stream_frames(path: Path, want: np.ndarray, rows: np.ndarray, arr: np.ndarray, size: tuple[int, int],
                   is_depth: bool, fps: float, eps: list[dict], seek: bool = False) -> None:
    """Decode ``path`` frame by frame into ``arr[rows[k]]``: wanted time ``want[k]`` (s, sorted) takes the
    first frame at or after ``want[k] - 0.5 / fps``, which must lie within half a frame of it. ``seek``:
    start at the key frame before ``want[0]`` and stop after the last wanted frame (one episode of a file)."""
    import av

    tol, k, decoded, limit = 0.5 / fps, 0, 0, len(want) + VIDEO_SLACK + (MAX_PREROLL if seek else 0)
    uncovered = MmdsError(f"{path}: video frames do not cover episodes {[e['episode_index'] for e in eps][:8]} "
                          "(the dataset is damaged: run `mmds validate`)")
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            if seek and want[0] > tol and stream.time_base:
                container.seek(int((want[0] - tol) / stream.time_base), stream=stream, backward=True)
            for frame in container.decode(stream):
                decoded += 1
                if decoded > limit:
                    raise U.damaged(path, f"holds more than {limit} frames, its episodes declare {len(want)}")
                if (frame.height, frame.width) != size:
                    raise U.damaged(path, f"frame {decoded - 1} is {frame.width}x{frame.height} px, meta/info.json "
                                          f"declares {size[1]}x{size[0]}")
                if frame.pts is None:
                    raise U.damaged(path, f"frame {decoded - 1} has no time stamp")
                t = float(frame.pts * stream.time_base)
                take = k
                while take < len(want) and want[take] - tol <= t:
                    take += 1
                if take == k:
                    continue
                if np.abs(want[k:take] - t).max() > tol:
                    raise uncovered
                img = frame.to_ndarray(format="gray12le") if is_depth else frame.to_ndarray(format="rgb24")
                arr[rows[k:take]] = img[None] if is_depth else img.transpose(2, 0, 1)
                k = take
                if seek and k == len(want):
                    break
    except (av.FFmpegError, IndexError) as exc:  # not a video, truncated, no video stream
        raise U.damaged(path, f"not a readable video ({type(exc).__name__}: {str(exc)[:80]})") from None
    if k < len(want):
        raise uncovered


#: lerobot.datasets.depth_utils' defaults (DEFAULT_DEPTH_MIN, _MAX, _SHIFT, _USE_LOG), for depth videos whose
#: feature names no quantisation; kept here so that reading needs no torch (a test checks they agree)
LEROBOT_DEPTH_DEFAULTS = {"depth_min": 0.01, "depth_max": 10.0, "shift": 3.5, "use_log": True}


def _depth_params_from_info(vinfo: dict) -> dict:
    return dict(LEROBOT_DEPTH_DEFAULTS)
