"""``mmds import --inspect BAG…``: topics, types, counts and rates, and a starter map file.

Reads ROS 1 bags, ROS 2 bags (sqlite3, MCAP) and bare ``.mcap`` files through rosbags'
``AnyReader`` (metadata only: no message is deserialised). Each topic gets the stream it would
become by its message type (``images.<name>`` for images, ``images.<name>_depth`` for depth
encodings, ``events.<name>`` for event messages, ``state`` / ``action`` for low-dimensional ones,
camera info into the spec, tf as extrinsics) — the starter map, written as YAML for editing.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

from mmds.errors import MmdsError

#: message type -> the kind of stream it becomes
KIND = {
    "sensor_msgs/msg/Image": "image", "sensor_msgs/msg/CompressedImage": "image",
    "sensor_msgs/msg/CameraInfo": "camera_info",
    "event_camera_msgs/msg/EventPacket": "events", "dvs_msgs/msg/EventArray": "events",
    "prophesee_event_msgs/msg/EventArray": "events",
    "sensor_msgs/msg/JointState": "state", "sensor_msgs/msg/Imu": "state", "nav_msgs/msg/Odometry": "state",
    "geometry_msgs/msg/Twist": "action", "geometry_msgs/msg/TwistStamped": "action",
    "tf2_msgs/msg/TFMessage": "tf",
}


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


def open_reader(paths: list[str | Path]):
    from rosbags.highlevel import AnyReader

    from mmds.rosimport.msgtypes import base_typestore

    ps = [Path(p) for p in paths]
    for p in ps:
        if not p.exists():
            raise MmdsError(f"{p}: no such bag (a ROS 1 .bag, a ROS 2 bag folder, or an .mcap file)")
    try:
        reader = AnyReader(ps, default_typestore=base_typestore())
        reader.open()
    except Exception as exc:  # noqa: BLE001 - rosbags raises its own errors for unreadable bags
        raise MmdsError(f"{', '.join(map(str, ps))}: not a readable bag ({type(exc).__name__}: "
                        f"{str(exc).splitlines()[0] if str(exc) else ''})") from None
    return reader


def inspect_bags(paths: list[str | Path]) -> list[TopicInfo]:
    """Per topic: type, count, time range (from the bag index, no deserialisation)."""
    reader = open_reader(paths)
    try:
        topics: dict[str, TopicInfo] = {}
        for c in reader.connections:
            info = topics.get(c.topic)
            if info is None:
                topics[c.topic] = TopicInfo(c.topic, c.msgtype, 0, 0, 0, KIND.get(c.msgtype))
        for c, t, _ in reader.messages():
            info = topics[c.topic]
            info.count += 1
            info.first_ns = t if info.first_ns == 0 else min(info.first_ns, t)
            info.last_ns = max(info.last_ns, t)
        return sorted(topics.values(), key=lambda i: i.topic)
    finally:
        reader.close()


def _name(topic: str) -> str:
    parts = [p for p in topic.strip("/").split("/") if p not in ("image_raw", "image", "compressed", "events")]
    return (parts[-1] if parts else topic.strip("/")).replace(".", "_") or "camera"


def starter_map(topics: list[TopicInfo]) -> dict:
    """The map that import would use without ``--map``: topic -> stream by message type."""
    streams, seen = {}, set()
    for t in topics:
        if t.kind is None:
            continue
        name = _name(t.topic)
        key = {"image": f"images.{name}", "events": f"events.{name}", "state": "state", "action": "action",
               "camera_info": f"camera_info.{name}", "tf": "tf"}[t.kind]
        if "depth" in t.topic.lower() and t.kind == "image":
            key = f"images.{name}_depth"
        base, i = key, 1
        while key in seen and t.kind in ("image", "events", "camera_info"):
            i += 1
            key = f"{base}{i}"
        seen.add(key)
        streams[t.topic] = {"stream": key, "type": t.msgtype}
    return {"format": "mmds-import-map/1", "streams": streams, "episodes": {"split": "per_bag", "gap_s": 1.0}}


def write_map(topics: list[TopicInfo], path: str | Path) -> Path:
    import yaml

    path = Path(path)
    path.write_text("# mmds import map: topic -> stream (edit, then: mmds import BAG --map THIS)\n"
                    + yaml.safe_dump(starter_map(topics), sort_keys=False))
    return path


def as_rows(topics: list[TopicInfo]) -> list[dict]:
    return [asdict(t) | {"rate_hz": round(t.rate_hz, 2)} for t in topics]
