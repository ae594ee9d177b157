"""``sensor_msgs/PointCloud2`` -> LiDAR points ``(N, 4) float32``: x, y, z (m, the message's frame), intensity.

Any field layout: ``x``, ``y``, ``z`` of FLOAT32 or FLOAT64 (count 1) at any offsets, an optional
``intensity`` of any numeric type (as the driver gives it, not rescaled; 0 where absent), other
fields ignored; little- or big-endian;
organised (``height`` > 1, rows of ``row_step`` bytes, padding skipped) or not. Points with a
non-finite coordinate (an organised cloud's "no return") are dropped; the count of points the
message declared is returned beside them.

The message is untrusted: every size is checked before anything is allocated from it (fields within
``point_step``, ``row_step`` holding a row, ``data`` holding every row, at most :data:`MAX_POINTS`
points and :data:`MAX_CLOUD_BYTES` bytes), and every problem is one line naming the topic.
"""

from __future__ import annotations

import numpy as np

from mmds.errors import MmdsRuntimeError

#: sensor_msgs/PointField datatypes -> NumPy kinds (1 INT8 ... 8 FLOAT64)
POINT_FIELD_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
MAX_POINTS = 1 << 24  # a message's points (16.7 M: a 128-channel sensor's revolution is ~0.3 M)
MAX_CLOUD_BYTES = 1 << 30  # bytes of one message's data
MAX_POINT_STEP = 4096  # bytes of one point


def _bad(topic: str, what: str) -> MmdsRuntimeError:
    return MmdsRuntimeError(f"topic {topic}: PointCloud2 {what}: the bag is corrupt or the topic is not a point "
                            "cloud mmds reads (leave it out of the map)")


def _fields(topic: str, msg, point_step: int) -> dict[str, tuple[int, str]]:
    """name -> (offset, numpy kind) of every field, each checked to lie within ``point_step``."""
    out: dict[str, tuple[int, str]] = {}
    for f in list(msg.fields)[:1024]:
        name, off, dt, count = str(f.name), int(f.offset), int(f.datatype), int(f.count)
        if dt not in POINT_FIELD_TYPES:
            raise _bad(topic, f"field {name[:40]!r} has datatype {dt}, not a PointField type (1-8)")
        size = np.dtype(POINT_FIELD_TYPES[dt]).itemsize
        if off < 0 or count < 0 or off + size * max(count, 1) > point_step:
            raise _bad(topic, f"field {name[:40]!r} (offset {off}, {max(count, 1)} x {size} bytes) does not fit "
                              f"a point of {point_step} bytes (point_step)")
        if name in out:
            raise _bad(topic, f"has two fields named {name[:40]!r}")
        if name in ("x", "y", "z", "intensity") and count != 1:
            raise _bad(topic, f"field {name!r} has count {count}: mmds reads one value a point")
        out[name] = (off, POINT_FIELD_TYPES[dt])
    missing = [k for k in ("x", "y", "z") if k not in out]
    if missing:
        raise _bad(topic, f"has no field {missing[0]!r} (fields: {', '.join(list(out)[:12]) or 'none'})")
    for k in ("x", "y", "z"):
        if out[k][1] not in ("f4", "f8"):
            raise _bad(topic, f"field {k!r} is {out[k][1]}: coordinates must be FLOAT32 or FLOAT64")
    return out


def pointcloud2(topic: str, msg) -> tuple[np.ndarray, int]:
    """A PointCloud2 message -> (points ``(N, 4) float32`` with finite coordinates, points declared)."""
    h, w, step, row_step = int(msg.height), int(msg.width), int(msg.point_step), int(msg.row_step)
    if h < 0 or w < 0 or h * w > MAX_POINTS:
        raise _bad(topic, f"declares {h} x {w} points (height x width): at most {MAX_POINTS} a message")
    if not 1 <= step <= MAX_POINT_STEP:
        raise _bad(topic, f"point_step {step}: 1 to {MAX_POINT_STEP} bytes")
    if row_step < w * step:
        raise _bad(topic, f"row_step {row_step} is shorter than width x point_step = {w * step}")
    data = msg.data
    n_bytes = len(data)
    if n_bytes > MAX_CLOUD_BYTES:
        raise _bad(topic, f"data holds {n_bytes} bytes: at most {MAX_CLOUD_BYTES} a message")
    if h * row_step > n_bytes:
        raise _bad(topic, f"data holds {n_bytes} bytes, height x row_step needs {h * row_step}")
    fields = _fields(topic, msg, step)
    if h * w == 0:
        return np.zeros((0, 4), np.float32), 0
    order = ">" if bool(msg.is_bigendian) else "<"
    names = ["x", "y", "z"] + (["intensity"] if "intensity" in fields else [])
    dtype = np.dtype({"names": names, "formats": [order + fields[k][1] for k in names],
                      "offsets": [fields[k][0] for k in names], "itemsize": step})
    buf = np.frombuffer(memoryview(data).cast("B")[: h * row_step], np.uint8).reshape(h, row_step)
    rows = np.ascontiguousarray(buf[:, : w * step]).reshape(-1)  # padding at the end of each row skipped
    pts = rows.view(dtype)
    out = np.zeros((len(pts), 4), np.float32)
    for i, k in enumerate(names):
        out[:, i] = pts[k]
    keep = np.isfinite(out[:, :3]).all(axis=1)
    return out[keep], h * w
