"""The import map: which bag topic becomes which dataset stream (``mmds-import-map/1``, YAML).

::

    format: mmds-import-map/1
    streams:                                   # topic -> stream; topics not listed are left out
      /camera/color/image_raw: {stream: images.camera}
      /camera/depth/image_raw: {stream: images.camera_depth}
      /camera/color/camera_info: {stream: camera_info.camera}     # intrinsics into the spec
      /dvs/events: {stream: events.dvs}
      /joint_states: {stream: state}           # several topics may feed state (concatenated in order)
      /cmd_vel: {stream: action, align: hold}
      /tf: {stream: tf}
    episodes: {split: bag, gap_s: 1.0}         # bag: one episode per bag; gap: split at time gaps

Stream families and the message kinds they take: ``images.<name>`` (Image, CompressedImage),
``events.<name>`` (EventPacket, event_array_msgs / dvs / prophesee EventArray),
``camera_info.<name>`` (CameraInfo), ``state`` / ``physics`` / ``action`` / ``reward`` (JointState,
Imu, Twist(Stamped), Odometry, std_msgs Float32 / Float64 (MultiArray)), ``tf`` (TFMessage).
``align`` of a low-dimensional stream: ``interpolate`` (linear, the default for state and physics)
or ``hold`` (previous sample, the default for action and reward: a command holds until the next one).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

from mmds.errors import MmdsError
from mmds.userfiles import load_yaml

FORMAT = "mmds-import-map/1"
LOWDIM_STREAMS = ("state", "physics", "action", "reward")
SPLITS = ("bag", "gap")

#: message type -> the kind of data it carries
KIND = {
    "sensor_msgs/msg/Image": "image", "sensor_msgs/msg/CompressedImage": "image",
    "sensor_msgs/msg/CameraInfo": "camera_info",
    "event_camera_msgs/msg/EventPacket": "events", "event_array_msgs/msg/EventArray": "events",
    "dvs_msgs/msg/EventArray": "events",
    "prophesee_event_msgs/msg/EventArray": "events",
    "sensor_msgs/msg/JointState": "lowdim", "sensor_msgs/msg/Imu": "lowdim", "nav_msgs/msg/Odometry": "lowdim",
    "geometry_msgs/msg/Twist": "lowdim", "geometry_msgs/msg/TwistStamped": "lowdim",
    "std_msgs/msg/Float32MultiArray": "lowdim", "std_msgs/msg/Float64MultiArray": "lowdim",
    "std_msgs/msg/Float32": "lowdim", "std_msgs/msg/Float64": "lowdim",
    "tf2_msgs/msg/TFMessage": "tf",
}
_DROP = {"image_raw", "image", "image_rect", "image_rect_raw", "image_color", "compressed", "compresseddepth",
         "events", "camera_info", "color", "rgb", "depth", "aligned_depth_to_color", "segmentation"}


@dataclass(frozen=True)
class TopicMap:
    """One mapped topic: its stream, message type and (low-dimensional streams) alignment."""

    topic: str
    stream: str
    msgtype: str
    align: str = "interpolate"

    @property
    def family(self) -> str:
        """images (images.* and segmentation.*) | events | camera_info | lowdim | tf"""
        head = self.stream.split(".", 1)[0]
        return "lowdim" if head in LOWDIM_STREAMS else "images" if head == "segmentation" else head


@dataclass
class ImportMap:
    topics: list[TopicMap]
    split: str = "bag"
    gap_s: float = 1.0
    skipped: list[dict] = field(default_factory=list)  # mapped topics left out by --skip-unknown
    unmapped: list[dict] = field(default_factory=list)  # the bag's other topics, with why

    def to_dict(self) -> dict:
        return {"format": FORMAT, "streams": {t.topic: {"stream": t.stream, "type": t.msgtype, "align": t.align}
                                              for t in self.topics},
                "episodes": {"split": self.split, "gap_s": self.gap_s}}


def stream_name(topic: str) -> str:
    """A camera-ish name for a topic: ``/front/color/image_raw`` -> ``front``."""
    parts = [p for p in topic.strip("/").split("/") if p.lower() not in _DROP]
    name = parts[-1] if parts else topic.strip("/").split("/")[0]
    return re.sub(r"[^A-Za-z0-9_]", "_", name)[:64] or "camera"  # a bag's topic becomes a folder name


def camera_name(tm: TopicMap) -> str:
    """The camera of an image / events / camera_info stream (``images.front_depth`` -> ``front``)."""
    name = tm.stream.split(".", 1)[1] if "." in tm.stream else stream_name(tm.topic)
    return name[: -len("_depth")] if name.endswith("_depth") else name


def default_stream(topic: str, msgtype: str) -> str | None:
    """The stream a topic becomes without a map (None: left out)."""
    kind = KIND.get(msgtype)
    name, last = stream_name(topic), topic.rstrip("/").rsplit("/", 1)[-1].lower()
    if kind == "image":
        depthish = "depth" in topic.lower() and "segmentation" not in topic.lower()
        return f"segmentation.{name}" if "segmentation" in topic.lower() else \
            f"images.{name}_depth" if depthish else f"images.{name}"
    if kind == "events":
        return f"events.{name}"
    if kind == "camera_info":
        return f"camera_info.{name}"
    if kind == "tf":
        return "tf"
    if kind == "lowdim":
        if last in LOWDIM_STREAMS:
            return last
        short = msgtype.rsplit("/", 1)[-1]
        if short in ("Twist", "TwistStamped"):
            return "action"  # cmd_vel and the like
        if short in ("JointState", "Imu", "Odometry"):
            return "state"
    return None


def _default_align(stream: str) -> str:
    return "hold" if stream in ("action", "reward") else "interpolate"


def auto_map(topics: dict[str, str]) -> ImportMap:
    """Map by message type (topic -> msgtype given). A bag written by ``mmds collect`` (topics
    ``/mmds/state`` ...) keeps its own state: its ``/joint_states`` duplicate is left out."""
    own = "/mmds/state" in topics
    out, seen = [], set()
    for topic, msgtype in sorted(topics.items()):
        stream = default_stream(topic, msgtype)
        if stream is None or (own and msgtype == "sensor_msgs/msg/JointState"):
            continue
        if stream in seen and stream in ("action", "physics", "reward"):
            continue  # one topic each: the first (by name); map others explicitly
        base, i = stream, 1
        while stream in seen and stream.split(".", 1)[0] in ("images", "events", "camera_info", "segmentation"):
            i += 1
            stream = f"{base}{i}"
        seen.add(stream)
        out.append(TopicMap(topic, stream, msgtype, _default_align(stream)))
    return ImportMap(out)


def check_stream(topic: str, msgtype: str, stream: str) -> None:
    """Raise a one-line error when ``stream`` cannot hold messages of ``msgtype``."""
    kind = KIND.get(msgtype)
    head = stream.split(".", 1)[0]
    want = {"images": "image", "segmentation": "image", "events": "events", "camera_info": "camera_info",
            "tf": "tf"}.get(head, "lowdim" if stream in LOWDIM_STREAMS else None)
    named = head in ("images", "events", "camera_info", "segmentation")
    if want is None or (named and not re.fullmatch(r"[A-Za-z0-9_]{1,64}", stream.split(".", 1)[-1])):
        raise MmdsError(f"map: topic {topic}: stream {stream!r} is not a stream name (images.<name>, "
                        f"events.<name>, camera_info.<name>, segmentation.<name> with <name> of letters, digits and _; "
                        f"{', '.join(LOWDIM_STREAMS)}, tf)")
    if kind is None:
        raise MmdsError(f"map: topic {topic}: message type {msgtype} is not one mmds imports; leave the topic out "
                        "of the map (or use --skip-unknown)")
    if kind != want:
        raise MmdsError(f"map: topic {topic} ({msgtype}) cannot become stream {stream!r}: that stream takes "
                        f"{want} messages")


def load_map(path: str | Path, topics: dict[str, str], skip_unknown: bool = False) -> ImportMap:
    """Read and check a map file against the bag's topics (topic -> msgtype); with ``skip_unknown``
    topics of types mmds does not import are left out (listed in ``skipped``) instead of refused."""
    p = Path(path)
    if not p.is_file():
        raise MmdsError(f"--map {p}: no such file (write a starter map with `mmds import --inspect BAG --map {p}`)")
    data = load_yaml(p.read_text(), f"--map {p}") or {}
    if not isinstance(data, dict) or data.get("format", FORMAT) != FORMAT or not isinstance(data.get("streams"), dict):
        raise MmdsError(f"--map {p}: expected `format: {FORMAT}` and a `streams:` mapping of topic -> stream")
    out, seen, skipped = [], {}, []
    for topic, entry in data["streams"].items():
        if not isinstance(topic, str):
            raise MmdsError(f"--map {p}: streams key {topic!r} (a {type(topic).__name__}) is not a topic name: "
                            "write the topic, e.g. `/camera/image_raw: {stream: images.camera}`")
        entry = {"stream": entry} if isinstance(entry, str) or entry is None else entry
        if not isinstance(entry, dict):
            raise MmdsError(f"--map {p}: topic {topic}: expected {{stream: NAME}}")
        stream = entry.get("stream")
        if stream is None:
            continue  # explicitly left out
        if not isinstance(stream, str):
            raise MmdsError(f"--map {p}: topic {topic}: stream {stream!r} (a {type(stream).__name__}) is not a stream "
                            "name: write e.g. `stream: images.front`")
        if topic not in topics:
            raise MmdsError(f"--map {p}: topic {topic} is not in the bag (topics: {', '.join(sorted(topics))})")
        if skip_unknown and topics[topic] not in KIND:
            skipped.append({"topic": topic, "type": topics[topic], "reason": "not a message type mmds imports"})
            continue
        check_stream(topic, topics[topic], stream)
        if stream in seen and stream not in ("state", "tf"):
            raise MmdsError(f"--map {p}: topics {seen[stream]} and {topic} both map to {stream!r} (only state and "
                            "tf take several topics)")
        align = entry.get("align", _default_align(stream))
        if not isinstance(align, str) or align not in ("hold", "interpolate"):
            raise MmdsError(f"--map {p}: topic {topic}: align {align!r} is not hold or interpolate")
        seen[stream] = topic
        out.append(TopicMap(topic, stream, topics[topic], align))
    if not out and not skipped:
        raise MmdsError(f"--map {p}: maps no topic to a stream")
    ep = data.get("episodes") or {}
    if not isinstance(ep, dict):
        raise MmdsError(f"--map {p}: episodes is a {type(ep).__name__}, expected a mapping such as "
                        "`episodes: {split: gap, gap_s: 1.0}`")
    split = ep.get("split", "bag")
    if not isinstance(split, str) or split not in SPLITS:
        raise MmdsError(f"--map {p}: episodes.split {split!r} is not bag or gap")
    gap = ep.get("gap_s", 1.0)
    if isinstance(gap, bool) or not isinstance(gap, int | float) or not (math.isfinite(gap) and gap > 0):
        raise MmdsError(f"--map {p}: episodes.gap_s {gap!r} is not a positive finite number of seconds")
    return ImportMap(out, split, float(gap), skipped)
