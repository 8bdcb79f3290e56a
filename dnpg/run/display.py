"""The progress of a run on stderr (``dnpg sim``, ``dnpg run``, the baseline): a rich progress bar with the rate,
the time left and the live fields on a terminal; a plain timestamped line every few seconds otherwise (CI, logs);
nothing with ``--quiet``. ``update`` is called once per round: it costs a clock read unless it is time to draw
(at most ``refresh_per_second`` times a second on a terminal, every ``every_s`` seconds otherwise)."""
from __future__ import annotations

import atexit
import sys
import time


class Display:
    def __init__(self, total: int, label: str, enabled: bool = True, stream=None, every_s: float = 5.0,
                 refresh_per_second: float = 4.0, clock=time.monotonic):
        self.total, self.label, self.enabled, self.clock = total, label, enabled, clock
        self.stream = stream or sys.stderr
        self.tty = enabled and self.stream.isatty()
        self.every_s = 1.0 / refresh_per_second if self.tty else every_s
        self.t0 = clock()
        self.last = -float("inf")
        self.pending: tuple[int, dict] | None = None  # the last update not drawn yet (drawn by close)
        self.bar = None
        if self.tty:
            self._start_bar()

    def _start_bar(self) -> None:
        from rich.console import Console
        from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                                   TimeRemainingColumn)
        self.bar = Progress(TextColumn("{task.description}"), BarColumn(bar_width=30), MofNCompleteColumn(),
                            TextColumn("{task.fields[rate]} rounds/s"), TimeElapsedColumn(), TextColumn("eta"),
                            TimeRemainingColumn(), TextColumn("{task.fields[extra]}"),
                            console=Console(file=self.stream), auto_refresh=False, get_time=self.clock)
        self.task = self.bar.add_task(self.label, total=self.total, rate="-", extra="")
        self.bar.start()
        atexit.register(self.close)  # an exception before close (Ctrl-C): the cursor is shown again at exit

    def update(self, done: int, **fields) -> None:
        if not self.enabled:
            return
        now = self.clock()
        if now - self.last < self.every_s and done < self.total:
            self.pending = (done, fields)
            return
        self.last, self.pending = now, None
        self._draw(now, done, fields)

    def _draw(self, now: float, done: int, fields: dict) -> None:
        elapsed = now - self.t0
        rate = done / elapsed if elapsed > 0 else 0.0
        extra = " ".join(f"{k}={v}" for k, v in fields.items())
        if self.bar is not None:
            self.bar.update(self.task, completed=done, rate=f"{rate:.1f}", extra=extra)
            self.bar.refresh()
            return
        eta = f"{(self.total - done) / rate:.0f}s" if rate > 0 else "-"
        stamp = time.strftime("%Y-%m-%d %H:%M:%S")
        self.stream.write(f"{stamp} {self.label} {done}/{self.total} {rate:.1f} rounds/s eta {eta} {extra}".rstrip()
                          + "\n")
        self.stream.flush()

    def close(self) -> None:
        """Draw the last update if it was skipped and, on a terminal, leave the bar where it is; safe to call twice."""
        if self.pending is not None and self.bar is not None:
            self._draw(self.clock(), *self.pending)
        self.pending = None
        if self.bar is not None:
            self.bar.stop()
            self.bar = None
            atexit.unregister(self.close)
