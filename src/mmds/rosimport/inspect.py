"""``mmds import --inspect BAG…``: topics, types, counts and rates, and a starter map file.

Reads ROS 1 bags, ROS 2 bags (sqlite3, MCAP) and bare ``.mcap`` files through rosbags'
``AnyReader`` (metadata only: no message is deserialised). Each topic gets the stream it would
become by its message type (:func:`mmds.rosimport.mapping.auto_map`) — the starter map, written
as YAML for editing.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import yaml
from rosbags.highlevel import AnyReader

from mmds.errors import MmdsError, MmdsRuntimeError
from mmds.rosimport.bounded import preflight
from mmds.rosimport.mapping import KIND, auto_map
from mmds.rosimport.msgtypes import base_typestore


@dataclass
class TopicInfo:
    topic: str
    msgtype: str
    count: int
    first_ns: int
    last_ns: int
    kind: str | None  # None: not imported by type

    @property
    def rate_hz(self) -> float:
        span = (self.last_ns - self.first_ns) / 1e9
        return (self.count - 1) / span if self.count > 1 and span > 0 else 0.0


def open_reader(paths: list[str | Path]) -> AnyReader:
    """The bags ``paths`` opened as one rosbags reader (the caller closes it); one-line errors.
    Each bag first passes :func:`mmds.rosimport.bounded.preflight` (decompression bounded)."""
    ps = [Path(p) for p in paths]
    for p in ps:
        if not p.exists():
            raise MmdsError(f"{p}: no such bag (a ROS 1 .bag, a ROS 2 bag folder, or an .mcap file)")
    preflight(ps)  # decompression bounded before rosbags inflates anything (mmds.rosimport.bounded)
    try:
        reader = AnyReader(ps, default_typestore=base_typestore())
        reader.open()
    except Exception as exc:  # noqa: BLE001 - rosbags raises its own errors for unreadable bags
        raise MmdsRuntimeError(f"{', '.join(map(str, ps))}: not a readable bag ({type(exc).__name__}: "
                        f"{str(exc).splitlines()[0] if str(exc) else ''})") from None
    return reader


def bag_error(paths: list[Path], exc: Exception) -> MmdsRuntimeError:
    """The one-line error for rosbags failing mid-read (``exc``: its exception)."""
    text = str(exc).splitlines()[0] if str(exc) else ""
    return MmdsRuntimeError(f"{', '.join(map(str, paths))}: the bag is truncated or corrupt ({type(exc).__name__}: "
                            f"{text[:160]}); re-record or repair it (e.g. `ros2 bag reindex`)")


def inspect_bags(paths: list[str | Path]) -> list[TopicInfo]:
    """Per topic: type, count, time range (from the bag index, no deserialisation)."""
    reader = open_reader(paths)
    try:
        topics: dict[str, TopicInfo] = {}
        for c in reader.connections:
            info = topics.get(c.topic)
            if info is None:
                topics[c.topic] = TopicInfo(c.topic, c.msgtype, 0, 0, 0, KIND.get(c.msgtype))
        try:
            for c, t, _ in reader.messages():
                info = topics[c.topic]
                info.count += 1
                info.first_ns = t if info.first_ns == 0 else min(info.first_ns, t)
                info.last_ns = max(info.last_ns, t)
        except MmdsError:
            raise
        except Exception as exc:  # noqa: BLE001 - rosbags' reader errors on a damaged file
            raise bag_error([Path(p) for p in paths], exc) from None
        return sorted(topics.values(), key=lambda i: i.topic)
    finally:
        reader.close()


def starter_map(topics: list[TopicInfo]) -> dict:
    """The map that import would use without ``--map`` (topics it leaves out: ``stream: null``)."""
    m = auto_map({t.topic: t.msgtype for t in topics}).to_dict()
    for t in topics:
        m["streams"].setdefault(t.topic, {"stream": None, "type": t.msgtype})
    return m


def write_map(topics: list[TopicInfo], path: str | Path) -> Path:
    path = Path(path)
    path.write_text("# mmds import map: topic -> stream (edit, then: mmds import BAG --map THIS)\n"
                    + yaml.safe_dump(starter_map(topics), sort_keys=False))
    return path


def as_rows(topics: list[TopicInfo]) -> list[dict]:
    return [asdict(t) | {"rate_hz": round(t.rate_hz, 2)} for t in topics]
