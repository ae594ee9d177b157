"""Event-camera messages -> events ``(x, y, t_ns, p)`` (:data:`mmds.sensors.events.EVENT_DTYPE`).

- ``event_camera_msgs/EventPacket`` with ``encoding: evt3`` (Prophesee EVT 3.0): decoded by the
  ``evt3`` package's stateful decoder, packets fed in order (EVT 3.0 carries time-high and row
  state across packets); sensor microseconds are mapped to bag time by the first packet:
  ``t_ns = stamp_0 + 1000 (t_us - t_us_0)``.
- ``encoding: libcaer`` (iniVation): 8-byte little-endian records ``(data, timestamp)``, ``data``
  bit 0 valid, bit 1 polarity, bits 2–16 y, bits 17–31 x; ``timestamp`` µs, 31 bits, rolling over;
  the packet's ``time_base`` (ns) absorbs the rollovers: ``t_ns = time_base + 1000 timestamp``.
- ``dvs_msgs/EventArray`` and ``prophesee_event_msgs/EventArray``: one message per event with a
  ``builtin_interfaces/Time`` stamp (polarity bool, or int16 with 0 / -1 for OFF).
"""

from __future__ import annotations

import numpy as np

from mmds.errors import MmdsError
from mmds.sensors.events import EVENT_DTYPE

ENCODINGS = ("evt3", "libcaer")


def _stamp_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


class PacketDecoder:
    """Stateful decoder of one topic's ``EventPacket`` stream (feed packets in bag order)."""

    def __init__(self, topic: str):
        self.topic = topic
        self._evt3 = None
        self._offset_ns: int | None = None
        self.encoding: str | None = None
        self.size: tuple[int, int] | None = None  # (height, width)

    def decode(self, msg) -> np.ndarray:
        enc = str(msg.encoding).lower()
        if self.encoding is None:
            if enc not in ENCODINGS:
                raise MmdsError(f"topic {self.topic}: event encoding {msg.encoding!r} is not supported "
                                f"(supported: {', '.join(ENCODINGS)}); use --skip-unknown to leave the topic out")
            self.encoding, self.size = enc, (int(msg.height), int(msg.width))
        elif enc != self.encoding:
            raise MmdsError(f"topic {self.topic}: encoding changed from {self.encoding} to {enc} mid-stream")
        data = bytes(msg.events)
        return self._evt3_decode(msg, data) if enc == "evt3" else self._libcaer_decode(msg, data)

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

    def _libcaer_decode(self, msg, data: bytes) -> np.ndarray:
        if len(data) % 8:
            raise MmdsError(f"topic {self.topic}: libcaer packet of {len(data)} bytes is not a whole number of "
                            "8-byte events (truncated or corrupt)")
        rec = np.frombuffer(data, dtype="<u4").reshape(-1, 2)
        valid = (rec[:, 0] & 1).astype(bool)
        d, ts = rec[valid, 0], rec[valid, 1].astype(np.int64)
        out = np.empty(len(d), EVENT_DTYPE)
        out["x"] = (d >> 17) & 0x7FFF
        out["y"] = (d >> 2) & 0x7FFF
        out["p"] = np.where((d >> 1) & 1, 1, -1)
        out["t_ns"] = int(msg.time_base) + 1000 * ts
        return out


def event_array(msg) -> np.ndarray:
    """``dvs_msgs/EventArray`` or ``prophesee_event_msgs/EventArray`` -> events."""
    evs = msg.events
    out = np.empty(len(evs), EVENT_DTYPE)
    for i, e in enumerate(evs):  # these messages hold one Python object per event
        out[i] = (e.x, e.y, _stamp_ns(e.ts), 1 if int(e.polarity) > 0 else -1)
    return out
