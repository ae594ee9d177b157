"""A rich progress bar that appears only once work starts (so option errors print alone).

It stays on one line of an 80-column terminal: the label (which may hold a long path) is
shortened in the middle to what the counts, times and rate leave, never the counts.
"""

from __future__ import annotations

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.text import Text


class _RateColumn(ProgressColumn):
    """Items per second over the task so far."""

    def __init__(self, unit: str):
        super().__init__()
        self.unit = unit

    def render(self, task) -> Text:
        speed = task.finished_speed or task.speed
        return Text(f"{speed:6.1f} {self.unit}/s" if speed else f"   -- {self.unit}/s")


def shorten(text: str, width: int) -> str:
    """``text`` in at most ``width`` characters, elided in the middle (paths keep both ends)."""
    if len(text) <= width:
        return text
    if width <= 3:
        return text[:width]
    head = (width - 1) // 2
    return text[:head] + "…" + text[len(text) - (width - 1 - head):]


class LazyBar:
    """``with LazyBar(total, "frames") as advance: work(progress=advance)``."""

    def __init__(self, total: int, unit: str, label: str, console: Console, rate: bool = False):
        self.total, self.unit, self.label, self.console, self.rate = total, unit, label, console, rate
        self._bar: Progress | None = None
        self._task = None

    def __enter__(self):
        return self.advance

    def advance(self, n: int = 1) -> None:
        if self._bar is None:
            digits = len(str(self.total)) if self.total else 9
            counts = [MofNCompleteColumn(), TextColumn(self.unit), TextColumn("eta"), TimeRemainingColumn()]
            fixed = 2 * digits + 1 + len(self.unit) + 3 + 7 + (len(self.unit) + 9 if self.rate else 0)
            fixed += len(counts) + 1 + int(self.rate)  # one space between columns
            if self.console.width - fixed >= 40:  # room for the elapsed time too
                counts.insert(2, TimeElapsedColumn())
                fixed += 8
            room = max(self.console.width - fixed, 16)
            bar_width = max(min(room // 3, 30), 5)
            columns = [TextColumn(shorten(self.label, room - bar_width - 1)), BarColumn(bar_width=bar_width),
                       *counts]
            if self.rate:
                columns.append(_RateColumn(self.unit))
            self._bar = Progress(*columns, console=self.console)
            self._bar.start()
            self._task = self._bar.add_task(self.label, total=self.total)
        self._bar.advance(self._task, n)

    def __exit__(self, *exc) -> None:
        if self._bar is not None:
            self._bar.stop()
