"""Faults the vehicle survives: counted by kind, the first of each kind logged and reported once.

Every service boundary (a GCS message handler, the sim link, the flight-data
recorder, housekeeping) runs behind :meth:`FaultLog.guard`: an exception there
is a fault of its kind, never the end of the loop or the process.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable

log = logging.getLogger("autopilot.faults")
MAV_SEVERITY_WARNING = 4


class FaultLog:
    def __init__(self, report: Callable[[int, str], None] = lambda severity, text: None):
        self.report = report
        self.counts: Counter[str] = Counter()

    def count(
        self, kind: str, text: str, severity: int = MAV_SEVERITY_WARNING, exc: BaseException | None = None
    ) -> None:
        """One more fault of ``kind``; the first is logged (with its traceback) and reported."""
        first = kind not in self.counts
        self.counts[kind] += 1
        if first:
            log.warning("%s (further ones are counted, not reported)", text, exc_info=exc)
            try:
                self.report(severity, text)
            except Exception:  # reporting must not become a fault of its own
                log.exception("could not report a fault")

    def guard(self, kind: str, fn: Callable, *args, **kwargs):
        """``fn(*args, **kwargs)``; an exception is counted as a fault of ``kind`` and None returned."""
        try:
            return fn(*args, **kwargs)
        except Exception as exc:
            self.count(f"{kind}: {type(exc).__name__}", f"{kind} failed ({type(exc).__name__}): dropped", exc=exc)
            return None

    def as_dict(self) -> dict[str, int]:
        return dict(self.counts)
