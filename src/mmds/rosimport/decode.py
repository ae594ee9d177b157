"""ROS messages -> NumPy values for one dataset frame, by message type.

Images: ``sensor_msgs/Image`` (rgb8, bgr8, rgba8, bgra8, mono8 -> RGB ``(H, W, 3) uint8``; mono16 ->
``(H, W) uint16``; 16UC1 in millimetres and 32FC1 in metres -> depth ``(H, W) float32`` metres, 0 =
invalid), ``sensor_msgs/CompressedImage`` (jpeg / png through Pillow, and ``compressedDepth``: the
12-byte header then a 16-bit PNG, 16UC1 mm or 32FC1 inverse-quantised), ``sensor_msgs/CameraInfo``
(intrinsics for the spec). Low-dimensional: JointState, Imu, Twist / TwistStamped, Odometry,
std_msgs Float32 / Float64 (MultiArray), tf.
Every problem raises one line naming the topic.
"""

from __future__ import annotations

import io
import warnings

import numpy as np
from PIL import Image

from mmds.datasets.untrusted import MAX_SIDE
from mmds.errors import MmdsError, MmdsRuntimeError

MAX_PIXELS = 2**25
"""Pixels a compressed image may declare (~33.5 M: 8K UHD, 7680 x 4320, fits), besides :data:`MAX_SIDE`
a side: checked on the PNG / JPEG header, before Pillow allocates and decodes the image."""
IMAGE_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8", "mono16", "16uc1", "32fc1", "16sc1")
DEPTH_PNG_MODES = ("I;16", "I;16B", "I;16L", "I")  # Pillow's modes of a 16-bit grey PNG


def encoding(msgtype: str, msg) -> str:
    """An image message's encoding (Image) or format (CompressedImage), lower case."""
    return str(msg.format if msgtype.endswith("CompressedImage") else msg.encoding).lower()


def stamp_ns(msg, fallback: int) -> int:
    """The header stamp in ns, or the bag's receive time where the message has none (or zero)."""
    h = getattr(msg, "header", None)
    if h is None:
        return fallback
    t = int(h.stamp.sec) * 1_000_000_000 + int(h.stamp.nanosec)
    return t if t > 0 else fallback


def image(topic: str, msg) -> tuple[str, np.ndarray]:
    """``sensor_msgs/Image`` -> (``rgb`` | ``depth`` | ``segmentation``, array): RGB ``(H, W, 3) uint8``
    (mono16 scaled to 8 bits), depth ``(H, W) float32`` metres, segmentation ``(H, W) int16`` (16SC1)."""
    enc = str(msg.encoding).lower()
    if enc not in IMAGE_ENCODINGS:
        raise MmdsError(f"topic {topic}: image encoding {msg.encoding!r} is not supported "
                        f"({', '.join(IMAGE_ENCODINGS)}); use --skip-unknown to leave it out")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h < 1 or w < 1:
        raise MmdsRuntimeError(f"topic {topic}: a {enc} image of width {w} and height {h} (fields width, height): "
                               "an image needs at least one pixel; the bag is corrupt or the topic carries no image")
    if h > MAX_SIDE or w > MAX_SIDE:
        raise MmdsRuntimeError(f"topic {topic}: a {enc} image of width {w} and height {h} (fields width, height): "
                               f"above the {MAX_SIDE} px a side mmds imports (MAX_SIDE); the bag is corrupt, or "
                               "leave the topic out")
    ch, dtype = {"rgb8": (3, "u1"), "bgr8": (3, "u1"), "rgba8": (4, "u1"), "bgra8": (4, "u1"), "mono8": (1, "u1"),
                 "mono16": (1, "u2"), "16uc1": (1, "u2"), "32fc1": (1, "f4"), "16sc1": (1, "i2")}[enc]
    item = np.dtype(dtype).itemsize
    data = np.frombuffer(bytes(msg.data), np.uint8)
    if step < w * ch * item or data.size < h * step:
        raise MmdsRuntimeError(f"topic {topic}: a {w}x{h} {enc} image needs {h * max(step, w * ch * item)} bytes, the "
                        f"message has {data.size} (truncated or inconsistent step)")
    rows = data[: h * step].reshape(h, step)[:, : w * ch * item]
    order = ">" if msg.is_bigendian else "<"
    arr = np.ascontiguousarray(rows).view(np.dtype(dtype).newbyteorder(order) if item > 1 else dtype).reshape(h, w, ch)
    if enc in ("rgb8", "rgba8"):
        return "rgb", np.ascontiguousarray(arr[..., :3])
    if enc in ("bgr8", "bgra8"):
        return "rgb", np.ascontiguousarray(arr[..., 2::-1])
    if enc == "mono8":
        return "rgb", np.repeat(arr, 3, axis=2)
    if enc == "mono16":  # 16-bit grey (infrared, ...): the top 8 bits as RGB
        return "rgb", np.repeat((arr.astype(np.uint16) >> 8).astype(np.uint8), 3, axis=2)
    if enc == "16sc1":
        return "segmentation", arr[..., 0].astype(np.int16)
    return "depth", _depth_metres(arr[..., 0], enc)


def image_message(topic: str, msgtype: str, msg) -> tuple[str, np.ndarray]:
    """:func:`compressed_image` or :func:`image` by ``msgtype``: (kind, array) of any image message."""
    if msgtype.endswith("CompressedImage"):
        return compressed_image(topic, msg)
    return image(topic, msg)


def _depth_metres(d: np.ndarray, enc: str) -> np.ndarray:
    if enc == "16uc1":
        return d.astype(np.float32) / 1000.0  # millimetres; 0 stays 0 (invalid)
    out = d.astype(np.float32)
    return np.where(np.isfinite(out) & (out > 0), out, 0.0).astype(np.float32)


def compressed_image(topic: str, msg) -> tuple[str, np.ndarray]:
    """``sensor_msgs/CompressedImage`` -> (``rgb`` | ``depth``, array)."""
    fmt = str(msg.format).lower()
    data = bytes(msg.data)
    try:
        if "compresseddepth" in fmt:
            try:
                return "depth", _compressed_depth(fmt, data)
            except MmdsRuntimeError as exc:
                raise MmdsRuntimeError(f"topic {topic}: {exc}") from None
        if not any(k in fmt for k in ("jpeg", "jpg", "png")):
            raise MmdsError(f"topic {topic}: compressed format {msg.format!r} is not supported (jpeg, png, "
                            "compressedDepth); use --skip-unknown to leave it out")
        img = _open(data)
        try:
            _check_size(img)
        except MmdsRuntimeError as exc:
            raise MmdsRuntimeError(f"topic {topic}: {exc}") from None
        img.load()
        return "rgb", np.asarray(img.convert("RGB"))
    except MmdsError:
        raise
    except Exception as exc:  # noqa: BLE001 - Pillow raises many kinds for a corrupt image
        raise MmdsRuntimeError(f"topic {topic}: cannot decode the {msg.format!r} image ({len(data)} bytes: "
                        f"{type(exc).__name__})") from None


def _open(data: bytes) -> Image.Image:
    """``Image.open`` (the header only), without Pillow's bomb warning: :func:`_check_size` decides."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", Image.DecompressionBombWarning)
        return Image.open(io.BytesIO(data))


def _check_size(img: Image.Image) -> None:
    """Refuse an image whose header declares more than :data:`MAX_SIDE` a side or :data:`MAX_PIXELS`
    (before ``load()``: a few hundred KB of PNG / JPEG can declare gigabytes of pixels)."""
    w, h = img.size
    if w > MAX_SIDE or h > MAX_SIDE or w * h > MAX_PIXELS:
        raise MmdsRuntimeError(f"a {img.format} image whose header declares {w}x{h} pixels (field data), above the "
                               f"{MAX_SIDE} px a side / {MAX_PIXELS:,} pixels mmds decodes (MAX_SIDE, MAX_PIXELS); "
                               "the bag is corrupt or hostile, or leave the topic out")


def _compressed_depth(fmt: str, data: bytes) -> np.ndarray:
    """image_transport's compressedDepth: int32 format, float32 depthQuantA, depthQuantB, then PNG."""
    quant_a, quant_b = np.frombuffer(data[4:12], "<f4")
    img = _open(data[12:])
    _check_size(img)
    if img.mode not in DEPTH_PNG_MODES:  # image_transport writes one 16-bit grey channel
        raise MmdsRuntimeError(f"a compressedDepth image holds a {img.mode} {img.format} image (field data), not the "
                               "16-bit single-channel PNG of image_transport's compressedDepth; map the topic as a "
                               "colour image, or leave it out")
    raw = np.asarray(img, dtype=np.float64)
    if "32fc1" in fmt:  # inverse-depth quantisation: d = A / (v - B), 0 invalid
        with np.errstate(divide="ignore", invalid="ignore"):
            out = np.where(raw > 0, quant_a / (raw - quant_b), 0.0)
        return np.where(np.isfinite(out) & (out > 0), out, 0.0).astype(np.float32)
    return (raw / 1000.0).astype(np.float32)


def camera_info(msg) -> dict:
    """``sensor_msgs/CameraInfo`` -> intrinsics (the spec's camera entry)."""
    return {"width": int(msg.width), "height": int(msg.height), "K": np.asarray(msg.k, float).reshape(3, 3).tolist(),
            "D": [float(x) for x in msg.d], "distortion_model": str(msg.distortion_model),
            "R": np.asarray(msg.r, float).reshape(3, 3).tolist(), "P": np.asarray(msg.p, float).reshape(3, 4).tolist(),
            "frame_id": str(msg.header.frame_id)}


def _xyz(v) -> list[float]:
    return [float(v.x), float(v.y), float(v.z)]


def _xyzw(q) -> list[float]:
    return [float(q.x), float(q.y), float(q.z), float(q.w)]


def lowdim(msgtype: str, msg) -> tuple[np.ndarray, list[str]]:
    """(values float64, names) of a low-dimensional message."""
    short = msgtype.rsplit("/", 1)[-1]
    if short == "JointState":
        names = list(msg.name) or [f"joint{i}" for i in range(len(msg.position))]
        vals = [*msg.position, *msg.velocity, *msg.effort]
        labels = [f"{n}.position" for n in names[: len(msg.position)]] + \
            [f"{n}.velocity" for n in names[: len(msg.velocity)]] + [f"{n}.effort" for n in names[: len(msg.effort)]]
        return np.asarray(vals, np.float64), labels
    if short == "Imu":
        vals = _xyzw(msg.orientation) + _xyz(msg.angular_velocity) + _xyz(msg.linear_acceleration)
        return np.asarray(vals), ["qx", "qy", "qz", "qw", "wx", "wy", "wz", "ax", "ay", "az"]
    if short in ("Twist", "TwistStamped"):
        t = msg.twist if short == "TwistStamped" else msg
        return np.asarray(_xyz(t.linear) + _xyz(t.angular)), ["vx", "vy", "vz", "wx", "wy", "wz"]
    if short == "Odometry":
        p, tw = msg.pose.pose, msg.twist.twist
        vals = _xyz(p.position) + _xyzw(p.orientation) + _xyz(tw.linear) + _xyz(tw.angular)
        return np.asarray(vals), ["x", "y", "z", "qx", "qy", "qz", "qw", "vx", "vy", "vz", "wx", "wy", "wz"]
    if short in ("Float32MultiArray", "Float64MultiArray"):
        vals = np.asarray(msg.data, np.float64).reshape(-1)
        label = msg.layout.dim[0].label if len(msg.layout.dim) else "value"
        return vals, [f"{label}[{i}]" for i in range(len(vals))]
    if short in ("Float32", "Float64"):
        return np.asarray([float(msg.data)]), ["value"]
    raise MmdsError(f"{msgtype} is not a low-dimensional type mmds imports")


def transforms(msg) -> dict[str, list[float]]:
    """``tf2_msgs/TFMessage`` -> {"parent->child": [x, y, z, qx, qy, qz, qw]}."""
    return {f"{t.header.frame_id}->{t.child_frame_id}": _xyz(t.transform.translation) + _xyzw(t.transform.rotation)
            for t in msg.transforms}


def resize(kind: str, arr: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """An image at ``hw = (height, width)``: RGB with Pillow's antialiased bilinear filter; depth and
    segmentation by nearest pixel (no blending of invalid zeros or labels)."""
    h, w = hw
    if arr.shape[:2] == (h, w):
        return arr
    if kind == "rgb":
        return np.asarray(Image.fromarray(arr).resize((w, h), Image.Resampling.BILINEAR))
    rows = ((np.arange(h) + 0.5) * arr.shape[0] / h).astype(np.int64)
    cols = ((np.arange(w) + 0.5) * arr.shape[1] / w).astype(np.int64)
    return np.ascontiguousarray(arr[rows][:, cols])


def scale_camera_info(info: dict, hw: tuple[int, int]) -> dict:
    """Camera info for the image resized to ``hw``: K and P rows scaled about pixel centres."""
    sy, sx = hw[0] / info["height"], hw[1] / info["width"]
    out = dict(info, height=hw[0], width=hw[1], original={k: info[k] for k in ("height", "width", "K", "P")})
    for key in ("K", "P"):
        m = np.asarray(info[key], float).copy()
        m[0, :3] *= sx
        m[1, :3] *= sy
        m[0, 2] += (sx - 1) / 2  # (c + 0.5) * s - 0.5
        m[1, 2] += (sy - 1) / 2
        out[key] = m.tolist()
    return out
