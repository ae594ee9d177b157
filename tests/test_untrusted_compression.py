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
