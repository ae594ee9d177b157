"""Untrusted datasets (issue 22): a dataset folder from someone else never reaches outside itself, never
sizes an allocation from an unchecked declaration, and every command that reads it (info, validate,
view, cache) answers a hostile one in one ``error:`` line (validate: a report), never a traceback."""

from __future__ import annotations

import json
import shutil
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from mmds.datasets import untrusted as U
from mmds.errors import MmdsError

VID = "videos/observation.images.fixed/chunk-000/file-000.mp4"
SIDE = "events/fixed/episode-000000.parquet"


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    """2 episodes x 6 frames, 16x16 RGB, depth, events and state, LeRobot + MCAP."""
    from mmds.record import CollectConfig, collect

    root = tmp_path_factory.mktemp("ud") / "d"
    collect(CollectConfig(out=str(root), episodes=2, max_steps=6, size=16, env="dmc:cartpole-balance",
                          modalities=("rgb", "depth", "events", "state"), format=("lerobot", "mcap")))
    return root


def _copy(ds: Path, tmp_path: Path) -> Path:
    root = tmp_path / "copy"
    shutil.copytree(ds, root, symlinks=True, ignore=shutil.ignore_patterns(".mmds"))
    return root


def _cli(capsys, *args) -> tuple[int, str, str]:
    from mmds.cli import main

    old, sys.argv = sys.argv, ["mmds", *map(str, args)]
    try:
        main()
        code = 0
    except SystemExit as exc:
        code = exc.code or 0
    finally:
        sys.argv = old
    cap = capsys.readouterr()
    return code, cap.err, cap.out


def _edit_json(root: Path, name: str, edit) -> None:
    p = root / "meta" / name
    data = json.loads(p.read_text())
    edit(data)
    p.write_text(json.dumps(data))


def _refused(capsys, root: Path, match: str, commands=("info", "validate", "view", "cache")) -> None:
    """Each command refuses in one ``error:`` line naming ``match`` (validate: lists it, exit 1)."""
    for cmd in commands:
        code, err, out = _cli(capsys, cmd, root, *(["--episode", "0"] if cmd == "view" else []))
        text = out + err
        assert code == 1, (cmd, code, text[-3000:])
        assert "Traceback" not in text and "unexpected" not in text and "please report" not in text, (cmd, text)
        if cmd == "validate":
            assert "invalid" in out and match in out, (cmd, out)
        else:
            assert err.startswith("error: ") and len(err.strip().splitlines()) == 1 and match in err, (cmd, err)


def _mmds_text(root: Path, text: bytes) -> None:
    (root / "meta" / "mmds.json").write_bytes(text)


def _ep(field, value):
    def edit(m):
        m["episodes"][0][field] = value
    return edit


# ---- meta/mmds.json -----------------------------------------------------------------------------
@pytest.mark.parametrize("text,match", [
    (b"\x00\xffnot json", "mmds.json: not readable JSON"),
    (b"[" * 100_000 + b"]" * 100_000, "mmds.json: not readable JSON"),
    (b"[1, 2]", "mmds.json"),
    (b'{"format": "mmds-dataset/1", "spec": {"fps": NaN}}', "NaN is not JSON"),
])
def test_garbage_mmds_json_is_one_line(ds, tmp_path, capsys, text, match):
    root = _copy(ds, tmp_path)
    _mmds_text(root, text)
    _refused(capsys, root, match)


@pytest.mark.parametrize("edit,match", [
    (lambda m: m.update(episodes="x"), "episodes"),
    (_ep("frames", "6"), "frames"),
    (_ep("events", {"fixed": "13"}), "events"),
    (lambda m: m["spec"]["cameras"][0].update(height=10**6), "spec.cameras[0].height"),
    (lambda m: m["spec"]["streams"][2].update(shape=[5, 100_000, 100_000]), "spec.streams[2].shape"),
    (lambda m: m["spec"]["streams"][1]["normaliser"].update(max=0), "spec.streams[1].normaliser.max"),
    (lambda m: m["spec"]["streams"][1]["normaliser"].update(max=-1.0), "spec.streams[1].normaliser.max"),
    (lambda m: m["spec"].update(condition="x"), "spec.condition"),
    (lambda m: m["spec"]["streams"][0].update(unit=None), "spec.streams[0].unit"),
])
def test_mistyped_or_unbounded_mmds_json_is_one_line(ds, tmp_path, capsys, edit, match):
    root = _copy(ds, tmp_path)
    _edit_json(root, "mmds.json", edit)
    _refused(capsys, root, match)


def test_an_episode_past_the_lerobot_end_is_reported(ds, tmp_path, capsys):
    root = _copy(ds, tmp_path)
    _edit_json(root, "mmds.json", lambda m: m["episodes"].append(dict(m["episodes"][1], episode_index=2)))
    (root / "events/fixed/episode-000002.parquet").write_bytes((root / SIDE.replace("0.p", "1.p")).read_bytes())
    (root / "mcap/episode-000002.mcap").write_bytes((root / "mcap/episode-000001.mcap").read_bytes())
    _refused(capsys, root, "lists 3 episodes", ("cache",))
    _refused(capsys, root, "LeRobot has 2 episodes", ("validate",))
    code, err, _ = _cli(capsys, "view", root, "--episode", "2")
    assert code == 1 and err.startswith("error: ") and "episode 2 has 0 LeRobot frames" in err, err


def test_mmds_json_is_strict_json_with_non_finite_values_as_null(ds):
    data = U.strict_json(ds / "meta" / "mmds.json")  # a noise-free sensor's full_well was a bare Infinity
    assert data["spec"]["condition"]["rgb"]["full_well"] is None
    assert U.json_bytes({"a": float("nan"), "b": [float("-inf"), 1.5]}) == b'{\n  "a": null,\n  "b": [\n    null,\n' \
        b'    1.5\n  ]\n}'


# ---- meta/info.json: paths and shapes -----------------------------------------------------------
def _outside(root: Path, tmp_path: Path) -> Path:
    """A copy of the dataset's videos outside it (what a hostile template points at)."""
    victim = tmp_path / "elsewhere"
    shutil.copytree(root / "videos", victim / "videos")
    return victim


@pytest.mark.parametrize("how", ["absolute", "dotdot", "link", "data_path", "field"])
def test_paths_from_info_json_stay_inside_the_dataset(ds, tmp_path, capsys, how):
    root = _copy(ds, tmp_path)
    victim = _outside(root, tmp_path)
    tpl = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    if how == "absolute":
        _edit_json(root, "info.json", lambda i: i.update(video_path=str(victim / tpl)))
    elif how == "dotdot":
        _edit_json(root, "info.json", lambda i: i.update(video_path="../elsewhere/" + tpl))
    elif how == "link":
        (root / VID).unlink()
        (root / VID).symlink_to(victim / VID)
    elif how == "data_path":
        _edit_json(root, "info.json", lambda i: i.update(data_path="/etc/{chunk_index}.parquet"))
    else:
        _edit_json(root, "info.json", lambda i: i.update(video_path="{video_key.__class__}/x.mp4"))
    match = {"link": "resolves outside the dataset", "data_path": "data_path", "field": "video_path"}.get(how,
                                                                                                       "video_path")
    _refused(capsys, root, match, ("validate", "view", "cache"))


@pytest.mark.parametrize("edit,match", [
    (lambda i: i["features"]["observation.images.fixed"].update(shape=[100_000, 100_000, 3]),
     "features.observation.images.fixed.shape"),
    (lambda i: i["features"]["observation.images.fixed_depth"]["info"].update({"video.depth_max": 0.0}),
     "video.depth_max"),
    (lambda i: i.update(fps="12"), "fps"),
])
def test_unbounded_info_json_is_refused(ds, tmp_path, capsys, edit, match):
    root = _copy(ds, tmp_path)
    _edit_json(root, "info.json", edit)
    _refused(capsys, root, match, ("validate", "view", "cache"))


def test_the_fingerprint_covers_every_file_the_cache_reads(ds, tmp_path):
    import os

    from mmds.datasets.cache import fingerprint

    root = _copy(ds, tmp_path)
    (root / "media").mkdir()
    os.replace(root / "videos", root / "media" / "videos")  # a template may place videos anywhere inside
    _edit_json(root, "info.json", lambda i: i.update(video_path="media/" + i["video_path"]))
    for rel in ("media/" + VID, SIDE):
        before = fingerprint(root)
        os.utime(root / rel, ns=(1, 1))
        assert fingerprint(root) != before, rel


# ---- videos: streamed and checked frame by frame ------------------------------------------------
def _mp4(path: Path, frames: int, side: int) -> None:
    import av

    with av.open(str(path), "w") as c:
        st = c.add_stream("libx264", rate=12)
        st.width = st.height = side
        st.pix_fmt = "yuv420p"
        img = np.full((side, side, 3), 80, np.uint8)
        for _ in range(frames):
            for p in st.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                c.mux(p)
        for p in st.encode():
            c.mux(p)


def _declare_side(root: Path, side: int) -> None:
    def edit(i):
        ft = i["features"]["observation.images.fixed"]
        ft["shape"] = [side, side, 3]
        ft["info"].update({"video.height": side, "video.width": side})
    _edit_json(root, "info.json", edit)


def test_a_video_with_more_frames_than_declared_is_refused_while_streaming(ds, tmp_path, capsys):
    from mmds.datasets.cache import build_cache

    root = _copy(ds, tmp_path)
    _declare_side(root, 64)
    for name in ("file-000.mp4", "file-001.mp4"):
        _mp4(root / VID.replace("file-000.mp4", name), 300, 64)  # episodes declare 6 frames each
    assert (root / VID).stat().st_size < 40_000
    tracemalloc.start()
    with pytest.raises(MmdsError, match=r"file-000.mp4: holds more than 8 frames, its episodes declare 6"):
        build_cache(root)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 2 * 2**20, peak  # decoding all 300 frames first held 300 x 12 KiB = 3.5 MiB of arrays
    _refused(capsys, root, "has 300 frames, its episodes declare 6", ("validate",))


def test_a_video_of_larger_frames_than_declared_is_refused_at_its_first_frame(ds, tmp_path, capsys):
    root = _copy(ds, tmp_path)
    _mp4(root / VID, 6, 256)
    _refused(capsys, root, "frame 0 is 256x256 px, meta/info.json declares 16x16", ("cache",))
    _refused(capsys, root, "is 256x256 px, meta/info.json declares 16x16", ("validate",))


def test_lerobot_metadata_that_lerobot_dataset_loads_is_checked(ds, tmp_path, capsys):
    """validate reads without LeRobotDataset, so it checks the files LeRobotDataset would load itself."""
    root = _copy(ds, tmp_path)
    (root / "meta" / "stats.json").write_text("{not json")
    _refused(capsys, root, "stats.json: not readable JSON", ("validate",))
    root = _copy(ds, tmp_path / "b")
    (root / "meta" / "tasks.parquet").unlink()
    _refused(capsys, root, "LeRobot dataset does not read: the dataset has no meta/tasks.parquet", ("validate",))


def test_a_garbage_mp4_is_reported(ds, tmp_path, capsys):
    root = _copy(ds, tmp_path)
    (root / VID).write_bytes(np.random.default_rng(0).bytes(4000))
    _refused(capsys, root, "not a readable video", ("cache",))
    _refused(capsys, root, "is unreadable", ("validate",))
    _refused(capsys, root, "not a readable video", ("view",))


# ---- the event sidecar --------------------------------------------------------------------------
def _sidecar(root: Path, edit) -> None:
    import pyarrow as pa

    from mmds.datasets.sidecar import SCHEMA

    for rel in (SIDE, SIDE.replace("000000", "000001")):
        cols = {k: v.to_numpy() for k, v in zip(SCHEMA.names, pq.read_table(root / rel).columns, strict=True)}
        cols = edit(cols)
        pq.write_table(pa.table(cols, schema=SCHEMA), root / rel, compression="zstd")


def _set(name, index, value):
    def edit(cols):
        cols[name] = cols[name].copy()
        cols[name][index] = value
        return cols
    return edit


@pytest.mark.parametrize("edit,match,commands", [
    (_set("frame_index", -1, 4_000_000), "frame_index runs from", ("validate", "view", "cache")),
    (_set("frame_index", 0, -3), "frame_index runs from -3", ("validate", "view", "cache")),
    (lambda c: {k: np.repeat(v[:1], 200_000) for k, v in c.items()}, "has 200000 events, meta/mmds.json declares",
     ("validate", "view", "cache")),
    (_set("x", 0, 16), "x reaches 16, off the 16x16 sensor", ("validate", "view")),
])
def test_a_hostile_sidecar_is_refused_before_it_sizes_anything(ds, tmp_path, capsys, edit, match, commands):
    root = _copy(ds, tmp_path)
    _sidecar(root, edit)
    _refused(capsys, root, match, commands)


# ---- mmds.episode records in the MCAP files -----------------------------------------------------
@pytest.mark.parametrize("old,new,match", [
    (b'\x0d\x00\x00\x00episode_index\x01\x00\x00\x000', b'\x0d\x00\x00\x00episode_index\x01\x00\x00\x007',
     "mmds.episode episode_index 7 is not 0"),
    (b'\x04\x00\x00\x00spec', b'\x04\x00\x00\x00spex', "mmds.episode spec is missing"),
    (b'\x03\x00\x00\x00fps\x04\x00\x00\x0012.5', b'\x03\x00\x00\x00fps\x04\x00\x00\x00"12"',
     "mmds.episode fps 12 is not a frame rate"),
])
def test_a_mistyped_mmds_episode_record_is_reported(ds, tmp_path, capsys, old, new, match):
    root = _copy(ds, tmp_path)
    p = root / "mcap" / "episode-000000.mcap"
    data = p.read_bytes()
    assert data.count(old) == 1
    p.write_bytes(data.replace(old, new))
    _refused(capsys, root, match, ("validate",))


# ---- folders mmds deletes and links in: never through a link (findings 4, 5) -------------------------
def _linked_out(ds: Path, tmp_path: Path, folder: str) -> tuple[Path, Path]:
    """A copy whose ``folder`` (``mcap`` or ``events/fixed``) links to a victim's folder of lookalike files."""
    root = _copy(ds, tmp_path)
    victim = tmp_path / "victim" / folder.replace("/", "_")
    shutil.copytree(root / folder, victim)
    shutil.rmtree(root / folder)
    ext = ".mcap" if folder == "mcap" else ".parquet"
    (victim / f"episode-000007{ext}").write_bytes(b"victim's 7")
    (victim / f"episode-000002{ext}").write_bytes(b"victim's 2")
    (victim / "notes.tmp").write_text("victim's notes")
    (root / folder).symlink_to(victim)
    return root, victim


@pytest.mark.parametrize("folder", ["mcap", "events/fixed"])
def test_repair_never_deletes_through_a_linked_mcap_or_events_folder(ds, tmp_path, capsys, folder):
    root, victim = _linked_out(ds, tmp_path, folder)
    before = {p.name: p.read_bytes() for p in victim.iterdir()}
    code, err, out = _cli(capsys, "validate", root, "--repair")
    assert code == 2 and err.startswith("error: ") and "is a symbolic link" in err and len(err.splitlines()) == 1, err
    assert {p.name: p.read_bytes() for p in victim.iterdir()} == before
    code, err, out = _cli(capsys, "validate", root)  # validate reports it (it never lists through the link)
    assert code == 1 and "is a symbolic link" in out, out


def _plant_staged(root: Path, record: dict) -> Path:
    st = root / ".mmds" / "staging" / "episode-000002"
    (st / "events").mkdir(parents=True)
    (st / "episode.json").write_text(json.dumps(record))
    (st / "episode-000002.mcap").write_bytes(b"ATTACKER CONTENT")
    (st / "events" / "fixed.parquet").write_bytes(b"ATTACKER CONTENT")
    return st


@pytest.mark.parametrize("folder", ["mcap", "events/fixed"])
def test_a_planted_staged_episode_never_writes_through_a_linked_folder(ds, tmp_path, capsys, folder):
    root, victim = _linked_out(ds, tmp_path, folder)
    _plant_staged(root, {"episode_index": 2, "frames": 1, "t_ns_first": 0, "t_ns_last": 0, "mcap": True,
                         "event_cameras": ["fixed"], "events": {"fixed": 1}})
    before = {p.name: p.read_bytes() for p in victim.iterdir()}
    code, err, out = _cli(capsys, "validate", root, "--repair")
    assert code == 2 and "is a symbolic link" in err and "Traceback" not in err, err
    assert {p.name: p.read_bytes() for p in victim.iterdir()} == before


@pytest.mark.parametrize("record,match", [
    ({"episode_index": 5, "frames": 1, "t_ns_first": 0, "t_ns_last": 0}, "episode_index 5 is not 2"),
    ({"episode_index": 2, "frames": "1", "t_ns_first": 0, "t_ns_last": 0}, "frames"),
    ([1, 2], "episode.json"),
])
def test_a_planted_staged_episode_json_is_checked_before_it_is_linked(ds, tmp_path, capsys, record, match):
    from mmds.datasets import layout

    root = _copy(ds, tmp_path)
    _plant_staged(root, record)
    with pytest.raises(MmdsError, match=match):
        layout.commit(root, {k: v for k, v in layout.read_mmds_json(root).items() if k != "episodes"}, False)
    assert not (root / "mcap" / "episode-000002.mcap").exists()
    assert len(layout.committed_episodes(root)) == 2


# ---- JSON the dataset supplies: a regular file inside it, capped (finding 7) ----------------------------
@pytest.mark.parametrize("name,how", [("info.json", "zero"), ("mmds.json", "zero"), ("info.json", "fifo"),
                                      ("info.json", "big"), ("mmds.json", "outside")])
def test_dataset_json_through_a_device_a_fifo_or_over_its_cap_is_one_line(ds, tmp_path, capsys, monkeypatch,
                                                                          name, how):
    import os

    root = _copy(ds, tmp_path)
    p = root / "meta" / name
    if how == "zero":
        p.unlink()
        p.symlink_to("/dev/zero")
    elif how == "fifo":
        p.unlink()
        os.mkfifo(p)
    elif how == "outside":
        (tmp_path / "elsewhere.json").write_bytes(p.read_bytes())
        p.unlink()
        p.symlink_to(tmp_path / "elsewhere.json")
    else:
        monkeypatch.setattr(U, "MAX_INFO_JSON", 1000)
        p.write_bytes(p.read_bytes() + b" " * 1000)
    match = {"zero": "resolves outside the dataset", "fifo": "not a regular file", "big": "larger than",
             "outside": "resolves outside the dataset"}[how]
    _refused(capsys, root, match, ("validate", "cache") if name == "info.json" else ("info", "validate", "cache"))


# ---- sidecar footers: allocations from what is read (finding 8) -------------------------------------
def _lie_rows(path: Path, real: int, fake: int, everywhere: bool) -> None:
    """Rewrite ``num_rows`` in the parquet footer (the file's; ``everywhere``: its row groups' too)."""
    import struct

    def varint(n: int) -> bytes:
        out = b""
        while True:
            b, n = n & 0x7F, n >> 7
            if not n:
                return out + bytes([b])
            out += bytes([b | 0x80])

    data = path.read_bytes()
    n = struct.unpack("<I", data[-8:-4])[0]
    foot = data[-8 - n:-8]
    old, new = varint(real << 1), varint(fake << 1)  # zigzag of a positive i64
    foot = foot.replace(old, new) if everywhere else foot.replace(b"\x16" + old, b"\x16" + new, 1)
    path.write_bytes(data[:-8 - n] + foot + struct.pack("<I", len(foot)) + b"PAR1")


@pytest.mark.parametrize("fake,everywhere,match", [
    (400_000_000, False, "its row groups"), (400_000_000, True, "holds 13 events, its footer declares 400000000"),
    (1 << 32, True, "holds 13 events"), ((1 << 32) + 1, True, "more than"),
])
def test_a_sidecar_footer_declaring_more_rows_than_it_holds_allocates_nothing(tmp_path, fake, everywhere, match):
    import pyarrow as pa

    from mmds.datasets.sidecar import SCHEMA, read_events

    p = tmp_path / "ev.parquet"
    pq.write_table(pa.table({"frame_index": np.zeros(13, np.int32), "x": np.zeros(13, np.uint16),
                             "y": np.zeros(13, np.uint16), "t_ns": np.arange(13, dtype=np.int64),
                             "p": np.ones(13, np.int8)}, schema=SCHEMA), p)
    _lie_rows(p, 13, fake, everywhere)
    tracemalloc.start()
    try:
        with pytest.raises(MmdsError, match=match):
            read_events(p, frames=10)
        assert tracemalloc.get_traced_memory()[1] < 64 << 20
    finally:
        tracemalloc.stop()


# ---- path templates: no format spec or conversion on video_key (finding 11) ---------------------------
@pytest.mark.parametrize("field", ["{video_key:d}", "{video_key!x}", "{video_key!r}", "{video_key:>9}",
                                   "{video_key:{chunk_index}}"])
def test_a_format_spec_or_conversion_on_video_key_is_one_line(ds, tmp_path, capsys, field):
    root = _copy(ds, tmp_path)
    tpl = f"videos/{field}/chunk-{{chunk_index:03d}}/file-{{file_index:03d}}.mp4"
    _edit_json(root, "info.json", lambda i: i.update(video_path=tpl))
    _refused(capsys, root, "video_path", ("validate", "cache"))


def test_template_refuses_what_format_would_raise_on():
    for bad in ("videos/{chunk_index:03x}.mp4", "videos/{chunk_index!s}.mp4", "{file_index:,d}", "{chunk_index[0]}"):
        with pytest.raises(MmdsError, match="path template|has the field"):
            U.template(bad, "info.json", "data_path")
    assert U.template("data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet", "x", "data_path")
