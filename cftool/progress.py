"""The one Rich progress bar of the long commands (collect, evaluate, training).

A bar reads ``label  ━━━━━  done/total  <the caller's text columns>  elapsed  remaining``; the
text columns are Rich templates over the task's fields (``"success {task.fields[success]}"``),
given their first values at start and new ones with every :meth:`ProgressBar.update`. Redraws
closer together than ``every_s`` seconds are skipped unless forced, so a caller may report every
step. Rich is imported when a bar starts: importing this module costs nothing (``cftool --help``).
"""

from __future__ import annotations

import time
from typing import Any


class ProgressBar:
    """One task's bar on ``console`` (a new stderr console by default), not removed when it stops."""

    def __init__(
        self,
        label: str,
        total: int,
        texts: tuple[str, ...],
        console=None,
        bold: bool = True,
        every_s: float = 0.0,
    ):
        self.label, self.total, self.texts = label, total, texts
        self.console, self.bold, self.every_s = console, bold, every_s
        self._progress = None
        self._task = None
        self._last = 0.0

    @property
    def started(self) -> bool:
        return self._progress is not None

    def start(self, completed: int = 0, **fields: Any) -> ProgressBar:
        """Draw the bar at ``completed`` of :attr:`total`, with the text columns' first ``fields``."""
        from rich.console import Console
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        self._progress = Progress(
            TextColumn("[bold]{task.description}" if self.bold else "{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            *(TextColumn(text) for text in self.texts),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=self.console if self.console is not None else Console(stderr=True),
            transient=False,
        )
        self._task = self._progress.add_task(self.label, total=self.total, completed=completed, **fields)
        self._progress.start()
        return self

    def due(self, force: bool = False) -> bool:
        """Whether a redraw is due now (``every_s`` since the last one, or forced); a due redraw
        restarts the interval, so call :meth:`update` when this says True."""
        if self._progress is None:
            return False
        now = time.perf_counter()
        if force or self.every_s <= 0 or now - self._last > self.every_s:
            self._last = now
            return True
        return False

    def update(self, completed: int, force: bool = False, **fields: Any) -> None:
        """Move the bar to ``completed`` with new field values, if a redraw is :meth:`due`."""
        if self.due(force):
            self.draw(completed, **fields)

    def draw(self, completed: int, **fields: Any) -> None:
        """Redraw now, whatever the interval (after a :meth:`due` that said True)."""
        if self._progress is not None:
            self._progress.update(self._task, completed=completed, **fields)

    def stop(self) -> None:
        """Leave the bar as it stands on the console (a bar never started, or stopped, is ignored)."""
        if self._progress is not None:
            self._progress.stop()
            self._progress = None

    def __enter__(self) -> ProgressBar:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
