"""`mmds import` on malformed fields (issue 22): each hostile bag or map is written here (rosbags'
writers, no mocks) and refused in one ``error:`` line naming the file and the field, exit 1 (a map:
exit 2, as every map refusal), with no "unexpected" and nothing left in the output folder; and the
streamed video statistics equal the whole-episode computation, in memory that does not grow with
the episode."""

import io
import math
import struct
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from mmds.datasets import episode_writer
from mmds.datasets.episode_writer import VideoStats
from mmds.errors import MmdsError, MmdsRuntimeError
from mmds.rosimport import describe
from mmds.rosimport.config import ImportConfig
from mmds.rosimport.importer import import_bags
from mmds.rosimport.msgtypes import base_typestore

H, W = 24, 32  # px: the written images (above the video encoder's minimum)
T0 = 1_700_000_000 * 10**9  # ns: the first stamp
DT = 100_000_000  # ns between messages (10 Hz)
TS = base_typestore()
T = TS.types
IMG = "/cam/color/image_raw"


def _header(t_ns: int):
    s, ns = divmod(int(t_ns), 10**9)
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=s, nanosec=ns), frame_id="cam")


def _image(t: int, enc: str = "rgb8", h: int = H, w: int = W, value: int = 7):
    ch, dtype = {"rgb8": (3, np.uint8), "16UC1": (1, np.uint16), "16SC1": (1, np.int16)}[enc]
    data = np.full((h, w, ch), value, dtype).view(np.uint8).reshape(-1)
    return T["sensor_msgs/msg/Image"](header=_header(t), height=h, width=w, encoding=enc, is_bigendian=0,
                                      step=w * ch * np.dtype(dtype).itemsize, data=data)


def _images(n: int = 6, topic: str = IMG, **kw) -> list:
    return [(topic, "sensor_msgs/msg/Image", T0 + k * DT, _image(T0 + k * DT, **kw)) for k in range(n)]


def _write(path: Path, messages) -> Path:
    """A ROS 2 MCAP bag of ``(topic, msgtype, receive ns, message)``."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {}
        for topic, msgtype, t, msg in sorted(messages, key=lambda m: m[2]):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=TS)
            w.write(conns[topic], int(t), TS.serialize_cdr(msg, msgtype))
    return path


def _cli(capsys, monkeypatch, *args) -> tuple[int, str]:
    """``mmds ARGS`` in this process: (exit status, stderr)."""
    from mmds.cli import main

    monkeypatch.setattr(sys, "argv", ["mmds", *map(str, args)])
    monkeypatch.setenv("COLUMNS", "400")
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main()
    return e.value.code, capsys.readouterr().err


def _refused(capsys, monkeypatch, tmp_path, bag: Path, *extra, code: int = 1, says=()) -> str:
    """Import ``bag``: exit ``code``, exactly one ``error:`` line holding ``says``, no output folder."""
    out = tmp_path / "ds"
    status, err = _cli(capsys, monkeypatch, "import", bag, "--fps", 10, "--out", out, *extra)
    lines = [x for x in err.splitlines() if x.startswith("error:")]  # (the other lines: the progress bar)
    assert status == code, err
    assert len(lines) == 1 and "unexpected" not in err and "Traceback" not in err, err
    for s in says:
        assert s in lines[0], (s, lines[0])
    assert not out.exists()  # nothing half-written
    return lines[0]


# ---- malformed fields of a bag: exit 1, the file, the topic and the field -------------------------
def test_an_image_of_width_zero_is_refused_naming_the_field(tmp_path, capsys, monkeypatch):
    bag = _write(tmp_path / "bag", _images(w=0))
    _refused(capsys, monkeypatch, tmp_path, bag, says=(str(bag), IMG, "width 0", "width, height"))


def test_an_encoding_change_mid_stream_is_refused_naming_the_topic_and_the_image(tmp_path, capsys, monkeypatch):
    """16UC1 depth (mm) then 16SC1 (labels): the same shape, other pixels; a shape check passes it."""
    topic = "/cam/depth/image_raw"
    msgs = _images(3, topic, enc="16UC1") + [(topic, "sensor_msgs/msg/Image", T0 + k * DT,
                                              _image(T0 + k * DT, "16SC1")) for k in range(3, 6)]
    bag = _write(tmp_path / "bag", msgs)
    line = _refused(capsys, monkeypatch, tmp_path, bag, says=(str(bag), topic, "image 3", "'16sc1'", "'16uc1'",
                                                              "field encoding"))
    assert f"{(T0 + 3 * DT) / 1e9:.9f} s (header stamp)" in line


def test_compressed_depth_holding_an_rgb_png_is_refused(tmp_path, capsys, monkeypatch):
    buf = io.BytesIO()
    Image.fromarray(np.zeros((H, W, 3), np.uint8)).save(buf, "PNG")
    data = np.frombuffer(bytes(12) + buf.getvalue(), np.uint8)
    topic = "/cam/depth/compressed"
    msgs = [(topic, "sensor_msgs/msg/CompressedImage", T0 + k * DT, T["sensor_msgs/msg/CompressedImage"](
        header=_header(T0 + k * DT), format="16UC1; compressedDepth", data=data)) for k in range(4)]
    bag = _write(tmp_path / "bag", msgs)
    _refused(capsys, monkeypatch, tmp_path, bag, says=(str(bag), topic, "RGB PNG", "field data"))


def test_an_empty_float64_multiarray_is_refused(tmp_path, capsys, monkeypatch):
    arr = T["std_msgs/msg/Float64MultiArray"](layout=T["std_msgs/msg/MultiArrayLayout"](dim=[], data_offset=0),
                                              data=np.zeros(0, np.float64))
    msgs = _images() + [("/state", "std_msgs/msg/Float64MultiArray", T0 + k * DT + 1, arr) for k in range(6)]
    bag = _write(tmp_path / "bag", msgs)
    _refused(capsys, monkeypatch, tmp_path, bag, "--time", "receive",
             says=(str(bag), "/state", "message 0", "no values", "field data"))


def test_camera_info_of_zero_by_zero_pixels_is_refused_with_size(tmp_path, capsys, monkeypatch):
    info = T["sensor_msgs/msg/CameraInfo"](
        header=_header(T0), height=0, width=0, distortion_model="plumb_bob", d=np.zeros(5), k=np.eye(3).ravel(),
        r=np.eye(3).ravel(), p=np.eye(3, 4).ravel(), binning_x=0, binning_y=0,
        roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))
    bag = _write(tmp_path / "bag", _images() + [("/cam/color/camera_info", "sensor_msgs/msg/CameraInfo", T0, info)])
    _refused(capsys, monkeypatch, tmp_path, bag, "--size", "64x48",
             says=(str(bag), "/cam/color/camera_info", "0x0 pixels", "fields width, height", "--size"))


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_joint_states_are_refused_with_the_topic_and_time(tmp_path, capsys, monkeypatch, bad):
    """Chosen: refused (validate rejects non-finite state), not imported masked."""
    def joints(k: int):
        pos = np.array([0.1 * k, bad if k == 4 else 0.2], np.float64)
        return T["sensor_msgs/msg/JointState"](header=_header(T0 + k * DT + 5), name=["a", "b"], position=pos,
                                               velocity=np.zeros(0), effort=np.zeros(0))
    msgs = _images() + [("/joint_states", "sensor_msgs/msg/JointState", T0 + k * DT + 5, joints(k)) for k in range(6)]
    bag = _write(tmp_path / "bag", msgs)
    line = _refused(capsys, monkeypatch, tmp_path, bag, says=(str(bag), "/joint_states", "message 4", "non-finite",
                                                              f"b.position={bad}"))
    assert f"{(T0 + 4 * DT + 5) / 1e9:.9f} s (header stamp)" in line


# ---- options and the map: usage errors, exit 2 ----------------------------------------------------
@pytest.mark.parametrize("value", ["0", "-1", "nan", "inf"])
def test_depth_max_must_be_positive_and_finite(tmp_path, capsys, monkeypatch, value):
    bag = _write(tmp_path / "bag", _images(2))
    _refused(capsys, monkeypatch, tmp_path, bag, "--depth-max", value, code=2, says=("--depth-max",))
    with pytest.raises(MmdsError, match="--depth-max"):  # also when built in Python, past the CLI's parsing
        ImportConfig(bags=(str(bag),), out="o", depth_max=float(value)).check()


@pytest.mark.parametrize("value", [0.0, -2.0, math.nan, math.inf, "10", True])
def test_an_mmds_mcap_depth_range_that_is_not_positive_and_finite_is_refused(value):
    own = {"spec": {"streams": [{"name": "d", "modality": "depth", "normaliser": {"max": value}}]}}
    with pytest.raises(MmdsRuntimeError, match=r"^x\.mcap: .*normaliser max .*give --depth-max$"):
        describe.depth_max(ImportConfig(bags=("x.mcap",), out="o"), own)


@pytest.mark.parametrize("episodes, stream, says", [
    ("[gap]", "images.cam", "episodes is a list"),
    ("{split: gap, gap_s: soon}", "images.cam", "episodes.gap_s 'soon' is not a positive finite"),
    ("{gap_s: -1}", "images.cam", "episodes.gap_s -1"),
    ("{split: [gap]}", "images.cam", "episodes.split ['gap']"),
    ("{split: bag}", "5", f"topic {IMG}: stream 5 (a int) is not a stream name"),
    ("{split: bag}", "[images.cam]", "stream ['images.cam'] (a list)"),
])
def test_map_values_of_the_wrong_type_are_one_line_errors(tmp_path, capsys, monkeypatch, episodes, stream, says):
    bag = _write(tmp_path / "bag", _images(2))
    m = tmp_path / "map.yaml"
    m.write_text(f"format: mmds-import-map/1\nstreams:\n  {IMG}: {{stream: {stream}}}\nepisodes: {episodes}\n")
    _refused(capsys, monkeypatch, tmp_path, bag, "--map", m, code=2, says=(f"--map {m}", says))


# ---- streamed statistics ---------------------------------------------------------------------------
def _batch_stats(frames: list[np.ndarray], depth: bool) -> dict:
    """The whole-episode computation the writer did before (every frame stacked)."""
    x = np.stack(frames).astype(np.float64)
    v = x.reshape(-1, x.shape[-1])
    qs = {f"q{q:02d}": np.quantile(v, q / 100, axis=0) for q in (1, 10, 50, 90, 99)}
    out = {"min": v.min(0), "max": v.max(0), "mean": v.mean(0), "std": v.std(0), **qs}
    return {k: a.reshape(-1, 1, 1) / (1.0 if depth else 255.0) for k, a in out.items()}


def test_streamed_video_stats_equal_the_batch_computation(monkeypatch):
    rng = np.random.default_rng(3)
    rgb = [rng.integers(0, 256, (20, 30, 3), dtype=np.uint8) for _ in range(9)]
    mm = [(rng.integers(0, 6000, (20, 30, 1)) / 1000).astype(np.float32) for _ in range(9)]  # 16UC1 depth
    cont = [(rng.standard_normal((40, 50, 1)) * 3 + 2).astype(np.float32) for _ in range(12)]
    for frames, depth in ((rgb, False), (mm, True), (cont, True)):
        acc = VideoStats()
        for f in frames:
            acc.add(f)
        got, want = acc.result(depth), _batch_stats(frames, depth)
        assert got["count"].tolist() == [frames[0][..., 0].size * len(frames)]
        for k, v in want.items():
            np.testing.assert_allclose(got[k], v, rtol=1e-12, atol=1e-15, err_msg=k)
    # past the distinct values kept exactly: quantiles from the float32 bit-pattern histogram
    monkeypatch.setattr(episode_writer, "EXACT_VALUES", 500)
    acc = VideoStats()
    for f in cont:
        acc.add(f)
    got, want = acc.result(True), _batch_stats(cont, True)
    assert acc.channels[0].hist is not None
    for k, v in want.items():
        np.testing.assert_allclose(got[k], v, rtol=2.0**-11 if k.startswith("q") else 1e-12, err_msg=k)


def _import_peak(tmp_path: Path, frames: int) -> int:
    """tracemalloc's peak (bytes) while importing ``frames`` 96x128 RGB images in this process."""
    rng = np.random.default_rng(frames)
    noise = rng.integers(0, 256, (96, 128, 3), dtype=np.uint8)
    msgs = [(IMG, "sensor_msgs/msg/Image", T0 + k * DT, T["sensor_msgs/msg/Image"](
        header=_header(T0 + k * DT), height=96, width=128, encoding="rgb8", is_bigendian=0, step=3 * 128,
        data=np.roll(noise, k, 1).reshape(-1))) for k in range(frames)]
    bag = _write(tmp_path / f"bag{frames}", msgs)
    del msgs
    tracemalloc.start()
    try:
        s = import_bags(ImportConfig(bags=(str(bag),), out=str(tmp_path / f"ds{frames}"), fps=10))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert s["frames"] == frames
    return peak


def test_import_memory_does_not_grow_with_the_episode(tmp_path):
    """64 vs 256 frames of 36 KiB: keeping every frame for the stats (as before) costs > 3 x 6.8 MiB."""
    short, long = _import_peak(tmp_path, 64), _import_peak(tmp_path, 256)
    assert long - short < 3 * 2**20, (short, long)



# ---- image sizes a header declares: refused before Pillow allocates (review finding 9) ------------
def _png_header(w: int, h: int, depth: int = 8, color: int = 2) -> bytes:
    """A PNG declaring ``w`` x ``h`` pixels, its pixel data a few bytes (cut short: never decoded)."""
    import zlib

    def chunk(t: bytes, d: bytes) -> bytes:
        return struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, depth, color, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(bytes(64))) + chunk(b"IEND", b""))


def _jpeg_declaring(w: int, h: int) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(buf, "JPEG")
    data = bytearray(buf.getvalue())
    i = data.index(b"\xff\xc0") + 5  # SOF0: marker, length (2), precision (1), then height, width
    data[i:i + 4] = struct.pack(">HH", h, w)
    return bytes(data)


@pytest.mark.parametrize("fmt, data, size", [
    ("png", _png_header(10000, 10000), "10000x10000"),
    ("jpeg", _jpeg_declaring(10000, 10000), "10000x10000"),
    ("16UC1; compressedDepth", bytes(12) + _png_header(8193, 1, 16, 0), "8193x1"),
    ("png", _png_header(8000, 8000), "8000x8000"),  # within the side cap, past the pixel cap
], ids=["png", "jpeg", "compressedDepth", "png-pixels"])
def test_a_compressed_image_declaring_too_many_pixels_is_refused_before_it_decodes(fmt, data, size):
    from types import SimpleNamespace

    from mmds.rosimport.decode import compressed_image

    tracemalloc.start()
    try:
        with pytest.raises(MmdsRuntimeError) as e:
            compressed_image("/cam/compressed", SimpleNamespace(format=fmt, data=data))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("topic /cam/compressed:") and size in msg and "field data" in msg, msg
    assert "8192 px" in msg and f"{2**25:,} pixels" in msg and peak < 2**20  # (decode.MAX_PIXELS)


def test_a_compressed_depth_bomb_is_refused_in_one_line_naming_the_bag_and_topic(tmp_path, capsys, monkeypatch):
    topic = "/cam/depth/compressed"
    data = np.frombuffer(bytes(12) + _png_header(10000, 10000, 16, 0), np.uint8)
    msgs = [(topic, "sensor_msgs/msg/CompressedImage", T0 + k * DT, T["sensor_msgs/msg/CompressedImage"](
        header=_header(T0 + k * DT), format="16UC1; compressedDepth", data=data)) for k in range(2)]
    bag = _write(tmp_path / "bag", msgs)
    _refused(capsys, monkeypatch, tmp_path, bag, says=(str(bag), topic, "10000x10000", "field data", "MAX_SIDE"))


def test_a_raw_image_past_the_side_cap_is_refused_naming_the_fields(tmp_path, capsys, monkeypatch):
    bag = _write(tmp_path / "bag", _images(2, h=8193, w=1))
    _refused(capsys, monkeypatch, tmp_path, bag, says=(str(bag), IMG, "height 8193", "fields width, height", "8192"))


# ---- inspect: a damaged bag is one line (review finding 12) ----------------------------------------
def test_inspect_of_a_bag_damaged_past_its_index_is_one_line(tmp_path, capsys, monkeypatch):
    """An honest index, a message record without its op: rosbags raises while reading messages."""
    from rosbags.rosbag1 import Writer

    bag = tmp_path / "bad.bag"
    with Writer(bag) as w:
        c = w.add_connection("/chatter", "std_msgs/msg/String", typestore=TS)
        w.write(c, 10**9, TS.serialize_ros1(T["std_msgs/msg/String"](data="hi"), "std_msgs/msg/String"))
    b = bytearray(bag.read_bytes())
    i = b.index(b"op=\x02")
    b[i:i + 4] = b"xx=\x02"
    bag.write_bytes(bytes(b))
    status, err = _cli(capsys, monkeypatch, "import", bag, "--inspect")
    lines = [x for x in err.splitlines() if x.startswith("error:")]
    assert status == 1 and len(lines) == 1 and "unexpected" not in err and "Traceback" not in err, err
    assert str(bag) in lines[0] and "truncated or corrupt" in lines[0]
