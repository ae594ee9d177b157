"""LeRobot v3 through lerobot's own API: one-episode staging datasets, aggregation, reading.

Writing: each episode is its own small ``LeRobotDataset`` (``create`` / ``add_frame`` /
``save_episode`` / ``finalize``) so that no long-lived parquet writer has to survive a crash
(lerobot issues #2495, #2529, #3522). Videos use lerobot's streaming encoder (frames go
straight to PyAV, no PNG round trip); its queue is sized to the whole episode so it can never
drop a frame, and a dropped frame would be an error. Finished episodes are merged with
``lerobot.datasets.aggregate.aggregate_datasets`` (stream copy of videos).

LeRobot requires an integer fps (its video encoder rejects 12.5): ``meta/info.json`` holds
``round(fps)`` and ``meta/mmds.json`` the exact control rate; the exact simulation time of every
frame is the ``t_ns`` feature.
"""

from __future__ import annotations

import contextlib
import logging
import os
from pathlib import Path

from mmds.errors import MmdsError

REPO_ID = "mmds/dataset"
os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1: errors only (it prints its whole config otherwise)
CODECS = ("libsvtav1", "h264", "hevc")


@contextlib.contextmanager
def quiet_lerobot():
    """Silence lerobot's per-episode INFO logs, progress bars and FFmpeg chatter."""
    import av.logging

    logger = logging.getLogger("lerobot")
    old_level, old_tqdm = logger.level, os.environ.get("TQDM_DISABLE")
    logger.setLevel(logging.WARNING)
    os.environ["TQDM_DISABLE"] = "1"
    av.logging.set_level(av.logging.ERROR)
    try:
        import datasets

        datasets.disable_progress_bars()
        yield
    finally:
        logger.setLevel(old_level)
        if old_tqdm is None:
            os.environ.pop("TQDM_DISABLE", None)
        else:
            os.environ["TQDM_DISABLE"] = old_tqdm


def lerobot_fps(fps: float) -> int:
    return max(1, int(round(fps)))


def encoders(codec: str, depth_max: float, crf: int | None = None):
    """(rgb, depth) encoder configs: RGB with ``codec``; depth 12-bit lossless HEVC, linear in metres.

    Linear quantisation over [0, depth_max] keeps the error under ``depth_max / 8190`` (1.0 mm
    at cartpole's 8.5 m); lerobot's default log mapping would give 1.8 mm there.
    """
    from lerobot.configs.video import DepthEncoderConfig, RGBEncoderConfig

    if codec not in CODECS:
        raise MmdsError(f"unknown video codec {codec!r}: choose one of {', '.join(CODECS)}")
    extra = {"crf": crf} if crf is not None else {}
    if codec in ("h264", "hevc"):
        extra["preset"] = "veryfast"  # x264/x265's default "medium" costs ~3x the CPU at these sizes
    rgb = RGBEncoderConfig(vcodec=codec, video_backend="pyav", **extra)
    # lossless output does not depend on the preset: ultrafast only trades file size for speed;
    # no x265 thread pool: a collection worker is one core
    x265 = "lossless=1:log-level=error:pools=none:frame-threads=1"
    depth = DepthEncoderConfig(depth_min=0.0, depth_max=float(depth_max), use_log=False, video_backend="pyav",
                               preset="ultrafast", extra_options={"x265-params": x265})
    return rgb, depth


def depth_encoding(depth_max: float) -> dict:
    """How :func:`encoders` stores depth (the spec's ``depth_encoding`` entry)."""
    return {"codec": "hevc", "pix_fmt": "gray12le", "lossless": True, "depth_min": 0.0, "depth_max": float(depth_max),
            "use_log": False}


class EpisodeDataset:
    """A one-episode LeRobot dataset under ``root`` (which must not exist yet)."""

    def __init__(self, root: Path, fps: float, features: dict, codec: str, depth_max: float, max_frames: int,
                 robot_type: str = "mujoco"):
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        rgb, depth = encoders(codec, depth_max)
        self.has_video = any(ft["dtype"] == "video" for ft in features.values())
        with quiet_lerobot():
            self.ds = LeRobotDataset.create(
                REPO_ID, fps=lerobot_fps(fps), features=features, root=root, robot_type=robot_type,
                use_videos=self.has_video, video_backend="pyav", rgb_encoder=rgb, depth_encoder=depth,
                streaming_encoding=self.has_video, encoder_queue_maxsize=max_frames + 2, encoder_threads=1,
            )
        self.frames = 0

    def add(self, frame: dict) -> None:
        self.ds.add_frame(frame)
        self.frames += 1

    def close(self) -> None:
        """save_episode + finalize; raises if the encoder dropped any frame."""
        enc = getattr(self.ds.writer, "_streaming_encoder", None)
        dropped = dict(getattr(enc, "_dropped_frames", {}) or {})
        if any(dropped.values()):
            raise RuntimeError(f"video encoder dropped frames: {dropped}")
        with quiet_lerobot():
            self.ds.save_episode()
            self.ds.finalize()

    def abort(self) -> None:
        """Stop the encoder threads and close writers (before the episode's folder is deleted)."""
        with contextlib.suppress(Exception):
            self.ds.writer.cancel_pending_videos()
        with contextlib.suppress(Exception):
            self.ds.writer.close_writer()
        # lerobot's metadata flushes its buffer when garbage-collected (a safety net): an aborted
        # episode must not be flushed into its deleted folder later, so drop the buffer now
        meta = self.ds.meta
        with contextlib.suppress(Exception):
            meta._metadata_buffer.clear()
            writer = getattr(meta, "_pq_writer", None)
            if writer is not None:
                writer.close()
            meta._pq_writer = None
            meta._finalized = True


@contextlib.contextmanager
def _stderr_to_file():
    """Send file descriptor 2 to a temporary file (tqdm bars and FFmpeg's C-level chatter), replaying
    it only if the block fails."""
    import sys
    import tempfile

    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield
        except BaseException:
            os.dup2(saved, 2)
            tmp.seek(0)
            sys.stderr.write(tmp.read().decode(errors="replace")[-4000:])
            raise
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)


def aggregate(sources: list[Path], out: Path) -> None:
    """Merge complete LeRobot datasets (in order) into a new dataset at ``out``."""
    from lerobot.datasets.aggregate import aggregate_datasets

    with quiet_lerobot(), _stderr_to_file():
        aggregate_datasets([REPO_ID] * len(sources), REPO_ID, roots=[Path(s) for s in sources], aggr_root=out)


def open_dataset(root: str | Path, episodes: list[int] | None = None):
    """A plain ``LeRobotDataset`` reading depth in metres through PyAV."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    with quiet_lerobot():
        return LeRobotDataset(REPO_ID, root=root, episodes=episodes, video_backend="pyav", depth_output_unit="m")


