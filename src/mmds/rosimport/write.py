"""Pass two of ``mmds import`` and the writing: image messages are decoded in bag order — only those
some frame shows — and each frame is written as soon as its images are in, so memory holds a few
images, not the bag. Each episode is staged through :func:`mmds.datasets.layout.stage_episode`
(its one-episode LeRobot dataset, its event sidecars, ``episode.json``; fsynced, then renamed)."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.interfaces import Connection

from mmds.datasets import layout
from mmds.datasets.episode_writer import FastEpisodeDataset
from mmds.datasets.features import to_frame
from mmds.errors import MmdsError, MmdsRuntimeError
from mmds.rosimport import decode
from mmds.rosimport.events import write_sidecar
from mmds.rosimport.inspect import bag_error, open_reader
from mmds.rosimport.plan import Episode
from mmds.rosimport.scan import Progress, bag_name
from mmds.rosimport.topics import TopicData

Images = Callable[[int], dict[str, np.ndarray]]  # frame k -> {image stream: array}, called in frame order


class EpisodeSink:
    """Writes planned episodes, frame by frame, into ``root``'s staging (episode 0, 1, ...)."""

    def __init__(self, root: Path, fps: float, features: dict, codec: str, depth_max: float, task: str):
        self.root = root
        self.fps = fps  # Hz
        self.features = features  # LeRobot features
        self.codec = codec
        self.depth_max = depth_max  # m
        self.task = task
        self.index = 0  # the next episode's index

    def write(self, ep: Episode, images: Images) -> None:
        """Stage episode ``ep``; ``images(k)`` gives frame ``k``'s images."""
        with layout.stage_episode(self.root, self.index) as stage:
            self._write_frames(stage.path / "lerobot", ep, images)
            counts = {cam: write_sidecar(stage.path / "events" / f"{cam}.parquet", ev, ep.frame_t)
                      for cam, ev in ep.events.items()}
            stage.finish({"episode_index": self.index, "seed": None, "frames": len(ep.frame_t),
                          "t_ns_first": int(ep.frame_t[0]), "t_ns_last": int(ep.frame_t[-1]),
                          "event_cameras": sorted(ep.events), "mcap": False, "events": counts, "bag": ep.bag})
        self.index += 1

    def _write_frames(self, path: Path, ep: Episode, images: Images) -> None:
        """The episode's one-episode LeRobot dataset at ``path``."""
        lr = FastEpisodeDataset(path, self.fps, self.features, self.codec, self.depth_max, robot_type="ros")
        try:
            n = len(ep.frame_t)
            for k in range(n):
                lr.add(self._frame(ep, k, images(k), k == n - 1))
            lr.close()
        except BaseException as exc:
            lr.abort()
            import av  # PyAV: imported here, not at the top, so that importing mmds.rosimport does not load it

            if isinstance(exc, av.error.FFmpegError):  # e.g. images below the encoder's minimum size
                why = str(exc).rsplit(";", 1)[-1].strip()[:120]
                raise MmdsRuntimeError(f"the video encoder refused the images ({exc.strerror}; {why}): choose "
                                       "another --size or --codec") from None
            raise

    def _frame(self, ep: Episode, k: int, obs: dict[str, np.ndarray], last: bool) -> dict:
        """Frame ``k`` of ``ep`` as a LeRobot frame (``obs``: its images, completed here)."""
        for stream, dtype in (("state", np.float32), ("physics", np.float64)):
            if stream in ep.lowdim:
                obs[stream] = ep.lowdim[stream][k].astype(dtype)
        action = ep.lowdim["action"][k] if "action" in ep.lowdim else np.zeros(0)
        reward = float(ep.lowdim["reward"][k][0]) if "reward" in ep.lowdim else 0.0
        frame = to_frame(obs, action, reward, last, self.features, self.task)
        frame["t_ns"] = np.array([ep.frame_t[k]], np.int64)
        return frame


def _last_uses(episodes: list[Episode], image_topics: list[str]) -> dict[tuple[str, int], tuple[int, int]]:
    """(topic, message index) -> (episode, frame) of the image's last showing."""
    last: dict[tuple[str, int], tuple[int, int]] = {}
    for e, ep in enumerate(episodes):
        for t in image_topics:
            for k, i in enumerate(ep.holds[t]):
                last[(t, int(i))] = (e, k)
    return last


def second_pass(paths: list[Path], topics: Mapping[str, TopicData], episodes: list[Episode], sink: EpisodeSink,
                progress: Progress = None) -> None:
    """Decode the shown images of bags ``paths`` in bag order and write each episode of the group as
    its frames complete (an image is dropped from memory after its last showing)."""
    image_topics = [t for t, r in topics.items() if r.family == "images"]
    if not image_topics:
        for ep in episodes:
            sink.write(ep, lambda k: {})
        return
    last_use = _last_uses(episodes, image_topics)
    need: dict[str, set[int]] = {t: set() for t in image_topics}  # the images some frame shows
    for t, i in last_use:
        need[t].add(i)
    reader = open_reader(paths)
    cache: dict[tuple[str, int], np.ndarray] = {}
    try:
        conns = [c for c in reader.connections if c.topic in need]
        stream = _decoded_images(reader, paths, conns, topics, need, progress)
        for e, ep in enumerate(episodes):
            def images(k: int, e: int = e, ep: Episode = ep) -> dict[str, np.ndarray]:
                out = {}
                for t in image_topics:
                    key = (t, int(ep.holds[t][k]))
                    while key not in cache:  # decode ahead (bag order) until this frame's image is in
                        topic, i, arr = next(stream)
                        cache[(topic, i)] = arr
                    out[topics[t].map.stream] = cache[key]
                    if last_use[key] == (e, k):
                        del cache[key]
                return out

            sink.write(ep, images)
    finally:
        reader.close()


def _decoded_images(reader: AnyReader, paths: list[Path], conns: list[Connection], topics: Mapping[str, TopicData],
                    need: dict[str, set[int]], progress: Progress) -> Iterator[tuple[str, int, np.ndarray]]:
    """(topic, message index, image at its written size) of each needed image, in bag order."""
    counters = {c.topic: -1 for c in conns}
    try:
        for c, _t, raw in reader.messages(connections=conns):
            counters[c.topic] += 1
            i = counters[c.topic]
            if progress:
                progress(1)
            if i not in need[c.topic]:
                continue
            meta = topics[c.topic].image
            try:
                kind, arr = decode.image_message(c.topic, topics[c.topic].map.msgtype,
                                                 reader.deserialize(raw, c.msgtype))
                if arr.shape != meta.shape:
                    raise MmdsRuntimeError(f"topic {c.topic}: image {i} is {arr.shape}, the first was {meta.shape} "
                                           "(fields width, height)")
                if kind != meta.kind:  # pass 1 compared the encodings already
                    raise MmdsRuntimeError(f"topic {c.topic}: image {i} decodes to {kind}, the first to {meta.kind}")
            except MmdsError as exc:
                raise type(exc)(f"{bag_name(c, paths)}: {exc}") from None
            yield c.topic, i, decode.resize(kind, arr, meta.resize) if meta.resize else arr
    except MmdsError:
        raise
    except Exception as exc:  # noqa: BLE001 - rosbags' reader errors on a damaged file
        raise bag_error(paths, exc) from None
