"""``mmds info``: what a dataset folder holds, from ``meta/mmds.json`` and the files on disk."""

from __future__ import annotations

import ctypes
from pathlib import Path

from mmds import fsio
from mmds.datasets import layout
from mmds.errors import MmdsError


def dataset_info(root: str | Path) -> dict:
    """Streams (shape, dtype, unit), episodes, frames, bytes per part, condition and the full spec."""
    root = Path(root)
    meta = layout.read_mmds_json(root)
    if meta is None:
        if (layout.state_dir(root) / "import.json").is_file():
            raise MmdsError(f"{root} holds an interrupted import (no committed dataset): run the same `mmds import` "
                            "again (it replaces the folder)")
        if layout.finished_staged(root) or (layout.state_dir(root) / "collect.json").is_file():
            raise MmdsError(f"{root} holds an interrupted collection with no committed episode yet: "
                            "run `mmds collect --resume` (same options) or `mmds validate --repair`")
        raise MmdsError(f"{root} is not an mmds dataset (no meta/mmds.json): pass the folder given to --out")
    spec = meta["spec"]
    episodes = meta.get("episodes", [])
    parts = {name: fsio.dir_size(root / name) for name in ("data", "videos", "images", "meta", "events", "mcap")
             if (root / name).exists()}
    return {
        "root": str(root.resolve()),
        "env": spec["env"], "condition": spec["condition"]["name"], "profile": spec["profile"],
        "fps": spec["fps"], "lerobot_fps": spec.get("lerobot_fps"), "formats": meta.get("formats", []),
        "episodes": len(episodes), "frames": sum(e["frames"] for e in episodes),
        "events": sum(sum(e.get("events", {}).values()) for e in episodes),
        "bytes": sum(parts.values()), "bytes_by_part": parts,
        "streams": [{k: s.get(k) for k in ("key", "modality", "shape", "dtype", "unit", "camera")}
                    for s in spec.get("streams", [])],
        "cameras": spec.get("cameras", []), "policy": meta.get("policy"), "seed": meta.get("config", {}).get("seed"),
        "unmerged_episodes": list(layout.finished_staged(root)),
        "lerobot_video_backend": lerobot_video_backend(),
        "spec": spec,
    }


def lerobot_video_backend() -> str:
    """The ``video_backend`` plain ``LeRobotDataset`` can use here: ``torchcodec`` (its default)
    when FFmpeg's shared libraries (4 to 8) load, else ``pyav``. Cheap: no torchcodec import."""
    for major in (62, 61, 60, 59, 58):  # libavdevice of FFmpeg 8 .. 4, as torchcodec 0.11 tries them
        try:
            ctypes.CDLL(f"libavdevice.so.{major}")
            return "torchcodec"
        except OSError:
            continue
    return "pyav"
