"""A rich progress bar that appears only once work starts (so option errors print alone)."""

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
            self._bar = Progress(
                TextColumn(self.label),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn(self.unit),
                TimeElapsedColumn(),
                TextColumn("eta"),
                TimeRemainingColumn(),
                console=self.console,
            )
            self._bar.start()
            self._task = self._bar.add_task(self.label, total=self.total)
        self._bar.advance(self._task, n)

    def __exit__(self, *exc) -> None:
        if self._bar is not None:
            self._bar.stop()
