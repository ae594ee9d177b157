"""The pre-flight every bag passes before rosbags opens it: decompression bounded (issue 22).

rosbags inflates ROS 1 chunks (bz2 / lz4), MCAP chunks (zstd / lz4) and ROS 2 ``compression_mode:
message`` payloads in one call with no output limit, and writes ``compression_mode: file`` bags
whole into ``$TMPDIR``. :func:`preflight` classifies each bag exactly as rosbags' ``AnyReader``
dispatches it (all paths ``.bag``: ROS 1 by the magic regex rosbags matches; else a folder: ROS 2
by its ``metadata.yaml``, parsed with rosbags' own YAML loader; ``.mcap``: MCAP), reads it once
more, streaming, and refuses it (one :class:`~mmds.errors.MmdsRuntimeError` line: file, chunk /
offset, what to do) unless:

- every compressed ROS 1 / MCAP chunk declares at most :data:`~mmds.datasets.bounded_io.MAX_CHUNK_BYTES`
  and inflates to exactly its declared size (inflation stops one byte past it), every index rosbags
  seeks by points at a checked chunk (a ROS 1 index is read as rosbags reads it, from the bag
  header's ``index_pos``), and a file's chunks declare at most
  :func:`~mmds.datasets.bounded_io.inflate_budget` of its size (max(256 MiB, 100 x));
- a ``file``-mode bag's files each inflate to at most that budget of their own size, all of them
  fitting the free space of ``$TMPDIR`` (an MCAP inside is walked as it inflates);
- a ``message``-mode bag's payloads each inflate to at most ``MAX_CHUNK_BYTES``, all of a file's
  together to its budget;
- every file rosbags would open (the bag, ``metadata.yaml``, the files its ``relative_file_paths``
  name, which stay inside the folder) is a regular file: a FIFO or device would block or never end.

Anything rosbags would refuse itself (no such file, another magic, a metadata key missing) passes:
rosbags reports it. A file that passed is remembered (by path, size, mtime, ctime, device and
inode) so the import's three openings check it once.
"""

from __future__ import annotations

import contextlib
import io
import re
import shutil
import stat
import struct
import tempfile
from pathlib import Path, PurePath

from mmds.datasets.bounded_io import (
    MAX_CHUNK_BYTES,
    MCAP_MAGIC,
    Budget,
    InflateError,
    Source,
    check_chunk,
    check_mcap,
    inflated_size,
    refuse,
    walk_mcap,
    zstd,
)
from mmds.errors import MmdsRuntimeError

ROS1_MAGIC = b"#ROSBAG V2.0\n"
ROS1_MAGIC_RE = re.compile(r"#ROSBAG V(\d+).(\d+)\n")  # rosbags.rosbag1.Reader.open's, unescaped '.' and all
MAX_MAGIC_LINE = 64 * 2**10  # bytes: a longer first line starting "#ROSBAG V" is refused, not classified
MAX_METADATA_BYTES = 16 * 2**20  # bytes of a ROS 2 metadata.yaml (a 1000-file, 100-topic one is < 1 MiB)
_passed: dict[tuple, int] = {}  # (check, path, size, mtime_ns, ctime_ns, dev, inode) -> inflated bytes
_MAX_PASSED = 4096


def _key(kind: str, p: Path) -> tuple:
    st = p.stat()
    # ctime too: a rewrite that puts the mtime back (os.utime) still moves the ctime
    return kind, str(p.resolve()), st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_dev, st.st_ino


def _once(kind: str, p: Path, check) -> int:
    """``check(p)`` (returns inflated bytes) unless ``p`` passed it unchanged before."""
    key = _key(kind, p)
    if key not in _passed:
        if len(_passed) >= _MAX_PASSED:
            _passed.clear()
        _passed[key] = check(p)
    return _passed[key]


def _regular(p: Path, what: str = "the bag") -> None:
    """Refuse ``p`` (which exists) unless it is a regular file (after symlinks)."""
    if not stat.S_ISREG(p.stat().st_mode):
        raise refuse(p, f"{what} is not a regular file (a FIFO, device or folder: reading it would block or "
                     "never end)", "give the bag's own files")


def preflight(paths: list[Path]) -> None:
    """Refuse any of the bags ``paths`` (ROS 1 ``.bag``, ROS 2 folder, bare ``.mcap``) whose
    decompression would exceed the limits (module docstring). Each is classified as rosbags'
    ``AnyReader(paths)`` opens it; what rosbags refuses itself passes (rosbags reports it)."""
    is2 = any(p.suffix != ".bag" for p in paths)  # AnyReader: rosbag1 only when every path is a .bag
    try:
        for p in paths:
            if not p.exists():
                continue  # AnyReader: FileNotFoundError
            if is2 and p.is_dir():  # rosbag2.Reader: 'dir' before the suffix
                _check_ros2(p)
                continue
            _regular(p)
            if not is2:
                if start := _ros1_start(p):
                    _once("ros1", p, lambda p: check_ros1(p, start))
            elif p.suffix == ".mcap":  # rosbag2.McapReader: exact magic, else it refuses
                _once("mcap", p, _mcap)
            # .db3: sqlite3, nothing compressed outside a ROS 2 folder; any other suffix: rosbags refuses
    except OSError as exc:
        raise MmdsRuntimeError(f"{exc.filename or paths[0]}: cannot read ({exc.strerror or exc})") from None


def _ros1_start(p: Path) -> int:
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


def _mcap(p: Path) -> int:
    check_mcap(p)
    return 0


# ---- ROS 1 ----------------------------------------------------------------------------------------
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
def _metadata(folder: Path):
    """``metadata.yaml`` parsed as rosbags parses it (ruamel ``YAML(typ='safe')`` of ``read_text()``);
    None where rosbags finds none. Refuses a file that is not regular, too big, or does not parse."""
    from ruamel.yaml import YAML

    yamlpath = folder / "metadata.yaml"
    if not yamlpath.exists():
        return None  # rosbags: FileNotFoundError
    _regular(yamlpath, "its metadata.yaml")
    if (n := yamlpath.stat().st_size) > MAX_METADATA_BYTES:
        raise refuse(yamlpath, f"it is {n:,} bytes, above the {MAX_METADATA_BYTES // 2**20} MiB a metadata.yaml "
                     "may have (mmds MAX_METADATA_BYTES)")
    try:
        return YAML(typ="safe").load(yamlpath.read_text())  # the locale's encoding, as rosbags reads it
    except OSError:
        raise
    except Exception as exc:  # noqa: BLE001 - ruamel's errors, a text that is not in the locale's encoding
        text = str(exc).splitlines()[0][:120] if str(exc) else ""
        raise refuse(yamlpath, f"it does not parse as YAML ({type(exc).__name__}: {text})",
                     "repair or regenerate the metadata (`ros2 bag reindex`)") from None


def _check_ros2(folder: Path) -> None:
    """A ROS 2 bag folder: its storage files as MCAP, and per ``compression_mode`` (file / message)."""
    dct = _metadata(folder)
    try:  # rosbags' DirectoryReader.open, up to opening files: where it raises, it opens nothing
        info = dct["rosbag2_bagfile_information"]  # type: ignore[index]
        if info["version"] > 9:
            return
        names = list(info["relative_file_paths"])
        files = [folder / PurePath(x).name for x in names]
        storage = info["storage_identifier"]
        from rosbags.rosbag2.reader import DirectoryReader

        if storage not in DirectoryReader.STORAGE_PLUGINS:
            return
        fmt = info.get("compression_format", None) or None
        mode = info.get("compression_mode", "").lower()
        mode = mode if mode != "none" else None
        if mode and fmt != "zstd":
            return
    except (KeyError, TypeError, ValueError, AttributeError):
        return  # rosbags: 'A metadata key is missing' / 'Invalid bag metadata'
    for x in names:
        if PurePath(x).is_absolute() or ".." in PurePath(x).parts:
            raise refuse(folder / "metadata.yaml", f"relative_file_paths names {str(x)[:200]!r}, outside the bag "
                         "folder", "list the bag's own files, relative to its folder")
    if not all(f.exists() for f in files):
        return  # rosbags: 'Some database files are missing'
    for f in files:
        _regular(f, "a file its metadata.yaml names")
    if mode == "file":
        need = sum(_once("file:" + storage, f, lambda f: _inflate_file(f, storage)) for f in files)
        tmp = tempfile.gettempdir()
        free = shutil.disk_usage(tmp).free
        if need > free:
            raise refuse(folder, f"its files inflate to {need:,} bytes in $TMPDIR ({tmp}), {free:,} free",
                         "set TMPDIR to a folder with room, or decompress the bag first (`ros2 bag convert`)")
        return
    for f in files:
        with f.open("rb") as fh:
            if fh.read(8) == MCAP_MAGIC:
                _once("mcap", f, _mcap)
    if mode == "message":
        for f in files:
            _once("message:" + storage, f, lambda f: _inflate_messages(f, storage))


def _inflate_file(path: Path, storage: str) -> int:
    """Inflate the ``file``-mode zstd file ``path`` as a stream (its MCAP chunks checked on the way);
    refuse past its budget. Returns the inflated bytes (what rosbags will write to ``$TMPDIR``)."""
    size = path.stat().st_size
    budget = Budget(path, size)
    try:
        with path.open("rb") as raw, zstd.open(raw, "rb") as fh:
            src = Source(fh, path, seekable=False, limit=budget.allowed)  # type: ignore[arg-type]
            if storage == "mcap" and src.read(8) == MCAP_MAGIC:
                walk_mcap(src, budget, None)
            src.skip(2**62)
            return src.pos
    except MmdsRuntimeError:
        raise
    except (zstd.ZstdError, EOFError) as exc:
        raise refuse(path, f"its zstd data is corrupt ({type(exc).__name__}: {str(exc)[:80]})") from None


def _inflate_messages(path: Path, storage: str) -> int:
    """Inflate each zstd payload of the ``message``-mode storage file ``path`` (through rosbags'
    storage reader, which leaves payloads compressed), each bounded by ``MAX_CHUNK_BYTES``."""
    from rosbags.rosbag2.reader import DirectoryReader

    plugin = DirectoryReader.STORAGE_PLUGINS.get(storage)
    if plugin is None:
        return 0  # rosbags refuses the storage itself
    budget = Budget(path, path.stat().st_size)
    reader = plugin(path)  # type: ignore[call-arg]
    try:
        reader.open()
        for i, (_c, t, data) in enumerate(reader.messages(reader.connections)):
            where = f"message {i} (t={t} ns)"
            try:
                n = inflated_size([bytes(data)], "zstd", MAX_CHUNK_BYTES)
            except InflateError as exc:
                raise refuse(f"{path}: {where}", f"its zstd payload {exc}") from None
            budget.take(n, where)
    except MmdsRuntimeError:
        raise
    except Exception as exc:  # noqa: BLE001 - rosbags' own errors for an unreadable storage file
        raise MmdsRuntimeError(f"{path}: not a readable bag ({type(exc).__name__}: "
                               f"{str(exc).splitlines()[0][:120] if str(exc) else ''})") from None
    finally:
        with contextlib.suppress(Exception):  # never opened
            reader.close()
    return 0

