"""sensor_msgs/PointCloud2 decoding: the shared real bag, every field layout, and hostile messages."""

import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from mmds.errors import MmdsRuntimeError
from mmds.rosimport.pointcloud import MAX_POINTS, pointcloud2
from mmds_testutil import find_testdata

BAG = find_testdata() / "sensor_msgs_ros2_mcap"
TS = get_typestore(Stores.ROS2_HUMBLE)
PointCloud2, PointField = TS.types["sensor_msgs/msg/PointCloud2"], TS.types["sensor_msgs/msg/PointField"]
Header, Time = TS.types["std_msgs/msg/Header"], TS.types["builtin_interfaces/msg/Time"]


def _cloud(points: np.ndarray, layout: list[tuple[str, str]], big: bool = False, height: int = 1, pad: int = 0,
           over: dict | None = None) -> object:
    """A PointCloud2 of ``points`` (rows of values in ``layout`` order; kinds as NumPy codes), ``pad`` bytes
    after each row; ``over`` replaces message fields (hostile cases)."""
    codes = {"i1": 1, "u1": 2, "i2": 3, "u2": 4, "i4": 5, "u4": 6, "f4": 7, "f8": 8}
    order = ">" if big else "<"
    dt = np.dtype([(n, order + k) for n, k in layout] + [("_gap", "u1", 3)])  # 3 unused bytes a point
    arr = np.zeros(len(points), dt)
    for i, (n, _) in enumerate(layout):
        arr[n] = points[:, i]
    width = len(points) // height
    rows = arr.tobytes()
    row = width * dt.itemsize
    data = b"".join(rows[r * row:(r + 1) * row] + b"\xee" * pad for r in range(height))
    pf = [PointField(name=n, offset=dt.fields[n][1], datatype=codes[k], count=1) for n, k in layout]
    msg = dict(header=Header(stamp=Time(sec=1, nanosec=0), frame_id="lidar"), height=height, width=width, fields=pf,
               is_bigendian=big, point_step=dt.itemsize, row_step=row + pad, data=np.frombuffer(data, np.uint8),
               is_dense=False) | (over or {})
    return PointCloud2(**msg)


def test_the_shared_bag_point_clouds():
    with AnyReader([BAG]) as reader:
        conns = [c for c in reader.connections if c.msgtype == "sensor_msgs/msg/PointCloud2"]
        assert conns
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            pts, n = pointcloud2(conn.topic, msg)
            want = np.frombuffer(bytes(msg.data), "<f4").reshape(-1, 3)
            assert n == 3 and pts.shape == (3, 4) and pts.dtype == np.float32
            np.testing.assert_array_equal(pts[:, :3], want)
            assert (pts[:, 3] == 0).all()  # no intensity field


@pytest.mark.parametrize("big", [False, True])
@pytest.mark.parametrize(("xyz", "inten"), [("f4", "f4"), ("f8", "u2"), ("f4", None), ("f8", "u1")])
def test_any_layout_endianness_and_organised_rows(xyz, inten, big):
    rng = np.random.default_rng(0)
    pts = np.round(rng.uniform(-50, 50, (24, 4)), 2)
    pts[:, 3] = rng.integers(0, 200, 24)
    fields = [("intensity", inten)] if inten else []  # intensity first: offsets are not the usual ones
    fields += [("z", xyz), ("x", xyz), ("y", xyz)]
    cols = ([3] if inten else []) + [2, 0, 1]
    got, n = pointcloud2("/cloud", _cloud(pts[:, cols], fields, big=big, height=4, pad=5))
    assert n == 24
    np.testing.assert_allclose(got[:, :3], pts[:, :3], rtol=1e-6)
    np.testing.assert_array_equal(got[:, 3], pts[:, 3] if inten else 0)


def test_no_return_points_are_dropped():
    pts = np.array([[1.0, 2.0, 3.0], [np.nan, np.nan, np.nan], [4.0, np.inf, 0.0], [0.5, 0.5, 0.5]])
    got, n = pointcloud2("/cloud", _cloud(pts, [("x", "f4"), ("y", "f4"), ("z", "f4")], height=2))
    assert n == 4 and got[:, :3].tolist() == [[1.0, 2.0, 3.0], [0.5, 0.5, 0.5]]


@pytest.mark.parametrize(("over", "match"), [
    ({"height": 100_000, "width": 100_000}, f"at most {MAX_POINTS}"),
    ({"width": 10**6}, "row_step"),
    ({"height": 9}, "data holds"),
    ({"point_step": 0}, "point_step 0"),
    ({"point_step": 8}, "does not fit a point of 8 bytes"),
    ({"fields": []}, "has no field 'x'"),
])
def test_hostile_messages_are_one_line(over, match):
    msg = _cloud(np.zeros((4, 3)), [("x", "f4"), ("y", "f4"), ("z", "f4")], height=2, over=over)
    with pytest.raises(MmdsRuntimeError, match=match) as e:
        pointcloud2("/cloud", msg)
    assert "topic /cloud" in str(e.value) and "\n" not in str(e.value)


def test_bad_fields_are_one_line():
    base = _cloud(np.zeros((2, 3)), [("x", "f4"), ("y", "f4"), ("z", "f4")])
    for fields, match in (
            ([PointField(name="x", offset=0, datatype=9, count=1)], "datatype 9"),
            ([PointField(name="x", offset=0, datatype=7, count=1)] * 2, "two fields named 'x'"),
            ([PointField(name="x", offset=0, datatype=7, count=3)], "count 3"),
            ([PointField(name="x", offset=0, datatype=5, count=1), PointField(name="y", offset=4, datatype=7, count=1),
              PointField(name="z", offset=8, datatype=7, count=1)], "FLOAT32 or FLOAT64")):
        msg = PointCloud2(**{**{k: getattr(base, k) for k in ("header", "height", "width", "is_bigendian",
                                                                 "point_step", "row_step", "data", "is_dense")},
                             "fields": fields})
        with pytest.raises(MmdsRuntimeError, match=match):
            pointcloud2("/cloud", msg)
