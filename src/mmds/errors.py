"""The exception types the CLI turns into one ``error:`` line.

Anything a user can fix by changing the command (a bad option, an unknown task, an occupied output
folder) raises :class:`MmdsError`: exit status 2. A failure while running (storage unreachable, a
corrupt download, a full disk, a decode error, a dataset locked by another writer) raises
:class:`MmdsRuntimeError`: exit status 1. Both carry a one-line message that names the problem
and the fix; ``mmds --debug ...`` also prints the traceback.
"""

from __future__ import annotations

import errno


class MmdsError(Exception):
    """A usage mistake: the message is one line that says what to change. Exit status 2.

    Not a ``ValueError``: code that catches a library's ``ValueError`` must not swallow mmds'
    own errors (a full disk is no ValueError either); catch :class:`MmdsError` by name."""

    exit_code = 2


class MmdsRuntimeError(MmdsError):
    """A failure while running (I/O, storage, decoding, a lock held elsewhere). Exit status 1."""

    exit_code = 1


def choose(kind: str, value: object, options: list[str] | tuple[str, ...], hint: str = "") -> MmdsError:
    """Build the standard "unknown X" error listing the valid choices."""
    shown = ", ".join(map(str, options[:12])) + (", ..." if len(options) > 12 else "")
    extra = f" ({hint})" if hint else ""
    return MmdsError(f"unknown {kind} {value!r}: choose one of {shown}{extra}")


def is_disk_full(exc: BaseException | None) -> bool:
    """True when ``exc`` or anything in its cause chain is "no space left" (libraries wrap it)."""
    seen = 0
    while exc is not None and seen < 10:
        if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
            return True
        if "No space left on device" in str(exc) or "Disk quota exceeded" in str(exc):
            return True
        exc, seen = exc.__cause__ or exc.__context__, seen + 1
    return False


def disk_full(exc: BaseException, where: object, then: str = "run again") -> MmdsRuntimeError | None:
    """The collect-style message for ENOSPC / EDQUOT anywhere in ``exc``'s chain, else None."""
    if is_disk_full(exc):
        return MmdsRuntimeError(f"disk full while writing to {where}: free some space, then {then}")
    return None
