"""`mmds import` on hostile bags: what a bag says is validated before it becomes an index, an
allocation or a frame count. Bags are written with rosbags' own writers (no mocks): events off the
sensor, 1 ns image gaps, a timestamp in 2200, `event_array_msgs/EventArray` without a definition,
and the import's memory on a large event stream."""

import json
import os
import shutil
import sqlite3
import subprocess
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from mmds.datasets.sidecar import read_events, sidecar_path, write_events
from mmds.errors import MmdsError, MmdsRuntimeError
from mmds.rosimport.buffers import Column
from mmds.rosimport.config import ImportConfig
from mmds.rosimport.importer import import_bags
from mmds.rosimport.msgtypes import base_typestore
from mmds.sensors.events import EVENT_DTYPE

H, W = 24, 32  # the written sensors and images (the video encoder's minimum is above 12 x 16)
T0 = 1_700_000_000 * 10**9  # ns, the written bags' first stamp


# ---- writing bags with rosbags ------------------------------------------------------------------
def _header(T, t_ns: int):
    s, ns = divmod(int(t_ns), 10**9)
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=s, nanosec=ns), frame_id="cam")


def _evt3(events) -> np.ndarray:
    """EVT 3.0 words for ``(x, y, t_us, p)`` events: TIME_HIGH, TIME_LOW, ADDR_Y, ADDR_X each."""
    words = []
    for x, y, t, p in events:
        words += [0x8000 | (t >> 12) & 0xFFF, 0x6000 | t & 0xFFF, 0x0000 | y, 0x2000 | (p > 0) << 11 | x]
    return np.frombuffer(np.asarray(words, "<u2").tobytes(), np.uint8)


def _mono(events, time_base: int) -> np.ndarray:
    """event_array_msgs ``mono`` words for ``(x, y, t_ns, p)``: p << 63 | y << 48 | x << 32 | dt."""
    w = [(int(p > 0) << 63) | (y << 48) | (x << 32) | (t - time_base) for x, y, t, p in events]
    return np.frombuffer(np.asarray(w, "<u8").tobytes(), np.uint8)


def _packet(T, msgtype: str, t_ns: int, encoding: str, data: np.ndarray, time_base: int = 0, size=(H, W)):
    return T[msgtype](header=_header(T, t_ns), height=size[0], width=size[1], seq=0, time_base=time_base,
                      encoding=encoding, is_bigendian=False, events=data)


def _write(path: Path, messages, mcap: bool = True) -> None:
    """A ROS 2 bag (MCAP, or sqlite3) of ``(topic, msgtype, receive ns, message)``."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    ts = base_typestore()
    kw = {"version": 9, "storage_plugin": StoragePlugin.MCAP} if mcap else {"version": 8}
    with Writer(path, **kw) as w:
        conns = {}
        for topic, msgtype, t, msg in messages:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=ts)
            w.write(conns[topic], int(t), ts.serialize_cdr(msg, msgtype))


def _images(T, times, stamps=None):
    """rgb8 images (pixel value = index) on /cam/color/image_raw received at ``times``."""
    out = []
    for i, t in enumerate(times):
        img = np.full((H, W, 3), i % 250, np.uint8)
        out.append(("/cam/color/image_raw", "sensor_msgs/msg/Image", t, T["sensor_msgs/msg/Image"](
            header=_header(T, t if stamps is None else stamps[i]), height=H, width=W, encoding="rgb8",
            is_bigendian=0, step=3 * W, data=img.reshape(-1))))
    return out


def _mmds(*args):
    return subprocess.run([sys.executable, "-m", "mmds", *map(str, args)], capture_output=True, text=True,
                          timeout=120, env=dict(os.environ, COLUMNS="200"))


# ---- 1. events bounded by the sensor ------------------------------------------------------------
def test_events_off_the_sensor_are_dropped_counted_and_never_reach_the_sidecar(tmp_path):
    ts = base_typestore()
    T = ts.types
    rng = np.random.default_rng(0)
    sent, msgs = [], []
    for k in range(20):  # 20 evt3 packets, 50 ms apart, 12 events each (t in µs after the first)
        ev = [(int(rng.integers(0, W)), int(rng.integers(0, H)), 50_000 * k + 100 * i, i % 2) for i in range(12)]
        ev[3] = (W + k, ev[3][1], *ev[3][2:])  # x = width .. width + 19: off the sensor
        ev[7] = (ev[7][0], H + 2 * k, *ev[7][2:])  # y = height ..
        ev[9] = (W - 1, H - 1, *ev[9][2:])  # the last pixel: on it
        sent += ev
        t = T0 + 50_000_000 * k
        msgs.append(("/dvs/events", "event_camera_msgs/msg/EventPacket", t,
                     _packet(T, "event_camera_msgs/msg/EventPacket", t, "evt3", _evt3(ev))))
    _write(tmp_path / "bag", msgs)
    out = tmp_path / "ds"
    r = _mmds("import", tmp_path / "bag", "--fps", 20, "--out", out, "--json")
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["events_outside"] == 40 and summary["events"] == 200
    row = summary["streams"][0]
    assert (row["events"], row["events_outside"], row["events_dropped"]) == (200, 40, 40)
    meta = json.loads((out / "meta" / "mmds.json").read_text())
    assert meta["import"]["streams"][0]["events_outside"] == 40
    ev, _ = read_events(sidecar_path(out, "dvs", 0))
    on = [e for e in sent if e[0] < W and e[1] < H]
    assert len(ev) == len(on) == 200 and int(ev["x"].max()) == W - 1 and int(ev["y"].max()) == H - 1
    np.testing.assert_array_equal(ev["x"], [e[0] for e in on])  # the sensor's own events, in order
    np.testing.assert_array_equal(ev["t_ns"] - T0, [1000 * e[2] for e in on])
    cam = next(c for c in meta["spec"]["cameras"] if c["name"] == "dvs")
    assert (cam["height"], cam["width"]) == (H, W)


def _event_packets(T, n: int = 20, per: int = 12) -> list:
    """``n`` evt3 EventPacket messages on /dvs/events, 50 ms apart, every event on the sensor."""
    rng, msgs = np.random.default_rng(2), []
    for k in range(n):
        ev = [(int(rng.integers(0, W)), int(rng.integers(0, H)), 50_000 * k + 100 * i, i % 2) for i in range(per)]
        t = T0 + 50_000_000 * k
        msgs.append(("/dvs/events", "event_camera_msgs/msg/EventPacket", t,
                     _packet(T, "event_camera_msgs/msg/EventPacket", t, "evt3", _evt3(ev))))
    return msgs


def test_the_loader_refuses_sidecar_events_off_the_sensor_instead_of_wrapping_them(tmp_path):
    from mmds.datasets.cache import load_cache
    from mmds.datasets.loader import BatchLoader, LoaderConfig

    _write(tmp_path / "bag", _event_packets(base_typestore().types))
    out = tmp_path / "ds"
    import_bags(ImportConfig(bags=(str(tmp_path / "bag"),), out=str(out), fps=20))
    cfg = LoaderConfig(batch_size=4, frame_stack=1, kind="obs", pad=0)
    batch = BatchLoader(load_cache(out), cfg).sample()
    assert tuple(batch["obs"]["observation.events.dvs"].shape) == (4, 5, H, W)
    ev, fi = read_events(sidecar_path(out, "dvs", 0))
    frames = int(fi.max()) + 1
    ev["x"][5] = W  # one column past the edge: its flat index y * W + W is the next row's first pixel
    write_events(sidecar_path(out, "dvs", 0), [ev[fi == k] for k in range(frames)])
    shutil.rmtree(out / ".mmds" / "cache")  # rebuilt from the sidecar (its fingerprint does not cover it)
    loader = BatchLoader(load_cache(out), cfg)
    with pytest.raises(MmdsRuntimeError, match=r"observation.events.dvs: the event sidecar has events outside the "
                                               r"32x24 sensor \(x up to 32, y up to"):
        loader.frames(np.arange(frames))
    ev["x"][5] = 0
    write_events(sidecar_path(out, "dvs", 0), [ev[fi == k] for k in range(frames)] + [ev[:1]])  # one frame too many
    shutil.rmtree(out / ".mmds" / "cache")
    with pytest.raises(MmdsRuntimeError, match=r"has 241 events, meta/mmds.json declares 240"):
        BatchLoader(load_cache(out), cfg)


def test_event_arrays_without_a_size_take_the_cameras_and_a_corrupt_size_is_refused(tmp_path):
    ts = base_typestore()
    T = ts.types
    E, EA = T["dvs_msgs/msg/Event"], T["dvs_msgs/msg/EventArray"]
    roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    info = T["sensor_msgs/msg/CameraInfo"](header=_header(T, T0), height=H, width=W, distortion_model="plumb_bob",
                                           d=np.zeros(5), k=np.eye(3).ravel(), r=np.eye(3).ravel(), p=np.zeros(12),
                                           binning_x=0, binning_y=0, roi=roi)

    def bag(name, size):
        msgs = [("/dvs/camera_info", "sensor_msgs/msg/CameraInfo", T0, info)]
        for k in range(4):
            t = T0 + 10**8 * k
            ev = [E(x=x, y=y, ts=_header(T, t + i).stamp, polarity=True) for i, (x, y) in
                  enumerate([(0, 0), (W - 1, H - 1), (W, 0), (0, H), (65535, 65535)])]
            msgs.append(("/dvs/events", "dvs_msgs/msg/EventArray", t,
                         EA(header=_header(T, t), height=size[0], width=size[1], events=ev)))
        _write(tmp_path / name, msgs)
        return str(tmp_path / name)

    s = import_bags(ImportConfig(bags=(bag("nosize", (0, 0)),), out=str(tmp_path / "a"), fps=10))
    row = next(r for r in s["streams"] if r["topic"] == "/dvs/events")
    assert (s["events"], s["events_outside"], row["events_dropped"]) == (8, 12, 12)  # the camera_info's 32 x 24
    ev, _ = read_events(sidecar_path(tmp_path / "a", "dvs", 0))
    assert int(ev["x"].max()) == W - 1 and int(ev["y"].max()) == H - 1
    with pytest.raises(MmdsRuntimeError, match=r"topic /dvs/events: the event messages give a 100000x24 sensor .*"
                                               r"outside 1..8192 px a side"):
        import_bags(ImportConfig(bags=(bag("huge", (H, 100_000)),), out=str(tmp_path / "b"), fps=10))
    assert not (tmp_path / "b").exists()


# ---- 2. frame rate and frames per episode capped ------------------------------------------------
def test_images_one_nanosecond_apart_do_not_become_a_billion_frames_per_second(tmp_path):
    T = base_typestore().types
    times = [T0 + i for i in range(20)]  # 1 ns apart: a corrupt clock
    _write(tmp_path / "bag", _images(T, times))
    bag = str(tmp_path / "bag")
    with pytest.raises(MmdsRuntimeError, match=r"topic /cam/color/image_raw: its images arrive 1 ns apart \(median\), "
                                               r"1e\+09 frames/s, above the cap of 1000.*give --fps F"):
        import_bags(ImportConfig(bags=(bag,), out=str(tmp_path / "a")))
    assert not (tmp_path / "a").exists()
    with pytest.raises(MmdsError, match=r"--fps 1e\+06 is above the cap of 1000 frames/s.*--max-fps") as exc:
        import_bags(ImportConfig(bags=(bag,), out=str(tmp_path / "a"), fps=1e6))
    assert not isinstance(exc.value, MmdsRuntimeError)  # a bad option: exit 2
    with pytest.raises(MmdsRuntimeError, match="an episode of 20 frames .* more than the cap of 10"):
        import_bags(ImportConfig(bags=(bag,), out=str(tmp_path / "a"), fps=1e9, max_fps=1e9, max_frames=10))
    s = import_bags(ImportConfig(bags=(bag,), out=str(tmp_path / "a"), fps=30))
    assert (s["episodes"], s["frames"]) == (1, 1)  # 19 ns of images at 30 fps: one frame


def test_a_timestamp_in_2200_is_refused_in_one_line_before_any_frame_is_laid_out(tmp_path):
    T = base_typestore().types
    times = [T0 + 10**8 * i for i in range(10)]
    wild = 7_258_118_400 * 10**9  # 2200-01-01 00:00:00 UTC (past ROS 2's int32 stamps: the bag's receive clock)
    _write(tmp_path / "bag", _images(T, times[:6] + [wild] + times[7:], stamps=times))
    bag = str(tmp_path / "bag")
    tracemalloc.start()
    try:
        with pytest.raises(MmdsRuntimeError) as exc:
            import_bags(ImportConfig(bags=(bag,), out=str(tmp_path / "a"), fps=10, time="receive"))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    msg, n = str(exc.value), (wild - T0) // 10**8 + 1
    assert "\n" not in msg and f"an episode of {n:,} frames" in msg and "more than the cap of 1,000,000" in msg
    assert "topic /cam/color/image_raw jumps" in msg and "to 2200-01-01 00:00:00" in msg
    assert "--split gap" in msg and "--time header" in msg and "--max-frames" in msg
    assert peak < 200 * 2**20 and not (tmp_path / "a").exists()  # 5.6e10 frame times would be 445 GB
    s = import_bags(ImportConfig(bags=(bag,), out=str(tmp_path / "a"), fps=10))  # header stamps: fine
    assert (s["episodes"], s["frames"]) == (1, 10)


# ---- 3. streaming: compact columns, slices, row groups -------------------------------------------
def test_column_joins_pieces_like_concatenate():
    c = Column(np.int64, chunk=4)
    for i in range(10):
        c.append(i)
    c.extend(np.arange(10, 13))
    c.append(13)
    assert len(c) == 14 and c.finish().tolist() == list(range(14)) and len(c) == 0
    rows = Column(np.float64, width=2, chunk=3)
    for i in range(5):
        rows.append([i, -i])
    np.testing.assert_array_equal(rows.finish(), np.stack([np.arange(5), -np.arange(5)], 1))
    ev = Column(EVENT_DTYPE)
    parts = [np.zeros(n, EVENT_DTYPE) for n in (3, 0, 5)]
    for i, p in enumerate(parts):
        p["t_ns"] = i
        ev.extend(p)
    np.testing.assert_array_equal(ev.finish(), np.concatenate(parts))


def test_a_large_event_stream_imports_within_three_times_its_decoded_size(tmp_path):
    T = base_typestore().types
    n_msgs, per = 40, 25_000  # one million libcaer events, 13 MB decoded
    rng = np.random.default_rng(1)
    msgs = []
    for k in range(n_msgs):
        t = T0 + 10**7 * k
        x, y, p = rng.integers(0, W, per), rng.integers(0, H, per), rng.integers(0, 2, per)
        rec = np.empty((per, 2), "<u4")  # (valid | p << 1 | y << 2 | x << 17, µs after time_base)
        rec[:, 0], rec[:, 1] = 1 | p << 1 | y << 2 | x << 17, np.sort(rng.integers(0, 10_000, per))
        msgs.append(("/ev/events", "event_camera_msgs/msg/EventPacket", t, _packet(
            T, "event_camera_msgs/msg/EventPacket", t, "libcaer", np.frombuffer(rec.tobytes(), np.uint8),
            time_base=t)))
    _write(tmp_path / "big", msgs)
    _write(tmp_path / "small", msgs[:2])
    import_bags(ImportConfig(bags=(str(tmp_path / "small"),), out=str(tmp_path / "warm"), fps=50))  # lazy imports
    tracemalloc.start()
    try:
        base = tracemalloc.get_traced_memory()[0]
        s = import_bags(ImportConfig(bags=(str(tmp_path / "big"),), out=str(tmp_path / "ds"), fps=50))
        peak = tracemalloc.get_traced_memory()[1] - base
    finally:
        tracemalloc.stop()
    decoded = n_msgs * per * EVENT_DTYPE.itemsize
    assert s["events"] == n_msgs * per
    assert peak < 3 * decoded, f"import peak {peak / 2**20:.0f} MiB for {decoded / 2**20:.0f} MiB of events"
    import pyarrow.parquet as pq

    side = pq.ParquetFile(sidecar_path(tmp_path / "ds", "ev", 0))
    assert side.metadata.num_rows == n_msgs * per and side.metadata.num_row_groups > 1  # written in row groups


# ---- 4. event_array_msgs/EventArray ---------------------------------------------------------------
def test_event_array_msgs_mono_and_evt3_import_like_event_packets(tmp_path):
    ts = base_typestore()
    T = ts.types
    EA = "event_array_msgs/msg/EventArray"
    sensor_t0 = 5_000_000_000  # the packets' time base: sensor ns, not bag time
    sent, msgs = [], []
    for k in range(5):
        base = sensor_t0 + 10**8 * k
        ev = [(i * 3 % W, i % H, base + 1000 * i, i % 2) for i in range(8)] + [(W + 4, 1, base + 9000, 1)]
        sent += ev
        msgs.append(("/prophesee/events", EA, T0 + 10**8 * k + 777, _packet(
            T, EA, T0 + 10**8 * k + 777, "mono", _mono(ev, base), time_base=base)))
    _write(tmp_path / "mono", msgs, mcap=False)  # ROS 2 sqlite3, as recorded: then its definition removed
    db = sqlite3.connect(next((tmp_path / "mono").glob("*.db3")))
    db.execute("delete from message_definitions")
    db.commit()
    db.close()
    s = import_bags(ImportConfig(bags=(str(tmp_path / "mono"),), out=str(tmp_path / "a"), fps=10))
    assert s["map"]["streams"]["/prophesee/events"]["stream"] == "events.prophesee"
    assert (s["events"], s["events_outside"]) == (40, 5)
    ev, _ = read_events(sidecar_path(tmp_path / "a", "prophesee", 0))
    on = [e for e in sent if e[0] < W]
    np.testing.assert_array_equal(ev["x"], [e[0] for e in on])
    np.testing.assert_array_equal(ev["y"], [e[1] for e in on])
    np.testing.assert_array_equal(ev["p"], [1 if e[3] else -1 for e in on])
    # sensor time placed at the first packet's stamp: t = stamp_0 + (time_base + dt - time_base_0)
    np.testing.assert_array_equal(ev["t_ns"], [T0 + 777 + e[2] - sensor_t0 for e in on])
    # evt3 in an EventArray: the EventPacket decoder
    evt = [(x, 5, 10 * x, 1) for x in range(W + 3)]
    _write(tmp_path / "evt3", [("/ev/events", EA, T0, _packet(T, EA, T0, "evt3", _evt3(evt)))])
    s = import_bags(ImportConfig(bags=(str(tmp_path / "evt3"),), out=str(tmp_path / "b"), fps=100))
    ev, _ = read_events(sidecar_path(tmp_path / "b", "ev", 0))
    assert (s["events"], s["events_outside"]) == (W, 3) and ev["x"].tolist() == list(range(W))
    # trigger packets hold no pixels: refused by name, or left out
    _write(tmp_path / "trig", [("/ev/trigger", EA, T0, _packet(T, EA, T0, "trigger", _mono([], 0)))] +
           _images(T, [T0, T0 + 10**8]))
    with pytest.raises(MmdsError, match=r"topic /ev/trigger: event encoding 'trigger' is not supported "
                                        r"\(supported: evt3, mono\); use --skip-unknown"):
        import_bags(ImportConfig(bags=(str(tmp_path / "trig"),), out=str(tmp_path / "c"), fps=10))
    s = import_bags(ImportConfig(bags=(str(tmp_path / "trig"),), out=str(tmp_path / "c"), fps=10,
                                 skip_unknown=True))
    assert [k["topic"] for k in s["skipped"]] == ["/ev/trigger"]
