"""``mmds view``: a contact sheet (PNG) and a video (MP4) of every modality of one episode.

Reads the LeRobot part as ``LeRobotDataset`` gives it (decoded video, depth in metres; through pyarrow
and PyAV, :mod:`mmds.datasets.lerobot_read`, so that it needs no torch: tested equal frame for frame) and
the event sidecar (event frames rebuilt from raw events), so it shows what a user of the dataset gets.
"""

from __future__ import annotations

import contextlib
import os
import uuid
from pathlib import Path

import numpy as np

from mmds.datasets import layout
from mmds.datasets import untrusted as U
from mmds.datasets.features import unflatten
from mmds.datasets.lerobot_read import Tables, depth_metres, depth_params
from mmds.datasets.sidecar import read_events, sidecar_path
from mmds.errors import MmdsError, MmdsRuntimeError
from mmds.fsio import fsync_dir, own_dir
from mmds.sensors.representations import event_frame
from mmds.spec import StreamSpec


def episode_frames(root: Path, episode: int) -> tuple[list[dict], list[StreamSpec], list[float]]:
    """Every frame of one episode as observation dicts (keys as in the environment)."""
    meta = layout.read_mmds_json(root)
    if meta is None:
        raise MmdsError(f"{root} is not an mmds dataset (no meta/mmds.json)")
    n = len(meta.get("episodes", []))
    if not 0 <= episode < n:
        raise MmdsError(f"--episode {episode} is out of range: the dataset has episodes 0..{n - 1}")
    if "lerobot" not in meta["formats"]:
        raise MmdsError("mmds view reads the LeRobot part; this dataset was collected with --format mcap only")
    U.read_info(root)  # before lerobot reads through it: templates inside the dataset, bounded shapes
    fields = ("key", "modality", "shape", "dtype", "unit", "normaliser", "camera", "names")
    streams = [StreamSpec(**{k: v for k, v in s.items() if k in fields} | {"shape": tuple(s["shape"])})
               for s in meta["spec"]["streams"]]
    rec = meta["episodes"][episode]
    events = {}
    for s in streams:
        if s.modality == "events" and s.camera in rec.get("event_cameras", []):
            events[s.camera] = read_events(sidecar_path(root, s.camera, episode), frames=rec["frames"],
                                           count=rec.get("events", {}).get(s.camera), sensor=tuple(s.shape[-2:]))
    tables = Tables(root)  # every table, row and file checked (MmdsError in one line)
    if not 0 <= episode < len(tables.episodes) or tables.episodes[episode]["length"] != rec["frames"]:
        have = tables.episodes[episode]["length"] if episode < len(tables.episodes) else 0
        raise MmdsRuntimeError(f"{root}: episode {episode} has {have} LeRobot frames, meta/mmds.json records "
                               f"{rec['frames']}: run `mmds validate {root}`")
    cols: dict[str, np.ndarray] = {}
    for s in streams:
        key = s.feature_key
        if s.modality == "events":
            continue
        if key not in tables.features:
            raise MmdsRuntimeError(f"{root}: stream {key} of meta/mmds.json is not in the LeRobot dataset: run "
                                   f"`mmds validate {root}`")
        ft = tables.features[key]
        if s.modality not in ("rgb", "depth", "segmentation"):  # low-dim streams are not drawn
            continue
        if ft["dtype"] == "video":
            x = tables.frames(key, episode)
            cols[key] = depth_metres(x[:, 0], depth_params(ft)) if s.modality == "depth" else x.transpose(0, 2, 3, 1)
        else:
            cols[key] = tables.values(key, episode)
    stamps = tables.values("t_ns", episode).reshape(-1) * 1e-9 if "t_ns" in tables.features \
        else tables.values("timestamp", episode).reshape(-1)
    frames, times = [], []
    for i in range(rec["frames"]):
        obs = {}
        for s in streams:
            if s.modality == "events":
                if s.camera in events:
                    ev, fi = events[s.camera]
                    obs[s.key] = event_frame(ev[fi == i], s.shape[-2], s.shape[-1])
            elif s.modality == "segmentation":
                obs[s.key] = unflatten(cols[s.feature_key][i], tables.features[s.feature_key])
            elif s.modality in ("rgb", "depth"):
                obs[s.key] = cols[s.feature_key][i]
        frames.append(obs)
        times.append(float(stamps[i]))
    times = [t - times[0] for t in times]  # seconds since the episode's first frame (bags: epoch times)
    shown = [s if s.modality != "events" else StreamSpec(s.key, "events", (2, *s.shape[-2:]), "float32", s.unit,
                                                         s.normaliser, s.camera) for s in streams]
    return frames, [s for s in shown if s.key in frames[0]], times


def view(root: str | Path, episode: int = 0, out: str | Path | None = None, rows: int = 8) -> dict:
    """Write ``episode-K.png`` (contact sheet) and ``episode-K.mp4`` (all modalities side by side)."""
    import av

    from mmds.viz import contact_sheet, to_rgb

    root = Path(root)
    out = Path(out) if out else own_dir(root, "views")  # a dataset's own views/: never a link out of it
    out.mkdir(parents=True, exist_ok=True)
    if out == root / "views":
        own_dir(root, "views")
    frames, streams, times = episode_frames(root, episode)
    picks = np.linspace(0, len(frames) - 1, num=min(rows, len(frames))).astype(int)
    sheet, video = out / f"episode-{episode:06d}.png", out / f"episode-{episode:06d}.mp4"
    with _replacing(sheet) as tmp:
        contact_sheet([frames[i] for i in picks], streams, tmp, times=[times[i] for i in picks],
                      title=f"{root.name} · episode {episode}")
    tiles = [np.concatenate([to_rgb(s, f[s.key]) for s in streams], axis=1) for f in frames]
    h, w = tiles[0].shape[:2]
    fps = int(round(layout.read_mmds_json(root)["spec"]["fps"]))
    with _replacing(video) as tmp, av.open(str(tmp), "w", format="mp4") as c:
        st = c.add_stream("libx264", rate=max(fps, 1), options={"crf": "18", "preset": "veryfast"})
        st.width, st.height, st.pix_fmt = w + w % 2, h + h % 2, "yuv420p"
        for tile in tiles:
            tile = np.pad(tile, ((0, h % 2), (0, w % 2), (0, 0)))
            for p in st.encode(av.VideoFrame.from_ndarray(tile, format="rgb24")):
                c.mux(p)
        for p in st.encode():
            c.mux(p)
    return {"contact_sheet": str(sheet), "video": str(video), "frames": len(frames),
            "streams": [s.key for s in streams]}


class _replacing:
    """``with _replacing(path) as tmp``: write ``tmp`` (a new name beside ``path``), then rename it over
    ``path``: a rename replaces a link or file at ``path``, never writes through a link to elsewhere."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.tmp = self.path.with_name(f".{self.path.stem}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}{self.path.suffix}")

    def __enter__(self) -> Path:
        return self.tmp

    def __exit__(self, kind, exc, tb) -> None:
        if kind is None and os.path.isfile(self.tmp) and not os.path.islink(self.tmp):
            os.replace(self.tmp, self.path)
            fsync_dir(self.path.parent)
        else:
            with contextlib.suppress(OSError):
                os.unlink(self.tmp)
