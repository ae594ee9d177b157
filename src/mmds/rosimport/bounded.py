"""The pre-flight every bag passes before rosbags opens it: decompression bounded (issue 22).

rosbags inflates ROS 1 chunks (bz2 / lz4), MCAP chunks (zstd / lz4) and ROS 2 ``compression_mode:
message`` payloads in one call with no output limit, and writes ``compression_mode: file`` bags
whole into ``$TMPDIR``. :func:`preflight` reads each bag once more, streaming, and refuses it (one
:class:`~mmds.errors.MmdsRuntimeError` line: file, chunk / offset, what to do) unless:

- every compressed ROS 1 / MCAP chunk declares at most :data:`~mmds.datasets.bounded_io.MAX_CHUNK_BYTES`
  and inflates to exactly its declared size (inflation stops one byte past it), every index rosbags
  seeks by points at a checked chunk, and a file's chunks declare at most
  :func:`~mmds.datasets.bounded_io.inflate_budget` of its size (max(256 MiB, 100 x));
- a ``file``-mode bag's files each inflate to at most that budget of their own size, all of them
  fitting the free space of ``$TMPDIR`` (an MCAP inside is walked as it inflates);
- a ``message``-mode bag's payloads each inflate to at most ``MAX_CHUNK_BYTES``, all of a file's
  together to its budget.

A file that passed is remembered (by path, size, mtime and inode) so the import's three openings
check it once.
"""

from __future__ import annotations

import contextlib
import io
import shutil
import tempfile
from pathlib import Path, PurePath

import yaml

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
_passed: dict[tuple, int] = {}  # (check, path, size, mtime_ns, inode) -> inflated bytes; bounded by _MAX_PASSED
_MAX_PASSED = 4096


def _key(kind: str, p: Path) -> tuple:
    st = p.stat()
    return kind, str(p.resolve()), st.st_size, st.st_mtime_ns, st.st_ino


def _once(kind: str, p: Path, check) -> int:
    """``check(p)`` (returns inflated bytes) unless ``p`` passed it unchanged before."""
    key = _key(kind, p)
    if key not in _passed:
        if len(_passed) >= _MAX_PASSED:
            _passed.clear()
        _passed[key] = check(p)
    return _passed[key]


def preflight(paths: list[Path]) -> None:
    """Refuse any of the bags ``paths`` (ROS 1 ``.bag``, ROS 2 folder, bare ``.mcap``) whose
    decompression would exceed the limits (module docstring). Files that are not bags pass: rosbags
    reports them."""
    try:
        for p in paths:
            if p.is_dir():
                _check_ros2(p)
            elif p.is_file():
                with p.open("rb") as fh:
                    magic = fh.read(13)
                if magic.startswith(MCAP_MAGIC):
                    _once("mcap", p, _mcap)
                elif magic == ROS1_MAGIC:
                    _once("ros1", p, check_ros1)
    except OSError as exc:
        raise MmdsRuntimeError(f"{exc.filename or paths[0]}: cannot read ({exc.strerror or exc})") from None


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


def check_ros1(path: Path) -> int:
    """Check every chunk of the ROS 1 bag ``path`` (header ``compression`` none / bz2 / lz4, ``size``
    uncompressed) and that the bag header's index and each chunk info point at checked records."""
    with path.open("rb") as fh:
        size = fh.seek(0, io.SEEK_END)
        fh.seek(len(ROS1_MAGIC))
        src, budget = Source(fh, path, seekable=True), Budget(path, size)
        src.pos = len(ROS1_MAGIC)
        offsets: set[int] = set()
        chunks: set[int] = set()
        targets: list[tuple[str, int]] = []
        while True:
            off = src.pos
            b = src.read(4)
            if len(b) < 4:
                break
            hlen = int.from_bytes(b, "little")
            if off + 8 + hlen > size or hlen > MAX_CHUNK_BYTES:
                break  # runs past the end: rosbags reports it
            f = _fields(src.read(hlen))
            dlen = int.from_bytes(src.read(4), "little")
            if off + 8 + hlen + dlen > size:
                break
            offsets.add(off)
            op = f.get(b"op", b"")
            if op == b"\x05":  # chunk
                comp = f.get(b"compression", b"").decode("utf-8", "replace")
                declared = int.from_bytes(f.get(b"size", b"")[:4], "little")
                check_chunk(src, budget, f"chunk at byte {off}", comp, declared, dlen)
                chunks.add(off)
            else:
                if op == b"\x03" and len(f.get(b"index_pos", b"")) == 8:  # bag header
                    if pos := int.from_bytes(f[b"index_pos"], "little"):
                        targets.append(("index position", pos))
                elif op == b"\x06" and len(f.get(b"chunk_pos", b"")) == 8:  # chunk info
                    targets.append(("chunk info", int.from_bytes(f[b"chunk_pos"], "little")))
                src.skip(dlen)
        for what, pos in targets:
            if pos not in (chunks if what == "chunk info" else offsets):
                raise refuse(path, f"its {what} points at byte {pos}, not at a record the bag has there")
    return 0


# ---- ROS 2 ----------------------------------------------------------------------------------------
def _check_ros2(folder: Path) -> None:
    """A ROS 2 bag folder: its storage files as MCAP, and per ``compression_mode`` (file / message)."""
    try:
        loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)  # libyaml: a 100-topic metadata.yaml in ms
        info = yaml.load((folder / "metadata.yaml").read_text(), Loader=loader)["rosbag2_bagfile_information"]
        files = [folder / PurePath(x).name for x in info["relative_file_paths"]]
        mode = str(info.get("compression_mode") or "").lower()
        fmt = info.get("compression_format") or None
        storage = str(info["storage_identifier"])
    except Exception:  # noqa: BLE001 - an unreadable metadata.yaml: rosbags reports it
        return
    files = [f for f in files if f.is_file()]
    if mode == "file" and fmt == "zstd":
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
    if mode == "message" and fmt == "zstd":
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

