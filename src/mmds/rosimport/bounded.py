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
import stat
import tempfile
from pathlib import Path, PurePath

from mmds.datasets.bounded_io import (
    MAX_CHUNK_BYTES,
    MCAP_MAGIC,
    Budget,
    InflateError,
    Source,
    check_mcap,
    inflated_size,
    refuse,
    walk_mcap,
    zstd,
)
from mmds.errors import MmdsRuntimeError
from mmds.fsio import free_bytes
from mmds.rosimport.bounded_ros1 import MAX_MAGIC_LINE, ROS1_MAGIC, ROS1_MAGIC_RE, check_ros1, ros1_start

__all__ = ["MAX_MAGIC_LINE", "ROS1_MAGIC", "ROS1_MAGIC_RE", "check_ros1", "preflight"]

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
                if start := ros1_start(p):
                    _once("ros1", p, lambda p: check_ros1(p, start))
            elif p.suffix == ".mcap":  # rosbag2.McapReader: exact magic, else it refuses
                _once("mcap", p, _mcap)
            # .db3: sqlite3, nothing compressed outside a ROS 2 folder; any other suffix: rosbags refuses
    except OSError as exc:
        raise MmdsRuntimeError(f"{exc.filename or paths[0]}: cannot read ({exc.strerror or exc})") from None


def _mcap(p: Path) -> int:
    check_mcap(p)
    return 0


# ---- ROS 1 ----------------------------------------------------------------------------------------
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
        free = free_bytes(Path(tmp))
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

