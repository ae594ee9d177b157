"""Reading real bags: event packets (evt3, libcaer) against independent decoders, image and camera
messages, inspection and the starter map."""

import os
import struct
import subprocess
import sys

import numpy as np
import pytest
import yaml

from mmds.errors import MmdsError
from mmds.rosimport import decode
from mmds.rosimport.events import PacketDecoder
from mmds.rosimport.inspect import inspect_bags
from mmds.rosimport.msgtypes import base_typestore
from mmds_testutil import bag_messages, evt3_reference, find_testdata

DATA = find_testdata()


def test_evt3_packets_match_an_independent_decoder():
    dec, events, payloads = PacketDecoder("/event_camera/events"), [], []
    for _, _, msg in bag_messages(DATA / "evt3_ros1.bag"):
        payloads.append(bytes(msg.events))
        events.append(dec.decode(msg))
    ev = np.concatenate(events)
    ref = evt3_reference(payloads)
    assert len(ev) == len(ref) == 343474 and dec.size == (480, 640)
    np.testing.assert_array_equal(ev["x"], ref[:, 0])
    np.testing.assert_array_equal(ev["y"], ref[:, 1])
    np.testing.assert_array_equal(ev["t_ns"] - ev["t_ns"][0], 1000 * (ref[:, 2] - ref[0, 2]))
    np.testing.assert_array_equal(ev["p"], ref[:, 3])
    assert ev["x"].max() < 640 and ev["y"].max() < 480


def test_libcaer_packets_match_an_independent_decoder():
    dec, ev, ref = PacketDecoder("/event_camera/events"), [], []
    for _, _, msg in bag_messages(DATA / "libcaer_ros2"):
        ev.append(dec.decode(msg))
        for data, ts in struct.iter_unpack("<II", bytes(msg.events)):
            if data & 1:
                ref.append((data >> 17, (data >> 2) & 0x7FFF, msg.time_base + 1000 * ts, 1 if data & 2 else -1))
    ev = np.concatenate(ev)
    ref = np.array(ref, dtype=np.int64)
    assert len(ev) == len(ref) > 100_000
    np.testing.assert_array_equal(ev["x"], ref[:, 0])
    np.testing.assert_array_equal(ev["t_ns"], ref[:, 2])
    assert ev["x"].max() < 640 and ev["y"].max() < 480
    assert np.all(np.diff(ev["t_ns"]) >= 0)  # the timestamp rollover is absorbed by time_base


def test_images_and_camera_info():
    ts = base_typestore()
    Image, Header, Time = ts.types["sensor_msgs/msg/Image"], ts.types["std_msgs/msg/Header"], \
        ts.types["builtin_interfaces/msg/Time"]
    rgb = np.random.default_rng(0).integers(0, 256, (4, 5, 3), dtype=np.uint8)

    def msg(enc, arr, step, width=None):
        return Image(header=Header(stamp=Time(sec=1, nanosec=2), frame_id="cam"), height=arr.shape[0],
                     width=width or arr.shape[1], encoding=enc, is_bigendian=0, step=step,
                     data=np.frombuffer(arr.tobytes(), np.uint8))

    assert np.array_equal(decode.image("/c", msg("rgb8", rgb, 15))[1], rgb)
    assert np.array_equal(decode.image("/c", msg("bgr8", rgb[..., ::-1].copy(), 15))[1], rgb)
    padded = np.zeros((4, 16), np.uint8)  # rows padded to a 16-byte step
    padded[:, :15] = rgb.reshape(4, 15)
    assert np.array_equal(decode.image("/c", msg("rgb8", padded, 16, width=5))[1], rgb)
    mm = np.array([[0, 1500], [2000, 65535]], np.uint16)
    kind, d = decode.image("/d", msg("16UC1", mm, 4))
    assert kind == "depth" and d.dtype == np.float32 and np.allclose(d, [[0, 1.5], [2.0, 65.535]])
    m = np.array([[np.nan, 1.25], [-1.0, np.inf]], np.float32)
    assert np.array_equal(decode.image("/d", msg("32FC1", m, 8))[1], [[0, 1.25], [0, 0]])
    with pytest.raises(MmdsError, match="topic /c: image encoding 'yuv422' is not supported"):
        decode.image("/c", msg("yuv422", rgb, 15))
    # the ROS 2 MCAP bag: CameraInfo into the spec; its dummy 30-byte 640x480 image is refused clearly
    seen = set()
    for c, _, m2 in bag_messages(DATA / "sensor_msgs_ros2_mcap"):
        if c.msgtype == "sensor_msgs/msg/CameraInfo":
            info = decode.camera_info(m2)
            assert np.asarray(info["K"]).shape == (3, 3) and isinstance(info["distortion_model"], str)
            seen.add("info")
        elif c.msgtype == "sensor_msgs/msg/Image":
            with pytest.raises(MmdsError, match="640x480 rgb8 image needs 921600 bytes, the message has 30"):
                decode.image(c.topic, m2)
            seen.add("image")
        elif c.msgtype == "sensor_msgs/msg/CompressedImage":
            with pytest.raises(MmdsError, match="cannot decode the 'jpeg' image"):
                decode.compressed_image(c.topic, m2)
            seen.add("compressed")
        elif c.msgtype in ("sensor_msgs/msg/JointState", "sensor_msgs/msg/Imu"):
            vals, names = decode.lowdim(c.msgtype, m2)
            assert len(vals) == len(names)
            seen.add(c.msgtype)
    assert {"info", "image", "compressed", "sensor_msgs/msg/Imu"} <= seen


def test_compressed_jpeg_png_round_trip():
    import io

    from PIL import Image as PILImage

    ts = base_typestore()
    C, Header, Time = ts.types["sensor_msgs/msg/CompressedImage"], ts.types["std_msgs/msg/Header"], \
        ts.types["builtin_interfaces/msg/Time"]
    rgb = np.random.default_rng(1).integers(0, 256, (8, 8, 3), dtype=np.uint8)
    buf = io.BytesIO()
    PILImage.fromarray(rgb).save(buf, format="PNG")
    m = C(header=Header(stamp=Time(sec=0, nanosec=0), frame_id=""), format="png",
          data=np.frombuffer(buf.getvalue(), np.uint8))
    assert np.array_equal(decode.compressed_image("/c", m)[1], rgb)


def test_inspect_lists_topics_and_writes_a_starter_map(tmp_path):
    topics = inspect_bags([DATA / "sensor_msgs_ros2_mcap"])
    assert len(topics) == 94 and all(t.count == 2 for t in topics)
    r = subprocess.run([sys.executable, "-m", "mmds", "import", str(DATA / "evt3_ros1.bag"), "--inspect", "--map",
                        str(tmp_path / "map.yaml")], capture_output=True, text=True, timeout=300,
                       env=dict(os.environ, COLUMNS="200"))
    assert r.returncode == 0, r.stderr
    assert "event_camera_msgs/msg/EventPacket" in r.stdout and "517" in r.stdout
    m = yaml.safe_load((tmp_path / "map.yaml").read_text())
    assert m["streams"]["/event_camera/events"]["stream"] == "events.event_camera"
    r = subprocess.run([sys.executable, "-m", "mmds", "import", str(tmp_path / "nope.bag"), "--inspect"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "no such bag" in r.stderr and "Traceback" not in r.stderr
    (tmp_path / "junk.bag").write_bytes(b"#ROSBAG V2.0\n" + b"\x00" * 40)
    r = subprocess.run([sys.executable, "-m", "mmds", "import", str(tmp_path / "junk.bag"), "--inspect"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 1 and "not a readable bag" in r.stderr and "Traceback" not in r.stderr


def test_event_packet_errors_name_the_topic():
    from types import SimpleNamespace

    msg = SimpleNamespace(encoding="mono", height=4, width=4, events=b"", time_base=0)
    with pytest.raises(MmdsError, match="topic /ev: event encoding 'mono' is not supported"):
        PacketDecoder("/ev").decode(msg)
    msg = SimpleNamespace(encoding="libcaer", height=4, width=4, events=b"\x01" * 12, time_base=0)
    with pytest.raises(MmdsError, match="topic /ev: libcaer packet of 12 bytes is not a whole number"):
        PacketDecoder("/ev").decode(msg)
