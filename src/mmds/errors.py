"""The one exception type for user mistakes.

Anything a user can fix (a bad option, an unknown task, a missing file) raises
:class:`MmdsError` with a one-line message that names the problem and the fix.
The CLI prints that line and exits with status 2, without a traceback.
"""

from __future__ import annotations


class MmdsError(ValueError):
    """A user-facing error: the message is one line that says what to change."""


def choose(kind: str, value: object, options: list[str] | tuple[str, ...], hint: str = "") -> MmdsError:
    """Build the standard "unknown X" error listing the valid choices."""
    shown = ", ".join(map(str, options[:12])) + (", ..." if len(options) > 12 else "")
    extra = f" ({hint})" if hint else ""
    return MmdsError(f"unknown {kind} {value!r}: choose one of {shown}{extra}")
