"""Decoded training cache: every frame of a LeRobot v3 dataset as memory-mapped arrays.

Decoding video for every training sample is far too slow (``LeRobotDataset`` reads 100–430
samples/s here). :func:`build_cache` decodes each video file once, sequentially, with PyAV and
writes ``DIR/.mmds/cache/<fingerprint>/``:

* ``<feature>.npy`` per image stream: RGB ``uint8 (N, 3, H, W)``; depth maps as the video's own
  12-bit codes ``uint16 (N, 1, H, W)`` (lossless with respect to the dataset; converted to metres
  by lerobot's ``dequantize_depth`` with the parameters in ``cache.json``);
* ``<feature>.npy`` per numeric column (state, physics, action, next.reward, next.done,
  episode_index, frame_index, ...): ``(N, D)`` arrays;
* ``cache.json``: the fingerprint, features, shapes, depth parameters, episode bounds.

The fingerprint hashes ``meta/info.json``, ``meta/mmds.json`` (if any) and the names, sizes and
modification times of every data and video file, so a changed dataset gets a new cache (the old one
is removed); ``cache.json`` also records a local stamp (device, inode and ctime of those files), so a
cache that came inside the dataset (a tarball keeps mtimes) is never used: it is rebuilt here. The bytes
a build will write are checked against the free disk first.
The cache is written into a temporary folder and renamed: an interrupted build leaves
nothing that reads as a cache. Works for any LeRobot v3 dataset with video or array features.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import shutil
import uuid
from pathlib import Path

import numpy as np

from mmds.datasets import untrusted as U
from mmds.datasets.cache_video import VIDEO_SLACK, decode_video_feature  # noqa: F401 - VIDEO_SLACK: validate's
from mmds.datasets.cache_video import safe_name as _safe
from mmds.datasets.lerobot_read import column, episode_rows, numeric, read_table
from mmds.datasets.sidecar import read_events, sidecar_path
from mmds.datasets.writelock import shared_build
from mmds.errors import MmdsError, MmdsRuntimeError
from mmds.fsio import free_bytes, human_bytes, own_dir
from mmds.sensors.events import EVENT_DTYPE

CACHE_FORMAT = "mmds-cache/1"


def fingerprint(root: Path) -> str:
    """Hash of the dataset's metadata and the identity (name, size, mtime) of every file it holds
    outside ``.mmds`` and ``views`` (parquet, videos wherever ``info.json`` places them, sidecars);
    links are not followed into folders, and a linked file counts as its target."""
    return _identity(root)[0]


def _identity(root: Path) -> tuple[str, str]:
    """(:func:`fingerprint`, the local stamp): the stamp hashes where those files are on this machine (the
    dataset folder's device and inode, every file's device, inode and ctime). A copy, a tar extraction or a
    download makes new inodes and ctimes (no program can set a ctime), so a cache that came with the dataset
    (``.mmds/cache/<fingerprint>/`` with arrays of anything) never matches it and is rebuilt from the files
    that ``mmds validate`` checks; the fingerprint stays the content's, as ``pretrain --resume`` compares it."""
    root = Path(root)
    h, local = hashlib.sha256(), hashlib.sha256()
    st = root.stat()
    local.update(f"{st.st_dev}:{st.st_ino}".encode())
    for name, cap in (("meta/info.json", U.MAX_INFO_JSON), ("meta/mmds.json", U.MAX_MMDS_JSON)):
        p = root / name
        if os.path.lexists(p):
            h.update(name.encode() + U.read_capped(p, cap, root))
    files = []
    for top, dirs, names in os.walk(root):
        if Path(top) == root:
            dirs[:] = [d for d in dirs if d not in (".mmds", "views")]
        dirs.sort()
        files += [Path(top) / n for n in names]
    for p in sorted(files):
        with contextlib.suppress(OSError):  # a dangling link: nothing to decode
            st = p.stat()
            h.update(f"{p.relative_to(root)}:{st.st_size}:{st.st_mtime_ns}".encode())
            local.update(f"{p.relative_to(root)}:{st.st_dev}:{st.st_ino}:{st.st_ctime_ns}".encode())
    return h.hexdigest()[:16], local.hexdigest()[:32]


def _built_here(path: Path, local: str) -> bool:
    """``path`` is a cache that :func:`build_cache` wrote for these very files (its ``cache.json`` holds this
    machine's local stamp of them)."""
    if path.is_symlink() or not (path / "cache.json").is_file():
        return False
    try:
        meta = U.strict_json(path / "cache.json", U.MAX_CACHE_JSON)
    except MmdsError:
        return False
    return isinstance(meta, dict) and meta.get("format") == CACHE_FORMAT and meta.get("local") == local


def cache_dir(root: Path) -> Path:
    """``ROOT/.mmds/cache``: refused when a part of it is a symbolic link or leaves the dataset."""
    return own_dir(root, ".mmds", "cache")


_OWN_CACHE = re.compile(r"[0-9a-f]{16}")
_OWN_TMP = re.compile(r"[0-9a-f]{16}\.tmp-(\d+)-[0-9a-f]{8}")


def _stale_caches(folder: Path, keep: str) -> list[Path]:
    """The folders of ``.mmds/cache`` that mmds made and may delete: earlier caches (a fingerprint's name and
    this format's ``cache.json``) and builds of processes no longer running; never anything else."""
    out = []
    for p in folder.iterdir():
        if p.name == keep or p.is_symlink() or not p.is_dir():
            continue
        if _OWN_CACHE.fullmatch(p.name):
            try:
                ours = json.loads((p / "cache.json").read_text()).get("format") == CACHE_FORMAT
            except (OSError, ValueError, AttributeError):
                ours = False
            if ours:
                out.append(p)
        elif (m := _OWN_TMP.fullmatch(p.name)) and not _alive(int(m.group(1))):
            out.append(p)
    return out


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True
    return True


def load_cache(root: str | Path, build: bool = True, progress=None) -> DecodedCache:
    """The dataset's current cache, built first if missing or stale (``build=False``: error instead)."""
    root = Path(root)
    if not os.path.lexists(root / "meta" / "info.json"):
        raise MmdsError(f"{root} is not a LeRobot v3 dataset (no meta/info.json)")
    U.read_info(root)  # a regular file inside the dataset, capped, checked
    fp, local = _identity(root)
    path = cache_dir(root) / fp
    if not _built_here(path, local):  # missing, or one that came with the dataset: never trusted
        if not build:
            raise MmdsError(f"no decoded cache for {root}: run `mmds cache {root}` first")
        with shared_build(cache_dir(root) / "build.lock"):  # a second builder waits, then finds the cache
            if not _built_here(path, local):
                build_cache(root, progress=progress)
    return DecodedCache(path)


class DecodedCache:
    """Read side: ``arrays[feature]`` memory-mapped, ``meta`` from ``cache.json``."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.meta = _check_cache_meta(U.strict_json(self.path / "cache.json", U.MAX_CACHE_JSON),
                                      self.path / "cache.json")
        try:
            self.arrays = {k: np.load(self.path / f"{_safe(k)}.npy", mmap_mode="r") for k in self.meta["columns"]}
        except (OSError, ValueError) as exc:
            raise U.damaged(self.path, f"an array does not load ({type(exc).__name__}): delete the cache") from None
        self.n_frames = int(self.meta["frames"])
        self.episode_bounds = np.asarray(self.meta["episode_bounds"], np.int64)  # (E, 2) [from, to)
        short = [k for k, a in self.arrays.items() if a.ndim == 0 or len(a) != self.n_frames]
        if short:
            raise U.damaged(self.path, f"{short[0]}.npy does not hold {self.n_frames} frames: delete the cache")

    @property
    def image_keys(self) -> list[str]:
        return list(self.meta["images"])

    @property
    def event_keys(self) -> list[str]:
        """``observation.events.<cam>`` for every camera with raw events in the sidecar."""
        return list(self.meta.get("events", {}))

    def events(self, key: str) -> tuple[np.ndarray, np.ndarray]:
        """(events (E,) structured x, y, t_ns, p sorted by frame; offsets (N + 1,): frame i's events
        are ``events[offsets[i]:offsets[i + 1]]``, those in (t_{i-1}, t_i])."""
        name = _safe(key)
        return (np.load(self.path / f"{name}.npy", mmap_mode="r"),
                np.load(self.path / f"{name}.offsets.npy", mmap_mode="r"))

    def depth_params(self, key: str) -> dict | None:
        return self.meta["images"].get(key, {}).get("depth")


def _check_cache_meta(meta: object, where: Path) -> dict:
    """A ``cache.json`` (it may have come with the dataset): what the loader sizes from it bounded."""
    if not isinstance(meta, dict) or meta.get("format") != CACHE_FORMAT or not U.is_int(meta.get("frames")) \
            or not isinstance(meta.get("columns"), list) or not isinstance(meta.get("images"), dict) \
            or not isinstance(meta.get("events", {}), dict):
        raise U.damaged(where, f"not an {CACHE_FORMAT} description: delete the cache")
    if not all(isinstance(k, str) and U.FEATURE_KEY.fullmatch(k) for k in meta["columns"]):
        raise U.damaged(where, "columns are not feature names: delete the cache")
    for key, im in meta["images"].items():
        if key not in meta["columns"] or not isinstance(im, dict):
            raise U.damaged(where, f"images.{key[:60]} is not a cached column: delete the cache")
        if im.get("depth") is not None:
            U.depth_max((im["depth"] or {}).get("depth_max") if isinstance(im["depth"], dict) else None, where,
                        f"images.{key}.depth.depth_max")
    for key, e in meta["events"].items():
        if not isinstance(e, dict) or not all(U.is_int(e.get(k)) and 0 < e[k] <= U.MAX_SIDE for k in ("height",
                                                                                                       "width")):
            raise U.damaged(where, f"events.{key[:60]} has no sensor size of 1 to {U.MAX_SIDE} px: delete the cache")
    b = meta.get("episode_bounds")
    if not isinstance(b, list) or not all(isinstance(r, list) and len(r) == 2 and all(U.is_int(x) for x in r)
                                          and 0 <= r[0] < r[1] <= meta["frames"] for r in b):
        raise U.damaged(where, "episode_bounds are not frame ranges: delete the cache")
    return meta


def build_cache(root: str | Path, progress=None) -> Path:
    """Decode the dataset at ``root`` into a new cache folder; returns it."""
    root = Path(root)
    info = U.read_info(root)  # templates inside the dataset, bounded shapes, finite depth ranges
    fp, local = _identity(root)
    final = cache_dir(root) / fp
    tmp = cache_dir(root) / f"{fp}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"  # unique per process
    tmp.mkdir(parents=True)
    try:
        data = read_table(root, "data/*/*.parquet")
        episodes = read_table(root, "meta/episodes/*/*.parquet")
        n = data.num_rows
        _check_free_space(root, info, data, n, tmp)
        order = np.argsort(column(data, "index", root / "data").to_numpy(), kind="stable")
        columns, images = [], {}
        for key, ft in info["features"].items():
            if ft["dtype"] in ("video", "image", "string"):
                continue
            col = column(data, key, root / "data").combine_chunks()
            arr = numeric(col)[order]
            np.save(tmp / f"{_safe(key)}.npy", arr)
            columns.append(key)
        ep_rows = episode_rows(episodes, n, root / "meta" / "episodes")
        bounds = [[e["dataset_from_index"], e["dataset_to_index"]] for e in ep_rows]
        for key, ft in info["features"].items():
            if ft["dtype"] != "video":
                continue
            images[key] = decode_video_feature(root, info, key, ft, ep_rows, n, tmp, progress)
            columns.append(key)
        events = _cache_events(root, ep_rows, n, tmp)
        meta = {"format": CACHE_FORMAT, "fingerprint": fp, "local": local, "frames": n, "fps": info["fps"],
                "columns": columns, "images": images, "events": events, "episode_bounds": bounds,
                "features": {k: info["features"][k] for k in columns}}
        (tmp / "cache.json").write_text(json.dumps(meta, indent=1))
        for old in _stale_caches(cache_dir(root), keep=tmp.name):  # only what mmds made
            shutil.rmtree(old, ignore_errors=True)
        if final.is_symlink() or final.is_file():  # one that came with the dataset, under our name
            final.unlink()
        elif final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def _check_free_space(root: Path, info: dict, data, n: int, where: Path) -> None:
    """Refuse in one line, before anything is written, a cache larger than the free disk under ``where``:
    ``n`` frames of every video feature (H x W x C bytes, depth 2 bytes a value), the numeric columns and
    the raw events ``meta/mmds.json`` declares (15 bytes each, plus 8 bytes a frame of offsets a camera)."""
    from mmds.datasets import layout

    need = 0
    for key, ft in info["features"].items():
        if ft["dtype"] == "video":
            is_depth = bool((ft.get("info") or {}).get("is_depth_map"))
            need += n * int(np.prod(ft["shape"])) * (2 if is_depth else 1)
        elif ft["dtype"] not in ("image", "string") and key in data.column_names:
            need += data.column(key).nbytes
    mm = layout.read_mmds_json(root)
    for rec in (mm or {}).get("episodes", []):
        need += sum(rec.get("events", {}).values()) * EVENT_DTYPE.itemsize
    cams = {c for rec in (mm or {}).get("episodes", []) for c in rec.get("event_cameras", [])}
    need += len(cams) * (n + 1) * 8
    free = free_bytes(where)
    if need > free:  # the disk's state, not a usage mistake: exit 1
        raise MmdsRuntimeError(f"the decoded cache of {root} needs {human_bytes(need)}, {where.parent} has "
                               f"{human_bytes(free)} free: free disk space (or train from a copy on a larger disk)")


def _cache_events(root: Path, episodes: list[dict], n: int, out: Path) -> dict:
    """Raw events of every camera in the sidecar -> one frame-sorted array + per-frame offsets. Each
    sidecar is checked (row count as declared, frame indices within its episode) before it sizes anything."""
    from mmds.datasets import layout

    mm = layout.read_mmds_json(root)  # strict JSON, typed and bounded
    if mm is None:
        return {}
    cams = {c["name"]: c for c in mm["spec"].get("cameras", [])}
    records = mm["episodes"]
    names = sorted({c for e in records for c in e.get("event_cameras", [])})
    where = layout.mmds_json_path(root)
    if len(records) != len(episodes):
        raise U.damaged(where, f"lists {len(records)} episodes, the LeRobot dataset has {len(episodes)}")
    entries = {}
    for cam in names:
        if cam not in cams:
            raise U.damaged(where, f"event camera {cam[:40]!r} is not among spec.cameras")
        parts, frames = [], []
        for e, rec in zip(episodes, records, strict=True):
            path = sidecar_path(root, cam, int(e["episode_index"]))
            if cam not in rec.get("event_cameras", []):
                continue
            if not path.is_file():
                raise MmdsError(f"{path} is missing: the event sidecar is incomplete (run `mmds validate`)")
            if rec["frames"] != e["length"]:
                raise U.damaged(where, f"episode {rec['episode_index']} has {rec['frames']} frames, LeRobot "
                                       f"{e['length']}")
            ev, fi = read_events(path, frames=e["length"], count=rec.get("events", {}).get(cam))
            parts.append(ev)
            frames.append(fi.astype(np.int64) + int(e["dataset_from_index"]))
        ev = np.concatenate(parts) if parts else np.zeros(0, EVENT_DTYPE)
        gf = np.concatenate(frames) if frames else np.zeros(0, np.int64)
        order = np.argsort(gf, kind="stable")
        key = f"observation.events.{cam}"
        np.save(out / f"{_safe(key)}.npy", ev[order])
        np.save(out / f"{_safe(key)}.offsets.npy", np.concatenate([[0], np.cumsum(np.bincount(gf, minlength=n))]))
        entries[key] = {"camera": cam, "height": int(cams[cam]["height"]), "width": int(cams[cam]["width"]),
                        "count": int(len(ev))}
    return entries
