"""A line now and then while something long and quiet runs, so a terminal is never silent for a minute."""

from __future__ import annotations

import sys
import threading
import time


class Ticker:
    """``with Ticker("bench: learning"):`` prints "bench: learning: still running, 20 s" every ``period_s``."""

    def __init__(self, what: str, period_s: float = 20.0, stream=None):
        self.what, self.period_s = what, period_s
        self.stream = stream if stream is not None else sys.stderr
        self._done = threading.Event()
        self._thread: threading.Thread | None = None

    def _run(self) -> None:
        t0 = time.monotonic()
        while not self._done.wait(self.period_s):
            print(f"{self.what}: still running, {time.monotonic() - t0:.0f} s", file=self.stream, flush=True)

    def __enter__(self) -> Ticker:
        self._thread = threading.Thread(target=self._run, name="ticker", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._done.set()
        if self._thread is not None:
            self._thread.join()


def _duration(s: float) -> str:
    s = max(0.0, s)
    if s < 90:
        return f"{s:.0f} s"
    if s < 5400:
        return f"{s / 60:.0f} min"
    return f"{s / 3600:.1f} h"


class ProgressBar:
    """``campaign: [#####.........] 120/720 cells, 1.9 cells/s, ETA 5 min`` on stderr.

    On a terminal the line is redrawn in place (at most every ``redraw_s``); elsewhere (a log file, CI) a
    new line every ``period_s``. The rate and the ETA count only work done in this run: cells found
    already done (``skip``) move the bar but not the rate.
    """

    def __init__(
        self,
        what: str,
        total: int,
        unit: str = "cells",
        stream=None,
        period_s: float = 20.0,
        redraw_s: float = 0.5,
        width: int = 24,
    ):
        self.what, self.total, self.unit, self.width = what, total, unit, width
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.every_s = redraw_s if self.tty else period_s
        self.done = self.skipped = 0
        self.note = ""
        self._t0 = time.monotonic()
        self._last = -1e9
        self._drawn: tuple | None = None

    def skip(self, n: int = 1) -> None:
        self.skipped += n
        self._draw()

    def advance(self, n: int = 1) -> None:
        self.done += n
        self._draw()

    def set_note(self, note: str) -> None:
        self.note = note
        self._draw(force=True)

    def eta_s(self) -> float | None:
        left = self.total - self.done - self.skipped
        elapsed = time.monotonic() - self._t0
        if self.done == 0 or elapsed <= 0:
            return None
        return left / (self.done / elapsed)

    def line(self) -> str:
        n = self.done + self.skipped
        filled = int(self.width * n / self.total) if self.total else self.width
        elapsed = time.monotonic() - self._t0
        rate = f", {self.done / elapsed:.2f} {self.unit}/s" if self.done and elapsed > 0 else ""
        eta = self.eta_s()
        tail = f", ETA {_duration(eta)}" if eta is not None and n < self.total else f", {_duration(elapsed)}"
        note = f" ({self.note})" if self.note else ""
        return (
            f"{self.what}: [{'#' * filled}{'.' * (self.width - filled)}] {n}/{self.total} {self.unit}{rate}{tail}{note}"
        )

    def _draw(self, force: bool = False) -> None:
        now = time.monotonic()
        state = (self.done, self.skipped, self.note)
        last = self.done + self.skipped >= self.total
        if state == self._drawn or not (force or last or now - self._last >= self.every_s):
            return
        self._last, self._drawn = now, state
        if self.tty:
            print(f"\r{self.line()}\x1b[K", end="", file=self.stream, flush=True)
        else:
            print(self.line(), file=self.stream, flush=True)

    def close(self) -> None:
        self._draw(force=True)
        if self.tty:
            print(file=self.stream, flush=True)
