"""`mmds import`: real event bags against independent decoders, a written ROS 2 bag with known
content (alignment, episodes, camera info), mmds' own MCAP files back to their LeRobot twin, errors."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from mmds.datasets import lerobot_io
from mmds.datasets.sidecar import read_events, sidecar_path
from mmds.datasets.validate import validate
from mmds.errors import MmdsError
from mmds.rosimport import align
from mmds.rosimport.config import ImportConfig
from mmds.rosimport.importer import import_bags
from mmds_testutil import bag_messages, evt3_reference, find_testdata

DATA = find_testdata()


def _mmds(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "mmds", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env=dict(os.environ, COLUMNS="200"))


# ---- alignment maths ----------------------------------------------------------------------
def test_alignment_functions_by_hand():
    t = align.frame_times(1_000, 1_000 + 250_000_000, 10.0)
    assert t.tolist() == [1_000, 100_001_000, 200_001_000]
    assert align.frame_times(0, 250_000_000, 10.0, cover=True).tolist() == [0, 100_000_000, 200_000_000, 300_000_000]
    samples = np.array([0, 90, 230], np.int64)
    idx, age = align.hold(samples, np.array([0, 100, 200, 300]), tol_ns=1)
    assert idx.tolist() == [0, 1, 1, 2] and age.tolist() == [0, 10, 110, 70]
    assert align.hold(samples, np.array([-5]), 1)[0].tolist() == [-1]
    vals, gap = align.interpolate(np.array([0, 100]), np.array([[0.0, 10.0], [1.0, 30.0]]), np.array([25, 100, 150]))
    np.testing.assert_allclose(vals, [[0.25, 15.0], [1.0, 30.0], [1.0, 30.0]])
    assert gap.tolist() == [25, 0, 50]
    snapped, _ = align.interpolate(np.array([0, 100]), np.array([[0.0], [1.0]]), np.array([99]), tol_ns=1)
    assert snapped.tolist() == [[1.0]]  # within tol: the sample itself
    fi = align.window(np.array([-150, -50, 0, 1, 100, 101]), np.array([0, 100]), fps=1e7)  # 100 ns frames
    assert fi.tolist() == [-1, 0, 0, 1, 1, -1]
    assert align.split_at_gaps(np.array([0, 5, 10, 50, 55]), 20) == [(0, 10), (50, 55)]


# ---- real event recordings --------------------------------------------------------------------
def test_evt3_bag_imports_from_the_cli_with_the_independent_decoders_events(tmp_path):
    out = tmp_path / "evt3"
    r = _mmds("import", DATA / "evt3_ros1.bag", "--fps", 30, "--out", out)
    assert r.returncode == 0, r.stderr
    assert "mapped by message type: /event_camera/events -> events.event_camera" in r.stdout
    assert "343474" in r.stdout and "window" in r.stdout
    payloads, stamp0 = [], None
    for _, _, msg in bag_messages(DATA / "evt3_ros1.bag"):
        payloads.append(bytes(msg.events))
        stamp0 = stamp0 or msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
    ref = evt3_reference(payloads)
    ev, fi = read_events(sidecar_path(out, "event_camera", 0))
    assert len(ev) == len(ref) == 343474
    # same time range as the independent reading (sensor µs placed at the first packet's stamp)
    assert ev["t_ns"].min() == stamp0 and ev["t_ns"].max() == stamp0 + 1000 * (ref[:, 2].max() - ref[0, 2])
    np.testing.assert_array_equal(ev["x"], ref[:, 0])
    meta = json.loads((out / "meta" / "mmds.json").read_text())
    e = meta["episodes"][0]
    assert e["events"] == {"event_camera": 343474} and e["frames"] == fi.max() + 1  # the last frame has events
    ds = lerobot_io.open_dataset(out)
    t = np.asarray(ds.hf_dataset.with_format("numpy")["t_ns"]).reshape(-1)
    assert np.all(np.abs(np.diff(t) - 1e9 / 30) <= 1)  # one frame every 1/30 s
    lo = np.concatenate([[t[0] - 1e9 / 30], t[:-1]])
    assert np.all((ev["t_ns"] > lo[fi]) & (ev["t_ns"] <= t[fi]))  # each event in its frame's window
    assert validate(out).ok
    cam = meta["spec"]["cameras"][0]
    assert (cam["name"], cam["height"], cam["width"]) == ("event_camera", 480, 640)
    r = _mmds("info", out)
    assert r.returncode == 0 and "events.event_camera" in r.stdout


def test_libcaer_bag_imports_with_every_event_across_the_rollover(tmp_path):
    import struct

    ref = []
    for _, _, msg in bag_messages(DATA / "libcaer_ros2"):
        for data, ts in struct.iter_unpack("<II", bytes(msg.events)):
            if data & 1:
                ref.append(msg.time_base + 1000 * ts)
    ref = np.array(ref, np.int64)
    s = import_bags(ImportConfig(bags=(str(DATA / "libcaer_ros2"),), out=str(tmp_path / "caer"), fps=50))
    ev, fi = read_events(sidecar_path(tmp_path / "caer", "event_camera", 0))
    assert len(ev) == len(ref) == s["events"] and s["streams"][0]["events_dropped"] == 0
    assert (ev["t_ns"].min(), ev["t_ns"].max()) == (ref.min(), ref.max())
    assert s["frames"] == int(np.ceil((ref.max() - ref.min()) / 2e7)) + 1 and s["time_base"] == ["header"]
    assert validate(tmp_path / "caer").ok


def test_sensor_msgs_mcap_bag_dummy_images_are_refused_or_left_out(tmp_path):
    bag = DATA / "sensor_msgs_ros2_mcap"
    with pytest.raises(MmdsError, match=r"topic /test/sensor_msgs/compressed_image: cannot decode the 'jpeg' image "
                                        r"\(10 bytes.*use --skip-unknown"):
        import_bags(ImportConfig(bags=(str(bag),), out=str(tmp_path / "a"), fps=10))
    assert not (tmp_path / "a").exists()
    s = import_bags(ImportConfig(bags=(str(bag),), out=str(tmp_path / "a"), fps=10, skip_unknown=True))
    left = {k["topic"]: k["reason"] for k in s["skipped"]}
    assert "needs 921600 bytes, the message has 30" in left["/test/sensor_msgs/image"]
    assert "/test/sensor_msgs/compressed_image" in left
    meta = json.loads((tmp_path / "a" / "meta" / "mmds.json").read_text())
    info = next(m for c, _, m in bag_messages(bag) if c.topic == "/test/sensor_msgs/camera_info")
    cam = next(c for c in meta["spec"]["cameras"] if c.get("camera_info_topic") == "/test/sensor_msgs/camera_info")
    np.testing.assert_allclose(cam["K"], np.asarray(info.k).reshape(3, 3))
    assert (cam["height"], cam["width"]) == (480, 640) and cam["D"] == [float(x) for x in info.d]
    assert s["time_base"] == ["receive"]  # Twist carries no header stamp
    state = next(st for st in meta["spec"]["streams"] if st["key"] == "state")
    assert {n.split(".")[0] for n in state["names"]} == {"joint_state", "imu", "odometry"}  # concatenated
    assert validate(tmp_path / "a").ok


# ---- a ROS 2 bag with known content -----------------------------------------------------------
def _write_bag(path: Path, bursts=((1.0, 3.0), (5.0, 6.0)), bad_image: tuple[int, int] | None = None) -> None:
    """ROS 2 MCAP bag: rgb8 + 16UC1 depth + png images at 10 Hz (depth 30 ms late), CameraInfo,
    JointState at 50 Hz (position = 2 t), cmd_vel Twist at 5 Hz (linear.x = its index); receive
    time = header stamp. Pixel values encode the image index; ``bad_image`` (burst, index) is 2 px wider."""
    import io

    from PIL import Image as PILImage
    from rosbags.rosbag2 import StoragePlugin, Writer

    from mmds.rosimport.msgtypes import base_typestore

    ts = base_typestore()
    T = ts.types
    H, W = 24, 32

    def hdr(t):
        s, ns = divmod(int(round(t * 1e9)), 10**9)
        return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=s, nanosec=ns), frame_id="cam_opt")

    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {name: w.add_connection(name, typ, typestore=ts) for name, typ in (
            ("/cam/color/image_raw", "sensor_msgs/msg/Image"), ("/cam/depth/image_raw", "sensor_msgs/msg/Image"),
            ("/cam2/image/compressed", "sensor_msgs/msg/CompressedImage"),
            ("/cam/color/camera_info", "sensor_msgs/msg/CameraInfo"), ("/joint_states", "sensor_msgs/msg/JointState"),
            ("/cmd_vel", "geometry_msgs/msg/Twist"), ("/tf_static", "tf2_msgs/msg/TFMessage"),
            ("/cam3/depth/image_raw/compressedDepth", "sensor_msgs/msg/CompressedImage"),
            ("/prophesee/events", "prophesee_event_msgs/msg/EventArray"))}
        msgs = []
        for n, (a, b) in enumerate(bursts):
            for j in range(int(round((b - a) * 10))):
                t = a + 0.1 * j
                h, wd = (H, W + 2) if bad_image == (n, j) else (H, W)
                rgb = np.full((h, wd, 3), 10 * j % 250, np.uint8)
                msgs.append((t, "/cam/color/image_raw", T["sensor_msgs/msg/Image"](
                    header=hdr(t), height=h, width=wd, encoding="rgb8", is_bigendian=0, step=3 * wd,
                    data=rgb.reshape(-1))))
                mm = np.full((H, W), 500 + 100 * j, np.uint16)
                msgs.append((t + 0.03, "/cam/depth/image_raw", T["sensor_msgs/msg/Image"](
                    header=hdr(t + 0.03), height=H, width=W, encoding="16UC1", is_bigendian=0, step=2 * W,
                    data=mm.view(np.uint8).reshape(-1))))
                buf = io.BytesIO()
                PILImage.fromarray(np.full((H, W, 3), 200 - 5 * j, np.uint8)).save(buf, format="PNG")
                msgs.append((t, "/cam2/image/compressed", T["sensor_msgs/msg/CompressedImage"](
                    header=hdr(t), format="png", data=np.frombuffer(buf.getvalue(), np.uint8))))
                buf = io.BytesIO()  # compressedDepth: 12-byte header (format, quantisation), then a 16-bit PNG
                PILImage.fromarray(np.full((H, W), 700 + 50 * j, np.uint16)).save(buf, format="PNG")
                msgs.append((t, "/cam3/depth/image_raw/compressedDepth", T["sensor_msgs/msg/CompressedImage"](
                    header=hdr(t), format="16UC1; compressedDepth png",
                    data=np.frombuffer(bytes(12) + buf.getvalue(), np.uint8))))
                ev = [T["prophesee_event_msgs/msg/Event"](x=j, y=i, ts=hdr(t - 0.05 + 0.02 * i).stamp, polarity=i % 2)
                      for i in range(3)]  # three events in the 50 ms before the message
                msgs.append((t, "/prophesee/events", T["prophesee_event_msgs/msg/EventArray"](
                    header=hdr(t), height=H, width=W, events=ev)))
                roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                            do_rectify=False)
                msgs.append((t, "/cam/color/camera_info", T["sensor_msgs/msg/CameraInfo"](
                    header=hdr(t), height=H, width=W, distortion_model="plumb_bob", d=np.zeros(5),
                    k=np.array([30.0, 0, 15.5, 0, 30.0, 11.5, 0, 0, 1]), r=np.eye(3).ravel(), p=np.zeros(12),
                    binning_x=0, binning_y=0, roi=roi)))
            for j in range(int(round((b - a) * 50))):
                t = a + 0.02 * j
                msgs.append((t, "/joint_states", T["sensor_msgs/msg/JointState"](
                    header=hdr(t), name=["hinge"], position=np.array([2 * t]), velocity=np.array([2.0]),
                    effort=np.zeros(0))))
            for j in range(int(round((b - a) * 5))):
                v3 = T["geometry_msgs/msg/Vector3"]
                msgs.append((a + 0.2 * j, "/cmd_vel", T["geometry_msgs/msg/Twist"](
                    linear=v3(x=float(j), y=0.0, z=0.0), angular=v3(x=0.0, y=0.0, z=0.5))))
        tf = T["geometry_msgs/msg/TransformStamped"](
            header=hdr(1.0), child_frame_id="cam_opt", transform=T["geometry_msgs/msg/Transform"](
                translation=T["geometry_msgs/msg/Vector3"](x=0.1, y=0.0, z=1.0),
                rotation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)))
        msgs.append((1.0, "/tf_static", T["tf2_msgs/msg/TFMessage"](transforms=[tf])))
        for t, topic, msg in sorted(msgs, key=lambda m: m[0]):
            w.write(conns[topic], int(round(t * 1e9)), ts.serialize_cdr(msg, conns[topic].msgtype))


def test_written_bag_aligns_every_stream_and_splits_at_the_gap(tmp_path):
    bag = tmp_path / "bag"
    _write_bag(bag)
    out = tmp_path / "ds"
    s = import_bags(ImportConfig(bags=(str(bag),), out=str(out), fps=5, split="gap", gap_s=1.0))
    assert s["episodes"] == 2 and s["time_base"] == ["receive"]
    rows = {r["topic"]: r for r in s["streams"]}
    assert rows["/cam/color/image_raw"]["error"] == {"mean_ms": 30.0, "max_ms": 30.0}  # frames start with depth
    assert rows["/cam/depth/image_raw"]["error"]["max_ms"] == 0.0
    assert rows["/joint_states"]["align"] == "interpolate" and rows["/cmd_vel"]["align"] == "hold"
    ds = lerobot_io.open_dataset(out)
    meta = json.loads((out / "meta" / "mmds.json").read_text())
    # burst 1: t0 = 1.03 (first depth), end = 2.8 (last cmd_vel): 9 frames; burst 2: 5.03 .. 5.8: 4 frames
    assert [e["frames"] for e in meta["episodes"]] == [9, 4]
    assert meta["episodes"][0]["t_ns_first"] == 1_030_000_000
    for i in range(len(ds)):
        item = ds[i]
        k, t = int(item["frame_index"]), float(item["t_ns"]) / 1e9
        ep_start = 1.03 if t < 4 else 5.03
        j = 2 * k  # 10 Hz images held at 5 fps
        assert abs(float(item["observation.images.cam"].mean()) * 255 - 10 * j) < 2.0
        assert abs(float(item["observation.images.cam2"].mean()) * 255 - (200 - 5 * j)) < 2.0
        np.testing.assert_allclose(item["observation.images.cam_depth"].numpy(), (500 + 100 * j) / 1000, atol=2e-3)
        np.testing.assert_allclose(item["observation.images.cam3_depth"].numpy(), (700 + 50 * j) / 1000, atol=2e-3)
        np.testing.assert_allclose(item["observation.state"].numpy()[0], 2 * (ep_start + 0.2 * k), rtol=1e-6)
        assert float(item["action"][0]) == k and float(item["action"][5]) == 0.5
        assert bool(item["next.done"]) == (k == meta["episodes"][int(item["episode_index"])]["frames"] - 1)
    # prophesee events: every event inside (t_0 - 1/fps, t_end] of an episode kept, in its frame's window
    sent = np.array([round((a + 0.1 * j - 0.05 + 0.02 * i) * 1e9) for a, b in ((1.0, 3.0), (5.0, 6.0))
                     for j in range(int(round((b - a) * 10))) for i in range(3)])
    kept = 0
    for e, ep in enumerate(meta["episodes"]):
        ev, fi = read_events(sidecar_path(out, "prophesee", e))
        t = ep["t_ns_first"] + np.round(np.arange(ep["frames"]) * 2e8).astype(np.int64)
        inside = sent[(sent > ep["t_ns_first"] - 2e8) & (sent <= ep["t_ns_last"])]
        assert np.array_equal(np.sort(ev["t_ns"]), inside) and np.all(ev["t_ns"] <= t[fi])
        assert np.all(ev["t_ns"] > t[fi] - 2e8) and set(np.unique(ev["p"])) == {-1, 1}
        kept += len(ev)
    assert (rows["/prophesee/events"]["events"], rows["/prophesee/events"]["events_dropped"]) == (kept,
                                                                                                  len(sent) - kept)
    cam = next(c for c in meta["spec"]["cameras"] if c["name"] == "cam")
    assert cam["K"][0][0] == 30.0 and cam["T_parent_camera"]["xyz_qxyzw"][:3] == [0.1, 0.0, 1.0]
    assert meta["import"]["map_source"] == "by message type" and validate(out).ok
    # one episode for the bag instead: the report shows images held across the 2 s gap
    s2 = import_bags(ImportConfig(bags=(str(bag),), out=str(tmp_path / "one"), fps=5))
    held = {r["topic"]: r for r in s2["streams"]}["/cam/color/image_raw"]["error"]["max_ms"]
    assert s2["episodes"] == 1 and held > 1500  # the 2.9 s image still shown near 4.8 s


def test_killed_import_reads_as_incomplete_and_a_rerun_replaces_it(tmp_path):
    import signal
    import time

    bag, out = tmp_path / "bag", tmp_path / "ds"
    _write_bag(bag, bursts=((1.0, 2.0),))
    p = subprocess.Popen([sys.executable, "-m", "mmds", "import", str(bag), "--fps", "5", "--out", str(out)],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not (out / ".mmds" / "import.json").is_file() and p.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert not (out / "meta" / "mmds.json").exists()  # killed before its commit (lerobot takes seconds to load)
    r = _mmds("info", out)
    assert r.returncode == 2 and "holds an interrupted import" in r.stderr
    assert "an interrupted `mmds import` (run the same import again" in validate(out).errors[0]
    s = import_bags(ImportConfig(bags=(str(bag),), out=str(out), fps=5))
    assert s["episodes"] == 1 and validate(out).ok


def test_map_file_chooses_streams_and_bad_maps_are_refused(tmp_path):
    bag = tmp_path / "bag"
    _write_bag(bag, bursts=((1.0, 2.0),))
    r = _mmds("import", bag, "--inspect", "--map", tmp_path / "map.yaml")
    assert r.returncode == 0, r.stderr
    m = yaml.safe_load((tmp_path / "map.yaml").read_text())
    assert m["streams"]["/cam/color/image_raw"]["stream"] == "images.cam"
    assert m["streams"]["/cam/depth/image_raw"]["stream"] == "images.cam_depth"
    m["streams"]["/cam/color/image_raw"]["stream"] = "images.front"
    m["streams"]["/cam2/image/compressed"]["stream"] = None  # left out
    m["streams"]["/joint_states"]["align"] = "hold"
    (tmp_path / "map.yaml").write_text(yaml.safe_dump(m))
    s = import_bags(ImportConfig(bags=(str(bag),), out=str(tmp_path / "ds"), map=str(tmp_path / "map.yaml"), fps=5,
                                 size=(48, 64)))
    ds = lerobot_io.open_dataset(tmp_path / "ds")
    feats = ds.meta.features
    assert "observation.images.front" in feats and "observation.images.cam2" not in feats
    assert tuple(feats["observation.images.front"]["shape"][:2]) == (48, 64)  # --size: twice 24 x 32
    assert abs(float(ds[1]["observation.images.front"].mean()) * 255 - 20) < 2.0  # image 2, still its value
    cam = next(c for c in json.loads((tmp_path / "ds" / "meta" / "mmds.json").read_text())["spec"]["cameras"]
               if c.get("camera_info_topic"))
    np.testing.assert_allclose(cam["K"], [[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]])  # (c + 0.5) 2 - 0.5
    assert cam["original"]["width"] == 32
    assert {r["topic"]: r for r in s["streams"]}["/joint_states"]["align"] == "hold"
    for change, msg in (({"/nope": {"stream": "state"}}, "topic /nope is not in the bag"),
                        ({"/cmd_vel": {"stream": "images.x"}}, "cannot become stream 'images.x'"),
                        ({"/cmd_vel": {"stream": "velocity"}}, "is not a stream name"),
                        ({"/cmd_vel": {"stream": "action", "align": "cubic"}}, "align 'cubic' is not hold or")):
            bad = tmp_path / "bad.yaml"
            bad.write_text(yaml.safe_dump({"format": "mmds-import-map/1", "streams": change}))
            with pytest.raises(MmdsError, match=msg):
                import_bags(ImportConfig(bags=(str(bag),), out=str(tmp_path / "x"), map=str(bad), fps=5))
            assert not (tmp_path / "x").exists()
    with pytest.raises(MmdsError, match="the video encoder refused the images .*choose another --size"):
        import_bags(ImportConfig(bags=(str(bag),), out=str(tmp_path / "tiny"), fps=5, size=(12, 16)))
    assert not (tmp_path / "tiny").exists()


def test_failed_import_leaves_nothing_and_errors_are_one_line(tmp_path):
    bag = tmp_path / "bag"
    _write_bag(bag, bursts=((1.0, 2.0), (4.0, 5.0)), bad_image=(1, 4))
    with pytest.raises(MmdsError, match=r"topic /cam/color/image_raw: image 14 is \(24, 34, 3\), the first was"):
        import_bags(ImportConfig(bags=(str(bag),), out=str(tmp_path / "ds"), fps=10, split="gap"))
    assert not (tmp_path / "ds").exists()  # failed in the second episode, after the first was staged
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    r = _mmds("import", bag, "--out", tmp_path / "full")
    assert r.returncode == 2 and "is not empty: choose a new --out" in r.stderr and "Traceback" not in r.stderr
    r = _mmds("import", bag, "--fps", 5)
    assert r.returncode == 2 and "give --out DIR" in r.stderr
    with pytest.raises(MmdsError, match="--time header, but its messages carry no header stamp"):
        import_bags(ImportConfig(bags=(str(bag),), out=str(tmp_path / "t"), fps=5, time="header"))
    with pytest.raises(MmdsError, match="give --fps"):
        import_bags(ImportConfig(bags=(str(DATA / "evt3_ros1.bag"),), out=str(tmp_path / "e")))
    # a ROS 2 sqlite3 bag whose custom type has no definition in the bag and is unknown to rosbags
    import sqlite3

    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    ts.register(get_types_from_msg("float64 a\n", "acme_msgs/msg/Thing"))
    with Writer(tmp_path / "unk", version=8) as w:
        c = w.add_connection("/acme/thing", "acme_msgs/msg/Thing", typestore=ts)
        w.write(c, 10**9, ts.serialize_cdr(ts.types["acme_msgs/msg/Thing"](a=1.0), "acme_msgs/msg/Thing"))
    db = sqlite3.connect(next((tmp_path / "unk").glob("*.db3")))
    db.execute("delete from message_definitions")
    db.commit()
    db.close()
    with pytest.raises(MmdsError, match="/acme/thing: acme_msgs/msg/Thing, type not defined in the bag and unknown"):
        import_bags(ImportConfig(bags=(str(tmp_path / "unk"),), out=str(tmp_path / "u"), fps=5))
    (tmp_path / "m.yaml").write_text("format: mmds-import-map/1\nstreams:\n  /acme/thing: {stream: state}\n")
    with pytest.raises(MmdsError, match="acme_msgs/msg/Thing is not one mmds imports.*--skip-unknown"):
        import_bags(ImportConfig(bags=(str(tmp_path / "unk"),), out=str(tmp_path / "u"), fps=5,
                                 map=str(tmp_path / "m.yaml")))
    with pytest.raises(MmdsError, match="every mapped topic was left out: /acme/thing: not a message type mmds"):
        import_bags(ImportConfig(bags=(str(tmp_path / "unk"),), out=str(tmp_path / "u"), fps=5,
                                 map=str(tmp_path / "m.yaml"), skip_unknown=True))


def test_option_map_and_bag_mismatch_errors_name_the_fix(tmp_path):
    from mmds.values import image_size as _image_size

    bag = tmp_path / "bag"
    _write_bag(bag, bursts=((1.0, 2.0),))

    def refused(match, **kw):
        with pytest.raises(MmdsError, match=match):
            import_bags(ImportConfig(**{"bags": (str(bag),), "out": str(tmp_path / "x"), "fps": 5} | kw))
        assert not (tmp_path / "x").exists()

    refused("give at least one bag", bags=())
    refused(r"--time 'exact': choose auto, header or receive", time="exact")
    refused("--fps must be positive, got -1", fps=-1)
    refused("unknown video codec 'mjpeg'", codec="mjpeg")
    refused(r"--split 'hourly': choose bag or gap", split="hourly")
    refused(r"--size: expected N or WxH pixels, e.g. 84 or 160x128, got \(5,\)", size=(5,))
    with pytest.raises(MmdsError, match=r"--size '8x': expected N or WxH in pixels"):
        _image_size("8x")
    assert _image_size("84") == (84, 84) and _image_size("128x96") == (96, 128)
    for text, match in (("streams: [", "not valid YAML"), ("format: other/1\nstreams: {}", "expected `format: mmds"),
                        ("streams:\n  /cmd_vel: [1]", "topic /cmd_vel: expected {stream: NAME}"),
                        ("streams:\n  /cmd_vel: action\n  /joint_states: {stream: action}", "both map to 'action'"),
                        ("streams:\n  /cmd_vel: action\nepisodes: {split: daily}", "episodes.split 'daily'"),
                        ("streams:\n  /cmd_vel: null", "maps no topic to a stream")):
        (tmp_path / "m.yaml").write_text(text)
        refused(match, map=str(tmp_path / "m.yaml"))
    refused("--map .*nope.yaml: no such file .*--inspect", map=str(tmp_path / "nope.yaml"))
    # streams that never overlap in time: every 10 ms of silence ends an episode
    (tmp_path / "m.yaml").write_text("streams:\n  /cmd_vel: action\n  /cam/depth/image_raw: images.cam_depth\n")
    refused("no episode has data on every mapped stream at once", map=str(tmp_path / "m.yaml"), split="gap",
            gap_s=0.01)
    # two bags that disagree
    other = tmp_path / "other"
    _write_bag(other, bursts=((1.0, 2.0),), bad_image=(0, 0))  # 2 px wider from its first image
    refused(r"topic /cam/color/image_raw: images are \(24, 32, 3\) in one bag and \(24, 34, 3\) in another",
            bags=(str(bag), str(other)))
    refused(r"bag has no message on topic /test/nav_msgs/odometry \(stream state\): import that bag separately",
            bags=(str(bag), str(DATA / "sensor_msgs_ros2_mcap")), skip_unknown=True, map=None)


# ---- mmds' own MCAP files ----------------------------------------------------------------------
def test_own_mcap_imports_back_to_the_lerobot_dataset_beside_it(tmp_path):
    from mmds.record import CollectConfig, collect

    src = tmp_path / "col"
    collect(CollectConfig(env="dmc:cartpole-swingup", modalities=("rgb", "depth", "segmentation", "events", "state"),
                          episodes=2, max_steps=12, format=("lerobot", "mcap"), out=str(src)))
    mcaps = sorted((src / "mcap").glob("*.mcap"))
    s = import_bags(ImportConfig(bags=tuple(map(str, mcaps)), out=str(tmp_path / "rt")))
    assert s["fps"] == 12.5 and s["episodes"] == 2
    a, b = lerobot_io.open_dataset(src), lerobot_io.open_dataset(tmp_path / "rt")
    assert set(a.meta.features) == set(b.meta.features) and len(a) == len(b) == 24
    for i in range(len(a)):
        x, y = a[i], b[i]
        assert x["task"] == y["task"]
        for k in x:
            if k != "task":
                assert np.array_equal(np.asarray(x[k]), np.asarray(y[k])), (i, k)
    for e in range(2):
        ea, fa = read_events(sidecar_path(src, "fixed", e))
        eb, fb = read_events(sidecar_path(tmp_path / "rt", "fixed", e))
        assert len(ea) > 0 and np.array_equal(ea, eb) and np.array_equal(fa, fb)
    ma, mb = (json.loads((p / "meta" / "mmds.json").read_text()) for p in (src, tmp_path / "rt"))
    assert [s["key"] for s in ma["spec"]["streams"]] == [s["key"] for s in mb["spec"]["streams"]]
    assert ma["spec"]["cameras"] == mb["spec"]["cameras"] and mb["spec"]["env"] == "dmc:cartpole-swingup"
    assert validate(tmp_path / "rt").ok
    # a truncated MCAP is refused in one line, and nothing is left behind
    cut = tmp_path / "cut.mcap"
    shutil.copy(mcaps[0], cut)
    cut.write_bytes(cut.read_bytes()[: cut.stat().st_size // 2])
    with pytest.raises(MmdsError, match="truncated or corrupt|not a readable bag"):
        import_bags(ImportConfig(bags=(str(cut),), out=str(tmp_path / "bad"), fps=12.5))
    assert not (tmp_path / "bad").exists()
