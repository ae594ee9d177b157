"""ROS 1 bags' part of the pre-flight (:mod:`mmds.rosimport.bounded`): the bag classified by the
magic rosbags matches, its records walked, every compressed chunk (bz2 / lz4) inflated with a limit
of its declared size, and its index read the way rosbags reads it (from the bag header's
``index_pos``: connection records, then chunk infos whose ``chunk_pos`` must be checked chunks)."""

from __future__ import annotations

import io
import re
import struct
from pathlib import Path

from mmds.datasets.bounded_io import MAX_CHUNK_BYTES, Budget, Source, check_chunk, refuse

ROS1_MAGIC = b"#ROSBAG V2.0\n"
ROS1_MAGIC_RE = re.compile(r"#ROSBAG V(\d+).(\d+)\n")  # rosbags.rosbag1.Reader.open's, unescaped '.' and all
MAX_MAGIC_LINE = 64 * 2**10  # bytes: a longer first line starting "#ROSBAG V" is refused, not classified


def ros1_start(p: Path) -> int:
    """Where rosbags reads the bag header of ``p``: past the magic line, when it matches rosbags'
    regex and version 2.0; 0 where rosbags refuses the file."""
    with p.open("rb") as fh:
        line = fh.readline(MAX_MAGIC_LINE)
    if not line.startswith(b"#ROSBAG V"):
        return 0  # the regex cannot match: 'File magic is invalid'
    if not line.endswith(b"\n"):
        if len(line) < MAX_MAGIC_LINE:
            return 0  # the file ends in its first line: no match
        raise refuse(p, f"its first line starts like a ROS 1 bag's magic and runs past {MAX_MAGIC_LINE:,} bytes")
    try:
        m = ROS1_MAGIC_RE.match(line.decode())
        if not m or int(m[1]) * 100 + int(m[2]) != 200:
            return 0  # 'File magic is invalid' / 'Bag version N is not supported'
    except ValueError:  # not UTF-8, or digits past int()'s limit: rosbags fails the same way
        return 0
    return len(line)


def _fields(header: bytes) -> dict[bytes, bytes]:
    """A ROS 1 record header: u32 length + ``name=value`` per field."""
    out, at = {}, 0
    while at + 4 <= len(header):
        n = int.from_bytes(header[at:at + 4], "little")
        name, _, value = header[at + 4:at + 4 + n].partition(b"=")
        out[name] = value
        at += 4 + n
    return out


class _Unreadable(Exception):
    """Raised where rosbags' ROS 1 reader raises too (it then opens nothing)."""


class _IndexUnreadable(_Unreadable):
    """Raised where the index (past the bag header) does not read."""


class _Index:
    """Reads records as ``rosbags.rosbag1.Reader`` does (``Header.read``, ``read_uint32``)."""

    def __init__(self, fh, size: int) -> None:
        self.fh, self.size = fh, size

    def u32(self) -> int:
        b = self.fh.read(4)
        if len(b) != 4:
            raise _Unreadable("a u32 past the end")
        return struct.unpack("<L", b)[0]

    def header(self, op: int | None = None) -> dict[str, bytes]:
        n = self.u32()
        if n > self.size - self.fh.tell():
            raise _Unreadable("a header past the end")
        binary, out, pos = self.fh.read(n), {}, 0
        while pos < n:
            if pos + 4 > n:
                raise _Unreadable("a header field size past the header")
            k = struct.unpack_from("<L", binary, pos)[0]
            pos += 4
            if pos + k > n:
                raise _Unreadable("a header field past the header")
            name, sep, value = binary[pos:pos + k].partition(b"=")
            if not sep:
                raise _Unreadable("a header field without '='")
            pos += k
            try:
                out[name.decode()] = value
            except UnicodeDecodeError:
                raise _Unreadable("a header field name not UTF-8") from None
        if op is not None and out.get("op") != bytes([op]):
            raise _Unreadable(f"not an op {op} record")
        return out


def _uint(h: dict[str, bytes], name: str, n: int) -> int:
    """rosbags' ``get_uint32`` (the first 4 bytes of a longer value too) / ``get_uint64`` (exactly 8)."""
    v = h.get(name)
    if v is None or len(v) < n or (n == 8 and len(v) != 8):
        raise _Unreadable(f"field {name}")
    return int.from_bytes(v[:n], "little")


def _ros1_index(fh, size: int, start: int) -> tuple[int, list[tuple[int, int, int]]]:
    """The bag header at ``start`` and the index at its ``index_pos``, read as rosbags reads them:
    (index_pos, [(chunk info offset, chunk_pos, data length - 8 x count)]); index_pos 0: rosbags
    reads no chunk. Raises :class:`_Unreadable` where rosbags refuses the bag (``_Index`` where the
    index itself does not read)."""
    rd = _Index(fh, size)
    fh.seek(start)
    h = rd.header(0x03)
    index_pos, conn_count, chunk_count = _uint(h, "index_pos", 8), _uint(h, "conn_count", 4), _uint(h, "chunk_count", 4)
    try:  # get_string: a value that is not UTF-8 counts as no encryptor
        encryptor = h["encryptor"].decode() if "encryptor" in h else None
    except UnicodeDecodeError:
        encryptor = None
    if encryptor:
        raise _Unreadable("encrypted")
    if index_pos == 0 or chunk_count == 0:
        return 0, []  # rosbags: 'not indexed' / reads no chunk
    return index_pos, _ros1_chunk_infos(rd, index_pos, conn_count, chunk_count)


def _ros1_chunk_infos(rd: _Index, index_pos: int, conn_count: int, chunk_count: int) -> list[tuple[int, int, int]]:
    """The chunk infos past ``conn_count`` connection records at ``index_pos`` (``_ros1_index``)."""
    try:
        return _ros1_read_infos(rd, index_pos, conn_count, chunk_count)
    except _Unreadable as exc:
        raise _IndexUnreadable(*exc.args) from None


def _ros1_read_infos(rd: _Index, index_pos: int, conn_count: int, chunk_count: int) -> list[tuple[int, int, int]]:
    fh, size = rd.fh, rd.size
    fh.seek(index_pos)
    for _ in range(conn_count):  # read_connection: the record header, then its data as a header
        rd.header(0x07)
        rd.header()
    infos = []
    for _ in range(chunk_count):  # read_chunk_info: header, 4 bytes skipped, count (conn, count) pairs
        at = fh.tell()
        h = rd.header(0x06)
        if _uint(h, "ver", 4) != 1:
            raise _Unreadable("CHUNK_INFO version")
        pos, count = _uint(h, "chunk_pos", 8), _uint(h, "count", 4)
        dlen = rd.u32()
        if 8 * count > size - fh.tell():
            raise _Unreadable("chunk info past the end")
        fh.seek(8 * count, io.SEEK_CUR)
        infos.append((at, pos, dlen - 8 * count))
    return infos


def check_ros1(path: Path, start: int = len(ROS1_MAGIC)) -> int:
    """Check every chunk of the ROS 1 bag ``path`` (its bag header at byte ``start``, past the magic
    line; chunk header ``compression`` none / bz2 / lz4, ``size`` uncompressed) and that each chunk
    info of the index rosbags reads points at a checked chunk and is as long as rosbags reads it."""
    with path.open("rb") as fh:
        size = fh.seek(0, io.SEEK_END)
        fh.seek(start)
        src, budget = Source(fh, path, seekable=True), Budget(path, size)
        src.pos = start
        chunks: set[int] = set()
        while True:
            off = src.pos
            b = src.read(4)
            if len(b) < 4:
                break
            hlen = int.from_bytes(b, "little")
            if off + 8 + hlen > size or hlen > MAX_CHUNK_BYTES:
                break  # runs past the end: rosbags reports it (or the index check below refuses)
            f = _fields(src.read(hlen))
            dlen = int.from_bytes(src.read(4), "little")
            if off + 8 + hlen + dlen > size:
                break
            if f.get(b"op", b"") == b"\x05":  # chunk
                comp = f.get(b"compression", b"").decode("utf-8", "replace")
                declared = int.from_bytes(f.get(b"size", b"")[:4], "little")
                check_chunk(src, budget, f"chunk at byte {off}", comp, declared, dlen)
                chunks.add(off)
            else:
                src.skip(dlen)
        try:
            index_pos, infos = _ros1_index(fh, size, start)
        except _IndexUnreadable as exc:  # rosbags: 'Bag index looks damaged'; refused here, failing closed
            raise refuse(path, f"its index does not read as rosbags reads it ({exc})") from None
        except _Unreadable:
            return 0  # rosbags refuses the bag header the same way, before it reads anything else
        for at, pos, extra in infos:
            if extra:
                raise refuse(path, f"its chunk info at byte {at} (index at byte {index_pos}) declares "
                             f"{extra:+,} data bytes beyond its connection counts (rosbags reads 8 per connection)")
            if pos not in chunks:
                raise refuse(path, f"its chunk info at byte {at} points at byte {pos}, not at a chunk the check read")
    return 0


# ---- ROS 2 ----------------------------------------------------------------------------------------
