"""Event-camera messages -> events ``(x, y, t_ns, p)`` (:data:`mmds.sensors.events.EVENT_DTYPE`).

- ``event_camera_msgs/EventPacket`` with ``encoding: evt3`` (Prophesee EVT 3.0): decoded by the
  ``evt3`` package's stateful decoder, packets fed in order (EVT 3.0 carries time-high and row
  state across packets); sensor microseconds are mapped to bag time by the first packet:
  ``t_ns = stamp_0 + 1000 (t_us - t_us_0)``.
- ``encoding: libcaer`` (iniVation): 8-byte little-endian records ``(data, timestamp)``, ``data``
  bit 0 valid, bit 1 polarity, bits 2–16 y, bits 17–31 x; ``timestamp`` µs, 31 bits, rolling over;
  the packet's ``time_base`` (ns) absorbs the rollovers: ``t_ns = time_base + 1000 timestamp``.
- ``event_array_msgs/EventArray`` (the predecessor of EventPacket, the same fields in the same
  order) with ``evt3`` as above or ``mono``: 64-bit words, bit 63 polarity, bits 48–62 y, 32–47 x,
  0–31 ``dt`` ns after the packet's ``time_base`` (sensor time); mapped to bag time by the first
  packet: ``t_ns = stamp_0 + (time_base + dt - time_base_0)``. ``trigger`` packets hold external
  trigger pulses, not pixels, and are refused like any unsupported encoding.
- ``dvs_msgs/EventArray`` and ``prophesee_event_msgs/EventArray``: one message per event with a
  ``builtin_interfaces/Time`` stamp (polarity bool, or int16 with 0 / -1 for OFF).

Every event must lie on the sensor: :func:`inside_sensor` drops (and counts) those with
``x >= width`` or ``y >= height``, so that no event reaches the sidecar or another pixel's voxel.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from mmds.datasets.untrusted import MAX_SIDE
from mmds.errors import MmdsError, MmdsRuntimeError
from mmds.sensors.events import EVENT_DTYPE

ENCODINGS = ("evt3", "libcaer")  # event_camera_msgs/EventPacket
#: packet message type -> the encodings mmds decodes for it
PACKET_ENCODINGS = {"event_camera_msgs/msg/EventPacket": ENCODINGS,
                    "event_array_msgs/msg/EventArray": ("evt3", "mono")}
MAX_SENSOR_SIDE = MAX_SIDE  # px: larger than any event sensor made; a bigger width / height is corrupt
_T_LIMIT = 2**62  # ns (~146 years): packet time bases beyond it cannot be event times
SIDECAR_ROWS = 1 << 18  # events per parquet row group written by :func:`write_sidecar`


def _stamp_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def sensor_size(topic: str, height: int, width: int) -> tuple[int, int] | None:
    """(height, width) from an event message's fields; None when it gives none (0 x 0). Raises on
    a size no sensor has (it would become the voxel grid's allocation)."""
    if height == 0 and width == 0:
        return None
    if not (0 < height <= MAX_SENSOR_SIDE and 0 < width <= MAX_SENSOR_SIDE):
        raise MmdsRuntimeError(f"topic {topic}: the event messages give a {width}x{height} sensor (width x "
                               f"height), outside 1..{MAX_SENSOR_SIDE} px a side: the messages are corrupt; leave "
                               "the topic out (--skip-unknown or a --map without it)")
    return height, width


def inside_sensor(ev: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, int]:
    """(the events with ``x < width`` and ``y < height``, how many were outside) for ``size`` =
    (height, width) in pixels."""
    keep = (ev["x"] < size[1]) & (ev["y"] < size[0])
    n_out = int(len(ev) - np.count_nonzero(keep))
    return (ev if n_out == 0 else ev[keep]), n_out


def _time_base(topic: str, value: int) -> int:
    if not -_T_LIMIT < value < _T_LIMIT:
        raise MmdsRuntimeError(f"topic {topic}: an event packet's time base is {value} ns, not a time (corrupt "
                               "packet); leave the topic out (--skip-unknown)")
    return value


class PacketDecoder:
    """Stateful decoder of one topic's ``EventPacket`` / ``event_array_msgs/EventArray`` stream
    (feed packets in bag order)."""

    def __init__(self, topic: str, encodings: tuple[str, ...] = ENCODINGS):
        self.topic, self.encodings = topic, encodings
        self._evt3 = None
        self._offset_ns: int | None = None
        self.encoding: str | None = None
        self.size: tuple[int, int] | None = None  # (height, width); None: the messages give none

    def decode(self, msg) -> np.ndarray:
        enc = str(msg.encoding).lower()
        if self.encoding is None:
            if enc not in self.encodings:
                raise MmdsError(f"topic {self.topic}: event encoding {msg.encoding!r} is not supported "
                                f"(supported: {', '.join(self.encodings)}); use --skip-unknown to leave the topic out")
            self.encoding, self.size = enc, sensor_size(self.topic, int(msg.height), int(msg.width))
        elif enc != self.encoding:
            raise MmdsRuntimeError(f"topic {self.topic}: encoding changed from {self.encoding} to {enc} mid-stream")
        data = bytes(msg.events)
        if enc == "evt3":
            return self._evt3_decode(msg, data)
        return self._libcaer_decode(msg, data) if enc == "libcaer" else self._mono_decode(msg, data)

    def _evt3_decode(self, msg, data: bytes) -> np.ndarray:
        import evt3

        if self._evt3 is None:
            self._evt3 = evt3.Decoder(int(msg.width), int(msg.height))
        ev = self._evt3.feed(data)
        if ev is None or len(ev.x) == 0:
            return np.zeros(0, EVENT_DTYPE)
        t_us = np.asarray(ev.t, np.int64)
        if self._offset_ns is None:
            self._offset_ns = _stamp_ns(msg.header.stamp) - 1000 * int(t_us[0])
        out = np.empty(len(t_us), EVENT_DTYPE)
        out["x"], out["y"] = ev.x, ev.y
        out["t_ns"] = self._offset_ns + 1000 * t_us
        out["p"] = np.where(np.asarray(ev.p) > 0, 1, -1)
        return out

    def _words(self, msg, data: bytes, word: int, kind: str) -> np.ndarray:
        """The packet as unsigned ``word``-byte integers in its byte order (8-byte events)."""
        if len(data) % 8:
            raise MmdsRuntimeError(f"topic {self.topic}: {kind} packet of {len(data)} bytes is not a whole number of "
                            "8-byte events (truncated or corrupt)")
        order = ">" if bool(getattr(msg, "is_bigendian", False)) else "<"
        return np.frombuffer(data, dtype=f"{order}u{word}")

    def _libcaer_decode(self, msg, data: bytes) -> np.ndarray:
        rec = self._words(msg, data, 4, "libcaer").reshape(-1, 2)
        valid = (rec[:, 0] & 1).astype(bool)
        d, ts = rec[valid, 0], rec[valid, 1].astype(np.int64)
        out = np.empty(len(d), EVENT_DTYPE)
        out["x"] = (d >> 17) & 0x7FFF
        out["y"] = (d >> 2) & 0x7FFF
        out["p"] = np.where((d >> 1) & 1, 1, -1)
        out["t_ns"] = _time_base(self.topic, int(msg.time_base)) + 1000 * ts
        return out

    def _mono_decode(self, msg, data: bytes) -> np.ndarray:
        w = self._words(msg, data, 8, "mono")
        base = int(msg.time_base)
        if self._offset_ns is None:
            self._offset_ns = _stamp_ns(msg.header.stamp) - base
        out = np.empty(len(w), EVENT_DTYPE)
        out["x"] = (w >> 32) & 0xFFFF
        out["y"] = (w >> 48) & 0x7FFF
        out["p"] = np.where(w >> 63, 1, -1)
        out["t_ns"] = _time_base(self.topic, self._offset_ns + base) + (w & 0xFFFFFFFF).astype(np.int64)
        return out


def event_array(msg) -> np.ndarray:
    """``dvs_msgs/EventArray`` or ``prophesee_event_msgs/EventArray`` -> events."""
    evs = msg.events
    out = np.empty(len(evs), EVENT_DTYPE)
    for i, e in enumerate(evs):  # these messages hold one Python object per event
        out[i] = (e.x, e.y, _stamp_ns(e.ts), 1 if int(e.polarity) > 0 else -1)
    return out


def write_sidecar(path: Path, events: np.ndarray, frame_t: np.ndarray, rows: int = SIDECAR_ROWS) -> int:
    """Write one episode's raw events (sorted by ``t_ns``, all inside ``(t_0 - 1/fps, t_{K-1}]``)
    to the sidecar at ``path``, ``rows`` events per row group: frame ``k`` takes ``(t_{k-1}, t_k]``
    (:mod:`mmds.datasets.sidecar`'s columns and convention). Memory: one row group, not the
    episode. Atomic rename; returns the number of events."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from mmds.datasets.sidecar import SCHEMA

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with pq.ParquetWriter(tmp, SCHEMA, compression="zstd") as out:
        for at in range(0, len(events), rows):
            ev = events[at: at + rows]
            fi = np.searchsorted(frame_t, ev["t_ns"], side="left").astype(np.int32)
            out.write_table(pa.table({"frame_index": fi, "x": ev["x"], "y": ev["y"], "t_ns": ev["t_ns"],
                                      "p": ev["p"]}, schema=SCHEMA))
    os.replace(tmp, path)
    return int(len(events))
