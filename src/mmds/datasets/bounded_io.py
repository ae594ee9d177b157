"""Bounded decompression of untrusted containers: the pre-flight an MCAP file passes before a library reads it.

rosbags and ``mcap`` inflate a compressed chunk in one call, without an output limit (a 82 KB MCAP can
declare tiny chunks that inflate to gigabytes). :func:`check_mcap` walks the file's records itself,
once, streaming (one :data:`READ_STEP` piece in memory at a time), and refuses the file with one
:class:`~mmds.errors.MmdsRuntimeError` line unless every compressed chunk

- declares at most :data:`MAX_CHUNK_BYTES` uncompressed,
- inflates (zstd or lz4, stopped at the declared size + 1 byte) to exactly its declared size,
- and all of them together declare at most :func:`inflate_budget` of the file's size,

and every index a reader seeks by (the footer's summary offset, each chunk index) points at a chunk
the walk checked. Chunks a library cannot read (unknown compression, a record running past the end)
are left to that library's own error. The ROS 1 / ROS 2 bag checks
(:mod:`mmds.rosimport.bounded`) use the same limits and :func:`inflated_size`.
"""

from __future__ import annotations

import bz2
import io
import struct
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import BinaryIO, Protocol

import lz4.frame

from mmds.errors import MmdsRuntimeError

try:  # the zstd rosbags itself uses (Python 3.14's compression.zstd, else its backport)
    from compression import zstd  # type: ignore[import-not-found]
except ImportError:  # pragma: no cover - Python < 3.14
    from backports import zstd  # type: ignore[import-not-found,no-redef]

MiB = 2**20
MAX_CHUNK_BYTES = 256 * MiB
"""Bytes one chunk (or one compressed ROS 2 message) may declare or inflate to. Recorders cut chunks
at ~0.75-4 MiB, but a chunk holds at least one whole message: 256 MiB fits an uncompressed 8K RGB
image (100 MB) with room; it is also the most a reader holds inflated per chunk."""
MAX_INFLATE_RATIO = 100
"""Inflated bytes per byte of file. Real robot data (camera images, point clouds, IMU) compresses
2-10x with lz4 / zstd, simulated renders rarely 50x; zstd's own ceiling is ~32,000x (runs of zeros)."""
MIN_INFLATE_BUDGET = 256 * MiB
"""Inflated bytes any file may reach whatever its size (one :data:`MAX_CHUNK_BYTES`): small files of
very compressible data (tests, constant simulated images) are not refused by the ratio."""
READ_STEP = 1 * MiB
"""Bytes read from the file, and inflated, per step: the pre-flight's memory per open stream."""

MCAP_MAGIC = b"\x89MCAP0\r\n"
_FIX = "do not import it (a decompression bomb or a corrupt file); re-record it or get it again from its source"


def inflate_budget(file_bytes: int) -> int:
    """The inflated bytes a file of ``file_bytes`` bytes may declare in all: max(256 MiB, 100 x size)."""
    return max(MIN_INFLATE_BUDGET, MAX_INFLATE_RATIO * file_bytes)


def refuse(where: object, what: str, fix: str = _FIX) -> MmdsRuntimeError:
    """The one-line refusal: ``where`` (file, and chunk / offset), what is wrong, what to do."""
    return MmdsRuntimeError(f"{where}: refused: {what}; {fix}")


class Budget:
    """The declared inflated bytes of one file, against :func:`inflate_budget` of its size."""

    def __init__(self, name: object, file_bytes: int) -> None:
        self.name, self.file_bytes, self.allowed, self.total = name, file_bytes, inflate_budget(file_bytes), 0

    def take(self, n: int, where: str) -> None:
        """Count ``n`` more inflated bytes for ``where``; refuse past the budget."""
        if n > MAX_CHUNK_BYTES:
            raise refuse(f"{self.name}: {where}", f"declares {n:,} bytes uncompressed, above the "
                         f"{MAX_CHUNK_BYTES // MiB} MiB limit per chunk (mmds MAX_CHUNK_BYTES)")
        self.total += n
        if self.total > self.allowed:
            raise refuse(f"{self.name}: {where}", f"the file would inflate to more than {self.allowed:,} bytes "
                         f"({MAX_INFLATE_RATIO}x its {self.file_bytes:,} bytes, at least "
                         f"{MIN_INFLATE_BUDGET // MiB} MiB; mmds MAX_INFLATE_RATIO)")


class _Decompressor(Protocol):
    eof: bool
    needs_input: bool
    unused_data: bytes

    def decompress(self, data: bytes, max_length: int = -1) -> bytes: ...


DECOMPRESSORS: dict[str, Callable[[], _Decompressor]] = {
    "zstd": zstd.ZstdDecompressor, "lz4": lz4.frame.LZ4FrameDecompressor, "bz2": bz2.BZ2Decompressor}


class InflateError(Exception):
    """Raised by :func:`inflated_size`: the data inflates past ``limit``, or is corrupt / cut short."""


def inflated_size(pieces: Iterable[bytes], codec: str, limit: int) -> int:
    """The inflated size of the compressed stream ``pieces`` (concatenated frames count together),
    inflating at most :data:`READ_STEP` bytes at a time and stopping once past ``limit`` bytes."""
    new = DECOMPRESSORS[codec]
    total, d, fed = 0, new(), False
    try:
        for piece in pieces:
            data = piece
            while data or not d.needs_input:
                if d.eof:  # one frame done: what follows is the next frame
                    data, d, fed = d.unused_data + data, new(), False
                    continue
                fed = fed or bool(data)
                total += len(d.decompress(data, READ_STEP))
                data = b""
                if total > limit:
                    raise InflateError(f"inflates past {limit:,} bytes")
                if d.eof and not d.unused_data:
                    d, fed = new(), False
                    break
    except InflateError:
        raise
    except Exception as exc:  # noqa: BLE001 - each codec raises its own error type for corrupt data
        raise InflateError(f"corrupt {codec} data ({type(exc).__name__}: {str(exc)[:80]})") from None
    if fed and not d.eof:
        raise InflateError(f"its {codec} data ends early")
    return total


class Source:
    """A file read forward: ``pos`` (bytes read or skipped), ``limit`` (refuse past it, for an inflating
    stream) and the last 37 bytes read (where an MCAP footer is)."""

    def __init__(self, fh: BinaryIO, name: object, seekable: bool, limit: int | None = None) -> None:
        self.fh, self.name, self.seekable, self.limit, self.pos, self.tail = fh, name, seekable, limit, 0, b""

    def read(self, n: int) -> bytes:
        """Up to ``n`` bytes (fewer at the end); ``n`` is at most :data:`READ_STEP` or known to be small."""
        b = self.fh.read(n)
        self.pos += len(b)
        self.tail = b[-37:] if len(b) >= 37 else (self.tail + b)[-37:]
        if self.limit is not None and self.pos > self.limit:
            raise refuse(self.name, f"inflates to more than {self.limit:,} bytes ({MAX_INFLATE_RATIO}x its size, "
                         f"at least {MIN_INFLATE_BUDGET // MiB} MiB; mmds MAX_INFLATE_RATIO)")
        return b

    def pieces(self, n: int) -> Iterator[bytes]:
        """The next ``n`` bytes in pieces of at most :data:`READ_STEP` (stops early at the end)."""
        while n > 0:
            b = self.read(min(n, READ_STEP))
            if not b:
                return
            n -= len(b)
            yield b

    def skip(self, n: int) -> None:
        if self.seekable:
            self.pos = self.fh.seek(n, io.SEEK_CUR)
        else:
            for _ in self.pieces(n):
                pass


def _u64(b: bytes, at: int = 0) -> int:
    return struct.unpack_from("<Q", b, at)[0]


def _u32(b: bytes, at: int = 0) -> int:
    return struct.unpack_from("<I", b, at)[0]


def check_chunk(src: Source, budget: Budget, where: str, codec: str, declared: int, n_in: int) -> None:
    """Inflate the next ``n_in`` bytes of ``src`` (a ``codec`` chunk declaring ``declared`` bytes),
    refusing unless it inflates to exactly ``declared``; ``codec`` '' / 'none': nothing to inflate."""
    if codec in ("", "none"):
        src.skip(n_in)
        return
    if codec not in DECOMPRESSORS:  # the reading library refuses it itself
        src.skip(n_in)
        return
    budget.take(declared, where)
    try:
        got = inflated_size(src.pieces(n_in), codec, declared)
    except InflateError as exc:
        raise refuse(f"{budget.name}: {where}", f"its {codec} data {exc} (declared {declared:,})") from None
    if got != declared:
        raise refuse(f"{budget.name}: {where}", f"its {codec} data inflates to {got:,} bytes, not the "
                     f"declared {declared:,}")


def walk_mcap(src: Source, budget: Budget, size: int | None) -> None:
    """Check every chunk of the MCAP stream ``src`` (after its magic) and that every chunk index and
    the footer's summary offset point where the walk found a checked chunk / record. ``size``: the
    file's size when ``src`` is seekable (the footer is then read where readers read it)."""
    offsets: set[int] = set()
    chunks: dict[int, tuple[str, int, int]] = {}  # offset -> compression, compressed size, uncompressed size
    indexes: list[tuple[int, str, int, int]] = []
    while True:
        off = src.pos
        head = src.read(9)
        if len(head) < 9:
            break
        op, length = head[0], _u64(head, 1)
        if size is not None and off + 9 + length > size:
            break  # runs past the end: readers report the truncation
        offsets.add(off)
        end = off + 9 + length
        if op == 0x06 and length >= 40:  # Chunk
            fixed = src.read(32)
            usize, clen = _u64(fixed, 16), _u32(fixed, 28)
            comp = src.read(min(clen, length - 32)).decode("utf-8", "replace")
            n_in = _u64(src.read(8).ljust(8, b"\xff"))
            if 40 + clen + n_in > length:
                raise refuse(budget.name, f"chunk at byte {off} is malformed (its data runs past the record)")
            check_chunk(src, budget, f"chunk at byte {off}", comp, usize, n_in)
            chunks[off] = (comp, n_in, usize)
        elif op == 0x08 and 48 <= length <= READ_STEP:  # ChunkIndex (small: offsets per channel)
            rec = src.read(length)
            try:
                at = 36 + _u32(rec, 32) + 8
                clen = _u32(rec, at)
                comp = rec[at + 4:at + 4 + clen].decode("utf-8", "replace")
                indexes.append((_u64(rec, 16), comp, _u64(rec, at + 4 + clen), _u64(rec, at + 12 + clen)))
            except struct.error:
                raise refuse(budget.name, f"chunk index at byte {off} is malformed") from None
        elif op == 0x08:
            raise refuse(budget.name, f"chunk index at byte {off} is {length:,} bytes long")
        if src.pos < end:
            src.skip(end - src.pos)
    for pos, comp, n_in, usize in indexes:
        if chunks.get(pos) != (comp, n_in, usize):
            raise refuse(budget.name, f"a chunk index points at byte {pos}, not at a chunk as it describes")
    if size is not None:
        src.fh.seek(max(0, size - 37))
        tail = src.fh.read(37)
    else:
        tail = src.tail
    if len(tail) == 37 and tail[:9] == b"\x02\x14" + bytes(7) and tail[-8:] == MCAP_MAGIC:
        start = _u64(tail, 9)
        if start and start not in offsets:
            raise refuse(budget.name, f"its footer's summary offset {start} is not at a record")


def check_mcap(path: str | Path) -> None:
    """Refuse the MCAP file ``path`` unless its chunks inflate within the limits (module docstring);
    a file that is not MCAP passes (its reader reports it). Reads the file once, streaming."""
    p = Path(path)
    with p.open("rb") as fh:
        size = fh.seek(0, io.SEEK_END)
        fh.seek(0)
        src = Source(fh, p, seekable=True)
        if src.read(8) != MCAP_MAGIC:
            return
        walk_mcap(src, Budget(p, size), size)
