"""``meta/mmds.json`` as typed, bounded models: every dataset read by mmds (``info``, ``validate``,
``view``, ``cache``, ``pretrain``, commits) is parsed through :class:`DatasetMeta` first, so a
damaged or hand-edited file is refused in one line naming the field, never a traceback later.

The spec and the recorded configuration stay JSON-like values (bounded in size and depth): they
describe the environment or the import, and their readers check what they use.
"""

from __future__ import annotations

from dataclasses import dataclass

from mmds.config import from_dict, opt
from mmds.datasets.untrusted import MAX_EVENTS, check_spec
from mmds.errors import MmdsError, MmdsRuntimeError
from mmds.kinds import JSON_BOOL, JSON_INT, JSON_STRS, PLAIN

DATASET_FORMAT = "mmds-dataset/1"
MAX_EPISODES = 10_000_000
MAX_FRAMES = 1_000_000  # per episode (collect's --max-steps and import's --max-frames caps)
INT64 = (-(2**63), 2**63 - 1)


@dataclass
class EpisodeRecord:
    """One committed episode (``episodes[i]`` of ``mmds.json``; also each staged ``episode.json``)."""

    LABEL = "an episode record"

    episode_index: int = opt(help="Its index, 0, 1, ...", bounds=(0, MAX_EPISODES), kind=JSON_INT)
    frames: int = opt(help="Frames in the episode.", bounds=(1, MAX_FRAMES), kind=JSON_INT)
    t_ns_first: int = opt(help="Time of its first frame, ns.", bounds=INT64, kind=JSON_INT)
    t_ns_last: int = opt(help="Time of its last frame, ns.", bounds=INT64, kind=JSON_INT)
    seed: int | None = opt(None, "Its seed (None: imported).", bounds=INT64, kind=JSON_INT)
    event_cameras: tuple[str, ...] = opt((), "Cameras with an event sidecar.", kind=JSON_STRS)
    mcap: bool = opt(False, "Has an MCAP file.", kind=JSON_BOOL)
    events: dict = opt({}, "Raw events per event camera.", kind=PLAIN)
    bytes: int = opt(0, "Bytes on disk when staged.", bounds=(0, None), kind=JSON_INT)
    bag: str | None = opt(None, "The bag it was imported from.")

    def check(self) -> EpisodeRecord:
        if self.t_ns_last < self.t_ns_first:
            raise MmdsError(f"episode {self.episode_index}: t_ns_last is before t_ns_first")
        if not isinstance(self.events, dict):
            raise MmdsError(f"episode {self.episode_index}: events must be a mapping of camera to count")
        for cam, n in self.events.items():
            if isinstance(n, bool) or not isinstance(n, int) or not 0 <= n <= MAX_EVENTS:
                raise MmdsError(f"episode {self.episode_index}: events.{cam} must be a count, got {n!r}")
        return self


@dataclass
class DatasetMeta:
    """The whole of ``meta/mmds.json``."""

    LABEL = "meta/mmds.json"

    format: str = opt(help="mmds-dataset/1.")
    spec: dict = opt(help="Streams, cameras, fps, condition, ...", kind=PLAIN)
    formats: tuple[str, ...] = opt(("lerobot",), "lerobot and / or mcap.", kind=JSON_STRS)
    config: dict = opt({}, "The collection's or import's options.", kind=PLAIN)
    policy: dict | None = opt(None, "The collection's policy.", kind=PLAIN)
    command: list | None = opt(None, "The command line.", kind=PLAIN)
    versions: dict = opt({}, "Package versions.", kind=PLAIN)
    features: tuple[str, ...] = opt((), "LeRobot feature names.", kind=JSON_STRS)
    import_: dict | None = opt(None, "What the import read and how.", kind=PLAIN, key="import")
    episodes: list[EpisodeRecord] = opt([], "The committed episodes, in order.", max_items=MAX_EPISODES)

    def check(self) -> DatasetMeta:
        if self.format != DATASET_FORMAT:
            raise MmdsError(f"format {self.format!r}: expected {DATASET_FORMAT}")
        if not isinstance(self.spec, dict) or not isinstance(self.config, dict):
            raise MmdsError("spec and config must be mappings")
        fps = self.spec.get("fps")
        if isinstance(fps, bool) or not isinstance(fps, int | float) or not 0 < fps <= 100_000:
            raise MmdsError(f"spec.fps must be a frame rate in Hz, got {fps!r}")
        if not isinstance(self.spec.get("streams", []), list):
            raise MmdsError("spec.streams must be a list")
        check_spec(self.spec)  # what info / view / cache / the loader read from it, bounded
        for i, e in enumerate(self.episodes):
            e.check()
            if e.episode_index != i:
                raise MmdsError(f"episodes[{i}] has episode_index {e.episode_index}")
        return self


def parse_meta(data: object, where: str) -> DatasetMeta:
    """``data`` (parsed JSON) as a :class:`DatasetMeta`, or a one-line :class:`MmdsRuntimeError`."""
    try:
        return from_dict(DatasetMeta, data, where)
    except MmdsError as exc:
        raise MmdsRuntimeError(f"{exc}: the dataset's metadata is damaged (restore meta/mmds.json, or pull the "
                               "dataset again)") from None


def parse_episode(data: object, where: str, index: int) -> dict:
    """A staged ``episode.json`` (it may have been planted) as the record of episode ``index``: typed and
    bounded as :class:`EpisodeRecord`, its ``episode_index`` ``index``; else one :class:`MmdsRuntimeError` line."""
    try:
        rec = from_dict(EpisodeRecord, data, where)
    except MmdsError as exc:
        raise MmdsRuntimeError(f"{exc}: the staged episode is damaged or planted (delete its folder)") from None
    if rec.episode_index != index:
        raise MmdsRuntimeError(f"{where}: episode_index {rec.episode_index} is not {index}: the staged episode is "
                               "damaged or planted (delete its folder)")
    return data
