"""Pass one of ``mmds import``: read one bag group, keep what the plan needs, freeze it.

Every mapped message except images is decoded — low-dimensional values, events (stateful packet
decoders, fed in bag order; events outside the sensor's width x height are dropped and counted
there and then), camera info, tf — and every message's header stamp and receive time are kept in
compact columns (:mod:`mmds.rosimport.buffers`: the values' own bytes, no Python object per
value); the first image of each topic is decoded to learn its kind and size.

One builder per topic accumulates (its fields keep their types: columns stay columns);
:func:`scan_group` then chooses the time base (``auto``: header stamps when every mapped message
has one, else receive times) and each builder's ``finish`` returns the frozen
:class:`~mmds.rosimport.topics.TopicData`, events sorted by time on that base.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from types import MappingProxyType

import numpy as np
from rosbags.highlevel import AnyReader

from mmds.errors import MmdsError, MmdsRuntimeError
from mmds.rosimport import decode
from mmds.rosimport.buffers import Column
from mmds.rosimport.events import PACKET_ENCODINGS, PacketDecoder, event_array, inside_sensor, sensor_size
from mmds.rosimport.inspect import bag_error, open_reader
from mmds.rosimport.mapping import ImportMap, TopicMap, camera_name
from mmds.rosimport.topics import EventRows, ImageMeta, LowdimRows, Scan, TopicData, frozen
from mmds.sensors.events import EVENT_DTYPE

Progress = Callable[[int], None] | None  # called with 1 per message read


class TopicBuilder:
    """Pass-one accumulator of one mapped topic: header stamps and receive times (ns) per message;
    subclasses keep their family's values."""

    def __init__(self, tm: TopicMap):
        self.map = tm
        self.stamps = Column(np.int64)  # ns; 0 where the message has no header stamp
        self.recv = Column(np.int64)  # ns
        self.when = ""  # the message being added: "at T s (header stamp | received)", for errors

    def __len__(self) -> int:
        return len(self.recv)

    def add(self, msg, t_recv: int) -> None:
        """Keep one deserialised message received at ``t_recv`` ns."""
        self.recv.append(t_recv)
        stamp = decode.stamp_ns(msg, 0)
        self.stamps.append(stamp)
        self.when = f"at {stamp / 1e9:.9f} s (header stamp)" if stamp > 0 else f"at {t_recv / 1e9:.9f} s (received)"
        self._add(msg)

    def _add(self, msg) -> None:
        """The family's part of :meth:`add` (nothing for a topic that only has times)."""

    def finish(self, stamps: np.ndarray, recv: np.ndarray, base: str) -> TopicData:
        """The frozen topic, given its finished clocks (``stamps``, ``recv``: (N,) ns) and the
        group's time base (header | receive)."""
        return TopicData(self.map, *_clocks(stamps, recv, base))


class ImageBuilder(TopicBuilder):
    """Images: only the first one is decoded (kind and shape); pass two decodes those shown."""

    def __init__(self, tm: TopicMap, resize: tuple[int, int] | None):
        super().__init__(tm)
        self.resize = resize  # (height, width) written, or None
        self.kind: str | None = None
        self.shape: tuple[int, ...] | None = None
        self.encoding: str | None = None  # the first message's encoding (Image) or format (CompressedImage)

    def _add(self, msg) -> None:
        enc = decode.encoding(self.map.msgtype, msg)
        raw = not self.map.msgtype.endswith("CompressedImage")
        if self.kind is None:
            self.kind, arr = decode.image_message(self.map.topic, self.map.msgtype, msg)
            self.shape, self.encoding = arr.shape, enc
            return
        i = len(self) - 1
        if enc != self.encoding:  # same shape, other pixels: 16UC1 mm depth read as 16SC1 labels, ...
            raise MmdsRuntimeError(f"topic {self.map.topic}: image {i} {self.when} has encoding {enc!r}, the first "
                                   f"had {self.encoding!r} (field {'encoding' if raw else 'format'}): one topic "
                                   "must keep one encoding; split the bag or leave the topic out")

    def finish(self, stamps: np.ndarray, recv: np.ndarray, base: str) -> TopicData:
        meta = ImageMeta(self.kind, self.shape, self.resize) if self.kind is not None else None
        return TopicData(self.map, *_clocks(stamps, recv, base), image=meta)


_VALUE_FIELD = {"JointState": "position, velocity and effort", "Float32MultiArray": "data", "Float64MultiArray": "data"}


class LowdimBuilder(TopicBuilder):
    """Low-dimensional values: one float64 row per message, as many values as the first had."""

    def __init__(self, tm: TopicMap):
        super().__init__(tm)
        self.names: list[str] | None = None
        self.values: Column | None = None  # (N, D) float64 rows, made at the first message

    def _add(self, msg) -> None:
        vals, names = decode.lowdim(self.map.msgtype, msg)
        topic, i = self.map.topic, len(self) - 1
        if len(vals) == 0:
            raise MmdsRuntimeError(f"topic {topic}: message {i} {self.when} has no values (field "
                                   f"{_VALUE_FIELD.get(self.map.msgtype.rsplit('/', 1)[-1], 'data')} is empty): "
                                   "leave the topic out of the map")
        bad = ~np.isfinite(vals)
        if bad.any():  # refused, not imported: validate rejects non-finite state
            shown = ", ".join(f"{names[j] if j < len(names) else j}={vals[j]}" for j in np.flatnonzero(bad)[:4])
            raise MmdsRuntimeError(f"topic {topic}: message {i} {self.when} has {int(bad.sum())} non-finite "
                                   f"value(s) ({shown}): mmds imports finite values only; leave the topic out of the "
                                   "map, or clean the bag")
        if self.names is None:
            self.names, self.values = names, Column(np.float64, len(names))
        elif len(vals) != len(self.names):
            raise MmdsRuntimeError(f"topic {self.map.topic}: message {len(self.values)} has {len(vals)} values, the "
                                   f"first had {len(self.names)} (names {self.names[:4]}...)")
        self.values.append(vals)

    def finish(self, stamps: np.ndarray, recv: np.ndarray, base: str) -> TopicData:
        rows = LowdimRows(tuple(self.names), frozen(self.values.finish())) if self.names is not None else None
        return TopicData(self.map, *_clocks(stamps, recv, base), lowdim=rows)


class CameraInfoBuilder(TopicBuilder):
    """Camera info: the first message's intrinsics."""

    def __init__(self, tm: TopicMap, resize: tuple[int, int] | None = None):
        super().__init__(tm)
        self.resize = resize  # (height, width) the images are written at: the intrinsics are scaled to it
        self.info: dict | None = None

    def _add(self, msg) -> None:
        if self.info is None:
            info = decode.camera_info(msg)
            if self.resize and min(info["height"], info["width"]) < 1:  # nothing to scale the intrinsics from
                raise MmdsRuntimeError(f"topic {self.map.topic}: CameraInfo {self.when} is {info['width']}x"
                                       f"{info['height']} pixels (fields width, height), so its intrinsics cannot be "
                                       f"scaled to --size {self.resize[1]}x{self.resize[0]}: leave the topic out of "
                                       "the map, or import without --size")
            self.info = info

    def finish(self, stamps: np.ndarray, recv: np.ndarray, base: str) -> TopicData:
        return TopicData(self.map, *_clocks(stamps, recv, base), camera_info=self.info)


class TfBuilder(TopicBuilder):
    """tf: the first pose of each ``parent->child`` pair ([x, y, z, qx, qy, qz, qw])."""

    def __init__(self, tm: TopicMap):
        super().__init__(tm)
        self.transforms: dict[str, list[float]] = {}

    def _add(self, msg) -> None:
        for k, v in decode.transforms(msg).items():
            self.transforms.setdefault(k, v)

    def finish(self, stamps: np.ndarray, recv: np.ndarray, base: str) -> TopicData:
        return TopicData(self.map, *_clocks(stamps, recv, base), transforms=MappingProxyType(dict(self.transforms)))


class EventBuilder(TopicBuilder):
    """Events: decoded per message, off-sensor events dropped (and counted) once the size is known."""

    def __init__(self, tm: TopicMap):
        super().__init__(tm)
        self.events = Column(EVENT_DTYPE)  # (M,) on the packets' (header) clock, in bag order
        self.decoder: PacketDecoder | None = None  # stateful EventPacket decoder
        self.size: tuple[int, int] | None = None  # (height, width) px, from the messages
        self.unchecked = False  # some events were kept before the size was known
        self.outside = 0  # events dropped outside the sensor

    def _add(self, msg) -> None:
        encodings = PACKET_ENCODINGS.get(self.map.msgtype)
        if encodings is not None:
            self.decoder = self.decoder or PacketDecoder(self.map.topic, encodings)
            ev = self.decoder.decode(msg)
            self.size = self.size or self.decoder.size
        else:
            ev = event_array(msg)
            self.size = self.size or sensor_size(self.map.topic, int(msg.height), int(msg.width))
        if self.size is None:  # no size in the messages (yet): checked against the camera's in finish
            self.unchecked = self.unchecked or len(ev) > 0
        else:
            ev, n_out = inside_sensor(ev, self.size)
            self.outside += n_out
        self.events.extend(ev)

    def resolve_size(self, infos: dict[str, dict]) -> None:
        """Settle the sensor's (height, width): the messages', else the camera_info of its camera
        (``infos``: camera name -> decoded camera info); raises when neither gives one."""
        cam = camera_name(self.map)
        info = infos.get(cam)
        self.size = self.size or (sensor_size(self.map.topic, int(info["height"]), int(info["width"])) if info
                                  else None)
        if self.size:
            return
        raise MmdsRuntimeError(f"topic {self.map.topic}: the event messages give no sensor size (width and height 0) "
                               f"and no camera_info of camera {cam} does: map the camera's CameraInfo topic to "
                               f"camera_info.{cam} (--map), or leave the topic out")

    def finish(self, stamps: np.ndarray, recv: np.ndarray, base: str) -> TopicData:
        """Also the events: inside the sensor (:meth:`resolve_size` first), on ``base`` (decoders
        give the header clock), sorted by time."""
        ev, outside = self.events.finish(), self.outside
        if self.unchecked:
            ev, n_out = inside_sensor(ev, self.size)
            outside += n_out
        if base == "receive" and len(stamps):  # shift to receive time (in place: the array is ours alone)
            ev["t_ns"] += int(recv[0] - stamps[0])
        if len(ev) > 1 and np.any(ev["t_ns"][1:] < ev["t_ns"][:-1]):  # in order already, as a rule
            ev = ev[np.argsort(ev["t_ns"], kind="stable")]
        t = np.ascontiguousarray(ev["t_ns"])
        rows = EventRows(frozen(ev), frozen(t), self.size, outside)
        return TopicData(self.map, *_clocks(stamps, recv, base), events=rows)


def bag_name(conn, paths: list[Path]) -> str:
    """The bag file (or ROS 2 folder) a connection of an ``AnyReader`` over ``paths`` belongs to."""
    path = getattr(getattr(conn, "owner", None), "path", None)
    return str(path) if path is not None else ", ".join(map(str, paths))


def _builder(tm: TopicMap, resize: tuple[int, int] | None) -> TopicBuilder:
    fam = tm.family
    if fam == "images":
        return ImageBuilder(tm, resize)
    if fam == "camera_info":
        return CameraInfoBuilder(tm, resize)
    return {"events": EventBuilder, "lowdim": LowdimBuilder, "tf": TfBuilder}.get(fam, TopicBuilder)(tm)


def _clocks(stamps: np.ndarray, recv: np.ndarray, base: str) -> tuple[np.ndarray, np.ndarray]:
    """(times on ``base``, receive times): both (N,) int64 ns, read-only."""
    return frozen(stamps if base == "header" else recv), frozen(recv)


def choose_time_base(stamps: list[np.ndarray], mode: str) -> str:
    """``mode`` unless ``auto``: then header when every message (of every topic) has a stamp."""
    if mode != "auto":
        return mode
    return "header" if all(bool(np.all(s > 0)) for s in stamps) else "receive"


def scan_group(paths: list[Path], imap: ImportMap, skip: bool, time_mode: str,
               resize: tuple[int, int] | None = None, progress: Progress = None) -> Scan:
    """Pass one over the bags ``paths`` (read as one timeline): every mapped topic frozen on the
    chosen time base (``time_mode``: auto | header | receive). With ``skip``, a topic whose messages
    do not decode is left out (listed in ``Scan.skipped``) instead of refused; ``resize``: the
    (height, width) images are written at."""
    reader = open_reader(paths)
    try:
        builders, skipped = _builders(reader, imap, skip, resize)
        if builders:  # rosbags reads every connection when given none
            _read_messages(reader, paths, builders, skipped, skip, progress)
    finally:
        reader.close()
    left = tuple({"topic": t, "type": b.map.msgtype, "reason": skipped[t]} for t, b in builders.items()
                 if t in skipped)
    kept = {t: b for t, b in builders.items() if t not in skipped}
    return _finish(tuple(paths), kept, time_mode, left)


def _builders(reader: AnyReader, imap: ImportMap, skip: bool,
              resize: tuple[int, int] | None) -> tuple[dict[str, TopicBuilder], dict[str, str]]:
    """A builder per mapped topic the bags have (map order), and topic -> why it is left out for
    those whose type the bag does not define (refused without ``skip``)."""
    present = {c.topic for c in reader.connections}
    builders: dict[str, TopicBuilder] = {}
    skipped: dict[str, str] = {}
    for t in imap.topics:
        if t.topic not in present:
            continue
        builders[t.topic] = _builder(t, resize)
        if t.msgtype not in reader.typestore.fielddefs:
            reason = "its message type is not defined in the bag and rosbags does not know it"
            if not skip:
                raise MmdsError(f"topic {t.topic}: {t.msgtype}: {reason}; use --skip-unknown to leave it out")
            skipped[t.topic] = reason
    return builders, skipped


def _read_messages(reader: AnyReader, paths: list[Path], builders: dict[str, TopicBuilder], skipped: dict[str, str],
                   skip: bool, progress: Progress) -> None:
    """Feed every message of the builders' topics to its builder, in bag order; a topic that fails
    goes into ``skipped`` (with ``skip``) and its later messages are passed over."""
    conns = [c for c in reader.connections if c.topic in builders]
    try:
        for c, t_recv, raw in reader.messages(connections=conns):
            if progress:
                progress(1)
            if c.topic in skipped:
                continue
            try:
                why = _add_message(reader, builders[c.topic], c.msgtype, raw, int(t_recv), skip)
            except MmdsError as exc:  # the bag the message came from, first
                raise type(exc)(f"{bag_name(c, paths)}: {exc}") from None
            if why is not None:
                skipped[c.topic] = why
    except MmdsError:
        raise
    except Exception as exc:  # noqa: BLE001 - rosbags' reader errors on a damaged file
        raise bag_error(paths, exc) from None


def _add_message(reader: AnyReader, b: TopicBuilder, msgtype: str, raw: bytes, t_recv: int, skip: bool) -> str | None:
    """Deserialise and keep one message; returns why its topic is left out (only with ``skip``)."""
    topic = b.map.topic
    try:
        msg = reader.deserialize(raw, msgtype)
    except Exception as exc:  # noqa: BLE001 - a message that does not parse as its type
        err = (f"topic {topic} ({msgtype}): message {len(b)} does not deserialise "
               f"({type(exc).__name__}); the bag is corrupt or the type definition differs")
        if not skip:
            raise MmdsRuntimeError(f"{err}; use --skip-unknown to leave the topic out") from None
        return err
    try:
        b.add(msg, t_recv)
    except MmdsError as exc:
        if not skip:  # the same class: bad data stays a runtime error (exit 1)
            raise type(exc)(f"{exc}" if "--skip-unknown" in str(exc) else
                            f"{exc}; use --skip-unknown to leave the topic out") from None
        return str(exc)
    return None


def _finish(paths: tuple[Path, ...], builders: dict[str, TopicBuilder], time_mode: str,
            skipped: tuple[dict, ...]) -> Scan:
    """Columns -> frozen topics: every event sensor's size known first, then the time base."""
    clocks = {t: (b.stamps.finish(), b.recv.finish()) for t, b in builders.items()}
    infos: dict[str, dict] = {}
    for b in builders.values():
        if isinstance(b, CameraInfoBuilder) and b.info:
            infos.setdefault(camera_name(b.map), b.info)
    for b in builders.values():
        if isinstance(b, EventBuilder):
            b.resolve_size(infos)
    base = choose_time_base([s for s, _ in clocks.values()], time_mode)
    topics: dict[str, TopicData] = {}
    for t, b in builders.items():
        stamps, recv = clocks[t]
        if base == "header" and np.any(stamps <= 0):
            raise MmdsError(f"topic {t}: --time header, but its messages carry no header stamp "
                            "(use --time receive or auto)")
        topics[t] = b.finish(stamps, recv, base)
    return Scan(paths, base, MappingProxyType(topics), skipped)
