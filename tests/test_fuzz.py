"""Fuzzing every reader of untrusted bytes (issue 22): MCAP, ROS 1 bags, ROS 2 sqlite3 bags and their
metadata.yaml, import maps, config and sweep YAML, a dataset's meta/mmds.json and meta/info.json, its
events sidecar, and a store's manifest. Each target starts from a real, valid input (a bag from
../shared/testdata or written here with rosbags, a dataset recorded with `mmds collect`, a published
store) and mutates it with hypothesis; tests/fuzz_harness.py checks the outcome (one line or exit 0,
bounded memory and file sizes, nothing touched outside the output folder).

The normal suite runs a few derandomised inputs per target (under a minute in all); the long mode is
``MMDS_FUZZ_SECONDS=600 MMDS_FUZZ_REPORT=fuzz.json pytest -p no:xdist tests/test_fuzz.py``
(docs/datasets.md "Fuzzing" gives what it ran and found)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import strategies as st

from fuzz_harness import Workspace, fuzz, mutated_bytes, mutated_json, run_cli, values
from mmds_testutil import find_testdata

pytestmark = pytest.mark.filterwarnings("ignore")
H, W = 16, 16
T0 = 1_700_000_000 * 10**9  # ns


# ---- seed inputs ---------------------------------------------------------------------------------
def _messages(ts, n: int = 6):
    """(topic, msgtype, ns, message): rgb8 images at 10 Hz and a JointState at 20 Hz."""
    T = ts.types
    out = []
    for i in range(n):
        t = T0 + i * 100_000_000
        s, ns = divmod(t, 10**9)
        hdr = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=s, nanosec=ns), frame_id="cam")
        img = np.full((H, W, 3), 20 * i, np.uint8).reshape(-1)
        out.append(("/cam/image", "sensor_msgs/msg/Image", t, T["sensor_msgs/msg/Image"](
            header=hdr, height=H, width=W, encoding="rgb8", is_bigendian=0, step=3 * W, data=img)))
        for k in range(2):
            out.append(("/joints", "sensor_msgs/msg/JointState", t + k * 50_000_000, T["sensor_msgs/msg/JointState"](
                header=hdr, name=["a", "b"], position=np.array([0.1 * i, -0.2], float), velocity=np.zeros(2),
                effort=np.zeros(0))))
    return out


def _ros2_bag(path: Path) -> Path:
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    with Writer(path, version=8) as w:
        conns = {}
        for topic, msgtype, t, msg in _messages(ts):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=ts)
            w.write(conns[topic], t, ts.serialize_cdr(msg, msgtype))
    return path


def _ros1_bag(path: Path) -> Path:
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    with Writer(path) as w:
        conns = {}
        for topic, msgtype, t, msg in _messages(get_typestore(Stores.ROS2_HUMBLE)):
            m = ts.types[msgtype]
            if msgtype.endswith("Image"):
                msg = m(header=ts.types["std_msgs/msg/Header"](seq=0, stamp=msg.header.stamp, frame_id="cam"),
                        height=H, width=W, encoding="rgb8", is_bigendian=0, step=3 * W, data=msg.data)
            else:
                msg = m(header=ts.types["std_msgs/msg/Header"](seq=0, stamp=msg.header.stamp, frame_id="cam"),
                        name=["a", "b"], position=msg.position, velocity=msg.velocity, effort=msg.effort)
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msgtype, typestore=ts)
            w.write(conns[topic], t, ts.serialize_ros1(msg, msgtype))
    return path


@pytest.fixture(scope="module")
def seeds(tmp_path_factory):
    """The valid inputs every target mutates: bags, a recorded dataset with events, a store."""
    from mmds.record import CollectConfig, collect

    root = tmp_path_factory.mktemp("seeds")
    d = root / "dataset"
    collect(CollectConfig(out=str(d), episodes=1, max_steps=4, size=16, modalities=("rgb", "events", "state")))
    ros2 = _ros2_bag(root / "ros2")
    ws = Workspace(root / "prep")
    assert run_cli(["import", str(ros2), "--inspect", "--map", str(root / "map.yaml")], ws.root, ws.tmp).code == 0
    assert run_cli(["publish", str(d), str(root / "store"), "--no-validate"], ws.root, ws.tmp).code == 0
    return {"root": root, "dataset": d, "ros2": ros2, "ros1": _ros1_bag(root / "tiny.bag"),
            "map": yaml.safe_load((root / "map.yaml").read_text()), "store": root / "store",
            "mcap": find_testdata() / "sensor_msgs_ros2_mcap" / "test_bag_mcap.mcap",
            "talker": find_testdata() / "talker_ros2_mcap" / "talker.mcap"}


@pytest.fixture
def ws(tmp_path):
    return Workspace(tmp_path / "work")


def _copy(src: Path, dst: Path) -> Path:
    shutil.rmtree(dst, ignore_errors=True)
    if dst.exists():
        dst.unlink()
    (shutil.copytree if src.is_dir() else shutil.copyfile)(src, dst)
    return dst


def _dump(doc) -> str:
    return json.dumps(doc, allow_nan=True, default=str)


# ---- bags ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["mcap", "talker", "ros1"])
def test_fuzz_bag_files(seeds, ws, name):
    data = Path(seeds[name]).read_bytes()
    suffix = ".bag" if name == "ros1" else ".mcap"

    def body(blob):
        bag = ws.inp / f"x{suffix}"
        bag.write_bytes(blob)
        ws.run(f"bag:{name}", ["import", bag, "--out", ws.out / "d"])

    fuzz(f"bag:{name}", mutated_bytes(data, keep=13 if name == "ros1" else 8), body, examples=30)


def test_fuzz_ros2_sqlite_bag(seeds, ws):
    src = seeds["ros2"]
    db = next(src.glob("*.db3"))
    meta = yaml.safe_load((src / "metadata.yaml").read_text())

    def body(case):
        which, blob = case
        bag = _copy(src, ws.inp / "bag")
        if which == "db3":
            (bag / db.name).write_bytes(blob)
        else:
            (bag / "metadata.yaml").write_text(yaml.safe_dump(blob))
        ws.run("bag:ros2-db3", ["import", bag, "--out", ws.out / "d"])

    fuzz("bag:ros2-db3", st.one_of(st.tuples(st.just("db3"), mutated_bytes(db.read_bytes(), keep=100)),
                                   st.tuples(st.just("yaml"), mutated_json(meta))), body)


def test_fuzz_import_map(seeds, ws):
    bag = _copy(seeds["ros2"], ws.inp / "bag")

    def body(doc):
        (ws.inp / "map.yaml").write_text(yaml.safe_dump(doc))
        ws.run("map", ["import", bag, "--map", ws.inp / "map.yaml", "--out", ws.out / "d"])

    fuzz("map", mutated_json(seeds["map"]), body)


# ---- configs from users --------------------------------------------------------------------------
CONFIG = {"env": "dmc:cheetah-run", "algo": "sac", "seeds": 2, "eval_episodes": 3, "size": 84,
          "protocol": "drq", "option": ["batch_size=64"], "conditions": ["clean"]}
SWEEP = {"out": "sweep", "seeds": 2, "defaults": {"env": "dmc:cartpole-balance", "size": 64, "frames": "10k",
                                                  "options": {"batch_size": 64}},
         "datasets": {"d": {"env": "dmc:cartpole-balance", "episodes": 2, "max_steps": 10,
                            "modalities": ["rgb", "state"]}},
         "pretrain": {"p": {"method": "a2c", "data": "dataset:d", "encoder": "sagan", "steps": 10}},
         "runs": {"state": {"encoder": "state"}, "p": {"encoder": "pretrain:p", "mode": "frozen"}}}


def test_fuzz_config_and_sweep_yaml(ws):
    def body(case):
        which, doc = case
        f = ws.inp / "file.yaml"
        f.write_text(yaml.safe_dump(doc) if not isinstance(doc, str) else doc)
        if which == "config":  # --frames 0: every config is read and checked, none trains
            ws.run("config", ["eval", "--config", f, "--frames", "0", "--out", ws.out / "run"])
        else:
            ws.run("sweep", ["sweep", f, "--dry-run", "--out", ws.out / "s"])

    fuzz("config", st.one_of(st.tuples(st.just("config"), mutated_json(CONFIG)),
                             st.tuples(st.just("sweep"), mutated_json(SWEEP)),
                             st.tuples(st.sampled_from(["config", "sweep"]), values)), body)


# ---- datasets ------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["meta/mmds.json", "meta/info.json"])
def test_fuzz_dataset_metadata(seeds, ws, name):
    doc = json.loads((seeds["dataset"] / name).read_text())

    def body(case):
        text, command = case
        d = _copy(seeds["dataset"], ws.inp / "d")
        (d / name).write_text(text)
        ws.run(f"dataset:{name}", [command, d], may_change=("d/.mmds",))

    texts = st.one_of(mutated_json(doc).map(_dump), mutated_bytes(_dump(doc).encode(), hot=256).map(
        lambda b: b.decode("utf-8", "replace")))
    fuzz(f"dataset:{name}", st.tuples(texts, st.sampled_from(["validate", "info", "cache"])), body)


def test_fuzz_events_sidecar(seeds, ws):
    import pyarrow as pa
    import pyarrow.parquet as pq

    side = next((seeds["dataset"] / "events").rglob("*.parquet"))
    rel = side.relative_to(seeds["dataset"])
    table = pq.read_table(side)
    edges = st.sampled_from([0, -1, 1, 2**15 - 1, 2**31 - 1, -(2**31), 10**7])

    @st.composite
    def hostile(draw):
        if draw(st.booleans()):
            return ("bytes", draw(mutated_bytes(side.read_bytes(), hot=1024, keep=4)))
        cols = {c: table.column(c).to_numpy().copy() for c in table.column_names}
        for _ in range(draw(st.integers(1, 3))):
            c = draw(st.sampled_from(sorted(cols)))
            if len(cols[c]):
                i = draw(st.integers(0, len(cols[c]) - 1))
                cols[c][i] = np.array(draw(edges)).astype(cols[c].dtype)
        if draw(st.booleans()):  # rows repeated: more events than declared
            k = draw(st.integers(2, 50))
            cols = {c: np.tile(v, k) for c, v in cols.items()}
        return ("table", pa.table(cols, schema=table.schema))

    def body(case):
        kind, v = case
        d = _copy(seeds["dataset"], ws.inp / "d")
        if kind == "bytes":
            (d / rel).write_bytes(v)
        else:
            pq.write_table(v, d / rel)
        ws.run("sidecar", [draw_cmd, d], may_change=("d/.mmds",))

    for draw_cmd in ("validate", "cache"):  # cache decodes the videos too: fewer inputs
        fuzz("sidecar", hostile(), body, examples=12 if draw_cmd == "validate" else 5)


# ---- stores --------------------------------------------------------------------------------------
def test_fuzz_manifest(seeds, ws):
    store_src = seeds["store"]
    manifests = sorted(p for p in store_src.rglob("*.json") if "objects" not in p.parts)
    assert manifests, "publish wrote no manifest"
    rel = manifests[0].relative_to(store_src)
    doc = json.loads(manifests[0].read_text())

    def body(text):
        store = _copy(store_src, ws.inp / "store")
        (store / rel).write_text(text)
        ws.run("manifest", ["pull", store, ws.out / "d"])

    fuzz("manifest", st.one_of(mutated_json(doc).map(_dump),
                               mutated_bytes(_dump(doc).encode(), hot=512).map(lambda b: b.decode("utf-8", "replace"))),
         body)


@pytest.mark.parametrize("value", ["inf", "nan", "-inf", "1e400"])
def test_frames_that_are_not_counts_are_one_line(ws, value):
    o = ws.run("frames", ["eval", "--encoder", "scratch", "--frames", value, "--out", ws.out / "r"])
    assert o.code == 2 and "--frames" in o.stderr, o.stderr


# ---- what the long mode found (docs/datasets.md "Fuzzing"), kept as plain cases -----------------
def test_a_yaml_file_with_a_control_character_is_one_line(ws):
    f = ws.inp / "file.yaml"
    f.write_text("\x1f")
    o = ws.run("found", ["sweep", f, "--dry-run", "--out", ws.out / "s"])
    assert o.code == 2 and "not valid YAML" in o.stderr, o.stderr


@pytest.mark.parametrize("value", [None, "3", -1, 2.5])
def test_an_info_json_total_that_is_not_a_count_is_reported(seeds, ws, value):
    d = _copy(seeds["dataset"], ws.inp / "d")
    info = json.loads((d / "meta" / "info.json").read_text())
    info["total_episodes"] = value
    (d / "meta" / "info.json").write_text(json.dumps(info))
    o = ws.run("found", ["validate", d], may_change=("d/.mmds",))
    assert o.code == 1 and "total_episodes" in o.stdout + o.stderr, o.stdout + o.stderr
