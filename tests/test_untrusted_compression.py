"""Decompression of untrusted bags and MCAP files is bounded (issue 22): a chunk or payload that
declares little and inflates to a gigabyte is refused after its declared size + 1 byte, in bounded
memory, before rosbags / mcap inflate it whole or write it to ``$TMPDIR``. Bombs are built here, tiny
(a gigabyte of zeros as a few KB of zstd / bz2), with rosbags' own writers where they can be; honest
compressed bags, and the real recordings, pass."""

import os
import sqlite3
import struct
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import lz4.frame
import pytest

from mmds.datasets.bounded_io import MCAP_MAGIC, check_mcap, zstd
from mmds.errors import MmdsRuntimeError
from mmds.rosimport.bounded import preflight
from mmds.rosimport.inspect import open_reader
from mmds.rosimport.msgtypes import base_typestore
from mmds_testutil import find_testdata

GiB = 2**30
ZEROS = bytes(2**20)


# ---- bombs ----------------------------------------------------------------------------------------
def _zstd_bomb(n: int = GiB) -> bytes:
    c = zstd.ZstdCompressor()
    return b"".join(c.compress(ZEROS) for _ in range(n // len(ZEROS))) + c.flush()


def _lz4_bomb(n: int = GiB) -> bytes:
    c = lz4.frame.LZ4FrameCompressor()
    return c.begin() + b"".join(c.compress(ZEROS) for _ in range(n // len(ZEROS))) + c.flush()


def _bz2_bomb(n: int = GiB) -> bytes:
    """``n`` zeros as concatenated bz2 streams of 16 MiB each (bz2 readers inflate them all)."""
    import bz2

    one = bz2.compress(bytes(16 * 2**20), 9)
    return one * (n // (16 * 2**20))


def _refused(paths, memory_mb: float = 64) -> str:
    """The one-line refusal ``open_reader(paths)`` gives, checked to come fast and in bounded memory."""
    tracemalloc.start()
    t = time.perf_counter()
    try:
        with pytest.raises(MmdsRuntimeError) as e:
            open_reader(paths).close()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < memory_mb * 2**20, f"peak {peak / 2**20:.0f} MiB"
    assert time.perf_counter() - t < 10
    msg = str(e.value)
    assert "\n" not in msg and "refused" in msg, msg
    return msg


# ---- MCAP, written record by record ---------------------------------------------------------------
def _rec(op: int, body: bytes) -> bytes:
    return bytes([op]) + struct.pack("<Q", len(body)) + body


def _str(s: str) -> bytes:
    return struct.pack("<I", len(s)) + s.encode()


def _chunk(comp: str, data: bytes, declared: int) -> bytes:
    return _rec(0x06, struct.pack("<QQQI", 0, 1, declared, 0) + _str(comp) + struct.pack("<Q", len(data)) + data)


def _mcap(path: Path, *records: bytes, summary_start: int = 0) -> Path:
    """A ros2-profile MCAP file: header, ``records``, data end, footer."""
    path.write_bytes(MCAP_MAGIC + _rec(0x01, _str("ros2") + _str("test")) + b"".join(records)
                     + _rec(0x0F, bytes(4)) + _rec(0x02, struct.pack("<QQI", summary_start, 0, 0)) + MCAP_MAGIC)
    return path


@pytest.mark.parametrize("codec", ["zstd", "lz4"])
def test_an_mcap_chunk_inflating_past_its_declared_size_is_refused_in_bounded_memory(tmp_path, codec):
    bomb = _zstd_bomb() if codec == "zstd" else _lz4_bomb()  # 1 GiB of zeros: 32 KB / 4 MB
    f = _mcap(tmp_path / "bomb.mcap", _chunk(codec, bomb, 4096))
    msg = _refused([f])
    assert str(f) in msg and "chunk at byte" in msg and "4,096" in msg
    with pytest.raises(MmdsRuntimeError):  # what validate and import's metadata read call first
        check_mcap(f)


def test_an_mcap_chunk_declaring_a_huge_size_is_refused_before_anything_inflates(tmp_path):
    f = _mcap(tmp_path / "big.mcap", _chunk("zstd", zstd.compress(b"x" * 100), 2**40))
    msg = _refused([f], memory_mb=4)
    assert "limit per chunk" in msg and str(f) in msg


def test_an_mcap_whose_footer_points_into_a_chunk_is_refused(tmp_path):
    """Readers seek to the summary the footer names: it must be a record the check walked."""
    f = _mcap(tmp_path / "odd.mcap", _chunk("zstd", zstd.compress(bytes(100)), 100), summary_start=40)
    assert "summary offset 40" in _refused([f])


# ---- ROS 1, written by rosbags ------------------------------------------------------------------------
def _ros1(path: Path, fmt: str, bomb: bytes | None) -> Path:
    """A ROS 1 bag of 3 std_msgs/String messages in one ``fmt`` chunk; ``bomb``: its compressed data."""
    from rosbags.rosbag1 import Writer

    ts = base_typestore()
    with Writer(path) as w:
        pass
    path.unlink()
    w = Writer(path)
    w.set_compression(getattr(Writer.CompressionFormat, fmt.upper()))
    if bomb is not None:
        w.compressor = lambda _raw: bomb  # the chunk header keeps the true (small) size
    with w:
        c = w.add_connection("/chatter", "std_msgs/msg/String", typestore=ts)
        for i in range(3):
            w.write(c, 10**9 * (i + 1), ts.serialize_ros1(ts.types["std_msgs/msg/String"](data=f"hi {i}"),
                                                          "std_msgs/msg/String"))
    return path


@pytest.mark.parametrize("fmt", ["bz2", "lz4"])
def test_a_ros1_chunk_bomb_is_refused_and_an_honest_compressed_bag_reads(tmp_path, fmt):
    bag = _ros1(tmp_path / "bomb.bag", fmt, _bz2_bomb() if fmt == "bz2" else _lz4_bomb())
    msg = _refused([bag])
    assert str(bag) in msg and f"{fmt} data inflates past" in msg
    ok = _ros1(tmp_path / "ok.bag", fmt, None)
    reader = open_reader([ok])
    try:
        assert sum(1 for _ in reader.messages()) == 3
    finally:
        reader.close()


# ---- ROS 2 compression_mode file / message, written by rosbags ----------------------------------------
def _ros2(path: Path, mode: str) -> Path:
    """A sqlite3 ROS 2 bag of 3 strings, zstd-compressed per ``mode`` (file / message)."""
    from rosbags.rosbag2 import Writer
    from rosbags.rosbag2.enums import CompressionFormat, CompressionMode

    ts = base_typestore()
    w = Writer(path, version=8)
    w.set_compression(getattr(CompressionMode, mode.upper()), CompressionFormat.ZSTD)
    with w:
        c = w.add_connection("/chatter", "std_msgs/msg/String", typestore=ts)
        for i in range(3):
            w.write(c, 10**9 * (i + 1), ts.serialize_cdr(ts.types["std_msgs/msg/String"](data=f"hi {i}"),
                                                         "std_msgs/msg/String"))
    return path


def test_a_ros2_file_mode_bomb_is_refused_before_tmpdir_is_written(tmp_path, monkeypatch):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))  # where rosbags would inflate the file
    ok = _ros2(tmp_path / "ok", "file")
    reader = open_reader([ok])
    assert sum(1 for _ in reader.messages()) == 3
    reader.close()
    bag = _ros2(tmp_path / "bomb", "file")
    (z,) = bag.glob("*.zstd")
    z.write_bytes(_zstd_bomb())  # 1 GiB of zeros in 32 KB
    msg = _refused([bag])
    assert str(z) in msg and "inflates to more than" in msg
    assert not any(tmp.iterdir())


def test_a_ros2_message_mode_bomb_is_refused_and_honest_payloads_read(tmp_path):
    ok = _ros2(tmp_path / "ok", "message")
    reader = open_reader([ok])
    assert [bytes(r)[8:12] for _, _, r in reader.messages()] == [b"hi 0", b"hi 1", b"hi 2"]
    reader.close()
    bag = _ros2(tmp_path / "bomb", "message")
    (db,) = bag.glob("*.db3")
    with sqlite3.connect(db) as con:
        con.execute("UPDATE messages SET data = ? WHERE id = 2", (_zstd_bomb(),))
    msg = _refused([bag])
    assert str(db) in msg and "message 1" in msg and "zstd payload inflates past" in msg


# ---- the CLI ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["mcap", "ros2-file"])
def test_mmds_import_of_a_bomb_exits_1_with_one_line_and_leaves_nothing(tmp_path, kind):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    if kind == "mcap":
        bag = named = _mcap(tmp_path / "bomb.mcap", _chunk("zstd", _zstd_bomb(), 4096))
    else:
        bag = _ros2(tmp_path / "bomb", "file")
        (named,) = bag.glob("*.zstd")
        named.write_bytes(_zstd_bomb())
    out = tmp_path / "ds"
    r = subprocess.run([sys.executable, "-m", "mmds", "import", str(bag), "--fps", "10", "--out", str(out)],
                       capture_output=True, text=True, timeout=120,
                       env=dict(os.environ, COLUMNS="200", TMPDIR=str(tmp)))
    assert r.returncode == 1, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and str(named) in lines[0], r.stderr
    assert not out.exists()
    assert sum(p.stat().st_size for p in tmp.rglob("*") if p.is_file()) < 2**20


# ---- real recordings ---------------------------------------------------------------------------------
def test_the_real_recordings_pass_the_preflight():
    data = find_testdata()
    bags = sorted(p for p in data.iterdir() if p.is_dir() or p.suffix in (".bag", ".mcap"))
    assert len(bags) >= 4
    for p in bags:  # talker.mcap has a zstd chunk, evt3_ros1.bag 5 chunks
        preflight([p])
        open_reader([p]).close()


# ---- the pre-flight classifies as rosbags does (review findings 1, 2, 3, 13, FIFOs) -----------------
_SMALL_BZ2 = None


def _small_bz2_bomb() -> bytes:
    """1 MiB of zeros in ~50 bytes of bz2: inflates past any declared size of a few strings."""
    global _SMALL_BZ2
    if _SMALL_BZ2 is None:
        import bz2

        _SMALL_BZ2 = bz2.compress(ZEROS, 9)
    return _SMALL_BZ2


def _ros1_records(data: bytes, at: int = 13) -> list[tuple[bytes, bytes]]:
    """(op, whole record) of each top-level record of a rosbags-written ROS 1 bag."""
    out = []
    while at < len(data):
        hlen = int.from_bytes(data[at:at + 4], "little")
        dlen = int.from_bytes(data[at + 4 + hlen:at + 8 + hlen], "little")
        op = data[at + 4:at + 4 + hlen].split(b"op=", 1)[1][:1]
        out.append((op, data[at:at + 8 + hlen + dlen]))
        at += 8 + hlen + dlen
    return out


def _set(record: bytes, name: bytes, value: bytes) -> bytes:
    i = record.index(name + b"=") + len(name) + 1
    return record[:i] + value + record[i + len(value):]


def _ros1_layout(src: Path, out: Path, magic: bytes = b"#ROSBAG V2.0\n", index_first: bool = False,
                 info_dlen: int | None = None) -> Path:
    """The one-chunk bag ``src`` rewritten: another ``magic`` line, the index (connections, chunk info)
    before the chunk, the chunk info's data length ``info_dlen``; index_pos and chunk_pos follow."""
    recs = _ros1_records(src.read_bytes())
    (bh,), (chunk,), (info,) = ([r for op, r in recs if op == k] for k in (b"\x03", b"\x05", b"\x06"))
    idx = b"".join(r for op, r in recs if op == b"\x04")
    conns = b"".join(r for op, r in recs if op == b"\x07")
    if info_dlen is not None:
        hlen = int.from_bytes(info[:4], "little")
        info = info[:4 + hlen] + struct.pack("<I", info_dlen) + info[8 + hlen:]
    at = len(magic) + len(bh)
    if index_first:
        index_pos, chunk_pos = at, at + len(conns) + len(info)
    else:
        chunk_pos, index_pos = at, at + len(chunk) + len(idx)
    bh = _set(bh, b"index_pos", struct.pack("<Q", index_pos))
    info = _set(info, b"chunk_pos", struct.pack("<Q", chunk_pos))
    body = conns + info + chunk + idx if index_first else chunk + idx + conns + info
    out.write_bytes(magic + bh + body)
    return out


def _reads(bag: Path, checked: bool = True) -> int:
    """Messages read from ``bag``: through the pre-flight (``checked``) or by rosbags alone."""
    from rosbags.highlevel import AnyReader

    reader = open_reader([bag]) if checked else AnyReader([bag], default_typestore=base_typestore())
    if not checked:
        reader.open()
    try:
        return sum(1 for _ in reader.messages())
    finally:
        reader.close()


@pytest.mark.parametrize("magic", [b"#ROSBAG V2_0\n", b"#ROSBAG V02.0\n", "#ROSBAG V\u0662.0\n".encode()])
def test_a_ros1_bag_whose_magic_only_rosbags_regex_accepts_is_still_checked(tmp_path, magic):
    """rosbags matches ``#ROSBAG V(\\d+).(\\d+)\\n`` (any character for '.', Unicode digits, leading
    zeros): the pre-flight classifies by the same regex, so the chunk bomb is refused."""
    honest = _ros1_layout(_ros1(tmp_path / "a.bag", "bz2", None), tmp_path / "honest.bag", magic)
    assert _reads(honest) == 3  # rosbags reads the variant
    bag = _ros1_layout(_ros1(tmp_path / "b.bag", "bz2", _small_bz2_bomb()), tmp_path / "bomb.bag", magic)
    msg = _refused([bag], memory_mb=16)
    assert str(bag) in msg and "bz2 data inflates past" in msg


def test_a_ros1_magic_line_too_long_to_classify_is_refused(tmp_path):
    bag = tmp_path / "long.bag"
    bag.write_bytes(b"#ROSBAG V" + b"0" * (70 * 2**10) + b"2.0\n")
    with pytest.raises(MmdsRuntimeError, match="first line starts like a ROS 1 bag's magic"):
        preflight([bag])


def test_a_ros1_chunk_info_with_a_false_data_length_cannot_hide_its_chunk(tmp_path):
    """rosbags skips a chunk info's data length and reads ``count`` pairs: a length running past the
    end stopped the old walk before the chunk. The index is now read as rosbags reads it."""
    src = _ros1(tmp_path / "a.bag", "bz2", None)
    assert _reads(_ros1_layout(src, tmp_path / "first.bag", index_first=True)) == 3  # index first: fine
    lie = _ros1_layout(src, tmp_path / "lie.bag", index_first=True, info_dlen=0xFFFFFFFF)
    assert _reads(lie, checked=False) == 3  # rosbags ignores the length
    assert "chunk info at byte" in _refused([lie], memory_mb=16)
    bomb = _ros1_layout(_ros1(tmp_path / "b.bag", "bz2", _small_bz2_bomb()), tmp_path / "bomb.bag",
                        index_first=True, info_dlen=0xFFFFFFFF)
    msg = _refused([bomb], memory_mb=16)
    assert str(bomb) in msg and "chunk info at byte" in msg


def _ros2_mcap_folder(folder: Path, meta_extra: str = "", files: str = "[data_0.mcap]", bomb: bool = True) -> Path:
    """A ROS 2 folder: metadata.yaml (``meta_extra`` appended) naming ``files``; data_0.mcap holds a
    zstd chunk declaring 4096 bytes that inflates to 1 MiB (``bomb``) or an honest one."""
    folder.mkdir()
    data = zstd.compress(ZEROS) if bomb else zstd.compress(bytes(4096))
    _mcap(folder / "data_0.mcap", _chunk("zstd", data, 4096))
    (folder / "metadata.yaml").write_text(
        "rosbag2_bagfile_information:\n  version: 8\n  storage_identifier: mcap\n"
        f"  relative_file_paths: {files}\n  duration: {{nanoseconds: 0}}\n"
        "  starting_time: {nanoseconds_since_epoch: 0}\n  message_count: 0\n  topics_with_message_count: []\n"
        "  compression_format: ''\n  compression_mode: ''\n" + meta_extra)
    return folder


def test_a_metadata_yaml_only_rosbags_yaml_loader_reads_is_still_checked(tmp_path):
    """libyaml refuses a lone surrogate escape, ruamel (rosbags) reads it: the old check skipped the
    folder; it now parses with rosbags' loader and walks the MCAP."""
    bag = _ros2_mcap_folder(tmp_path / "bag", '  ros_distro: "\\ud800"\n')
    msg = _refused([bag], memory_mb=16)
    assert str(bag / "data_0.mcap") in msg and "chunk at byte" in msg


@pytest.mark.parametrize("text", ["rosbag2_bagfile_information: [\n", "a: 1\na: 2\n", "\tx: 1\n"])
def test_a_metadata_yaml_that_does_not_parse_is_refused_not_skipped(tmp_path, text):
    bag = _ros2_mcap_folder(tmp_path / "bag")
    (bag / "metadata.yaml").write_text(text)
    with pytest.raises(MmdsRuntimeError) as e:
        preflight([bag])
    msg = str(e.value)
    assert "\n" not in msg and str(bag / "metadata.yaml") in msg and "does not parse as YAML" in msg


@pytest.mark.parametrize("path", ["../data_0.mcap", "/abs/data_0.mcap", "sub/../../data_0.mcap"])
def test_relative_file_paths_outside_the_folder_are_refused(tmp_path, path):
    bag = _ros2_mcap_folder(tmp_path / "bag", files=f"['{path}']", bomb=False)
    with pytest.raises(MmdsRuntimeError, match="outside the bag folder"):
        preflight([bag])


@pytest.mark.parametrize("where", ["storage", "metadata", "bag"])
def test_a_fifo_rosbags_would_open_is_refused_before_anything_blocks(tmp_path, where):
    """rosbags opens a FIFO and waits for a writer forever; the pre-flight refuses it (never opened)."""
    if where == "bag":
        bag = tmp_path / "x.mcap"
        os.mkfifo(bag)
    else:
        bag = _ros2_mcap_folder(tmp_path / "bag", bomb=False)
        name = "data_0.mcap" if where == "storage" else "metadata.yaml"
        (bag / name).unlink()
        os.mkfifo(bag / name)
    with pytest.raises(MmdsRuntimeError, match="not a regular file"):
        preflight([bag])


def test_a_rewrite_that_puts_the_mtime_back_is_checked_again(tmp_path):
    """The pass cache keyed on (path, size, mtime, inode): a same-size bomb written in place with its
    mtime restored passed unread. The key has the ctime now (os.utime moves it)."""
    honest = _chunk("zstd", zstd.compress(bytes(4096)), 4096)
    bomb = _chunk("zstd", zstd.compress(ZEROS), 4096)
    n = max(len(honest), len(bomb)) + 9  # each padded to one size with a private (skipped) record
    honest, bomb = (c + _rec(0x80, bytes(n - 9 - len(c))) for c in (honest, bomb))
    f = _mcap(tmp_path / "x.mcap", honest)
    preflight([f])
    st = f.stat()
    time.sleep(0.02)  # past the kernel's coarse timestamp tick
    data = _mcap(tmp_path / "y.mcap", bomb).read_bytes()
    assert len(data) == st.st_size
    with open(f, "r+b") as fh:  # same inode, same size
        fh.write(data)
    os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert (f.stat().st_ino, f.stat().st_size, f.stat().st_mtime_ns) == (st.st_ino, st.st_size, st.st_mtime_ns)
    with pytest.raises(MmdsRuntimeError, match="chunk at byte"):
        preflight([f])
