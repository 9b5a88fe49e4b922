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

    def __enter__(self) -> "Ticker":
        self._thread = threading.Thread(target=self._run, name="ticker", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._done.set()
        if self._thread is not None:
            self._thread.join()
