"""Options of ``mmds import`` (:class:`ImportConfig`) and the caps that keep a corrupt bag from
sizing an allocation; :meth:`ImportConfig.check` refuses bad options before any bag is opened."""

from __future__ import annotations

import math
from dataclasses import dataclass

from mmds.config import check_fields, opt, to_dict
from mmds.datasets import lerobot_io
from mmds.errors import MmdsError
from mmds.kinds import CSV, SIZE_HW

TIME_BASES = ("auto", "header", "receive")
MAX_FPS = 1000.0  # Hz: the default cap on the frame rate (ImportConfig.max_fps)
MAX_FRAMES = 1_000_000  # the default cap on one episode's frames (ImportConfig.max_frames)


@dataclass
class ImportConfig:
    """Options of ``mmds import`` (``map`` None: map by message type), built like every config by
    :func:`mmds.config.from_dict` (the command line, ``--config`` files)."""

    LABEL = "`mmds import`"

    bags: tuple[str, ...] = opt((), "ROS 1 .bag files, ROS 2 bag folders (sqlite3 / MCAP) or .mcap files.",
                                kind=CSV, argument=True)
    out: str = opt("", "New dataset folder.")
    map: str | None = opt(None, "Map file (topic -> stream), YAML; default: map by message type.")
    fps: float | None = opt(None, "Frame rate every stream is aligned to, Hz (default: the first image topic's "
                            "rate).")
    split: str | None = opt(None, "Episodes: bag (one per bag) or gap (all bags as one timeline, cut at time gaps). "
                            "Default: the map's, else bag.")
    gap_s: float | None = opt(None, "With --split gap: seconds without messages that end an episode (default: the "
                              "map's, else 1.0).", flag="--gap")
    time: str = opt("auto", "auto (header stamps when every message has one), header or receive.")
    skip_unknown: bool = opt(False, "Leave out (and list) topics of unknown types or encodings, or that do not "
                             "decode.")
    depth_max: float | None = opt(None, "Depth video range in metres, deeper clips (default 10, or an mmds MCAP's "
                                  "own).")
    codec: str = opt("h264", "RGB video codec: h264, libsvtav1 or hevc.")
    task: str | None = opt(None, "LeRobot task string (default: the bag's name).")
    size: tuple[int, int] | None = opt(None, "Resize images to N x N or WxH pixels (camera intrinsics scaled; events "
                                       "keep the sensor's resolution). Default: as recorded.", kind=SIZE_HW)
    max_fps: float = opt(MAX_FPS, "Refuse frame rates above this (Hz): a corrupt stamp or a 1 ns gap must not "
                         "allocate billions of frames.")
    max_frames: int = opt(MAX_FRAMES, "Refuse episodes longer than this many frames.")

    def to_dict(self) -> dict:
        """JSON-ready options (tuples as lists), as saved in ``.mmds/import.json`` and ``mmds.json``."""
        return to_dict(self)

    def check(self) -> None:
        """Raise :class:`MmdsError` (one line naming the fix) for options no import can use."""
        check_fields(self)
        if not self.bags:
            raise MmdsError("give at least one bag")
        if not self.out:
            raise MmdsError("give --out DIR (a new folder for the dataset), or --inspect to only list the topics")
        if self.time not in TIME_BASES:
            raise MmdsError(f"--time {self.time!r}: choose auto, header or receive")
        for flag, value in (("--fps", self.fps), ("--gap", self.gap_s), ("--depth-max", self.depth_max)):
            if value is not None and not (math.isfinite(value) and value > 0):  # a positive finite number
                raise MmdsError(f"{flag} must be positive, got {value:g}" if value <= 0 else
                                f"{flag} must be a finite number, got {value}")
        if not (self.max_fps > 0 and self.max_frames >= 1):
            raise MmdsError(f"--max-fps and --max-frames must be positive, got {self.max_fps} and {self.max_frames}")
        if self.fps is not None and self.fps > self.max_fps:
            raise MmdsError(f"--fps {self.fps:g} is above the cap of {self.max_fps:g} frames/s: give a lower --fps, "
                            "or raise the cap with --max-fps")
        if self.codec not in lerobot_io.CODECS:
            raise MmdsError(f"unknown video codec {self.codec!r}: choose one of {', '.join(lerobot_io.CODECS)}")
        if self.size is not None and (len(self.size) != 2 or min(self.size) < 1):
            raise MmdsError(f"--size {self.size}: expected N or WxH in pixels")
