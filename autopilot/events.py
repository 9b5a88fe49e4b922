"""What the vehicle reports, queued in order until the loop sends it.

The vehicle's parts say things (STATUSTEXT) and report mission items reached while they run; the loop
drains the queue after every control step, every GCS message and every housekeeping tick and sends
each event on the GCS links. So nothing is wired into the vehicle after it is built, and the vehicle
runs the same with no loop at all (an in-process flight, a test reading the queue). This is the
publish-and-poll of PX4's navigator and mavlink modules, and ArduPilot's queued ``send_text``.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass

log = logging.getLogger("autopilot")


@dataclass(frozen=True)
class Text:
    severity: int  # MAV_SEVERITY
    text: str


@dataclass(frozen=True)
class Reached:
    seq: int  # the mission item reached


class VehicleEvents:
    """A queue of :class:`Text` and :class:`Reached`, oldest first; thread-safe to append to."""

    def __init__(self) -> None:
        self._queue: deque[Text | Reached] = deque()

    def say(self, severity: int, text: str) -> None:
        """Log ``text`` and queue it for the ground stations."""
        log.info("%s", text)
        self.send(severity, text)

    def send(self, severity: int, text: str) -> None:
        """Queue ``text`` for the ground stations only (its sender logs in its own words)."""
        self._queue.append(Text(severity, text))

    def reached(self, seq: int) -> None:
        self._queue.append(Reached(seq))

    def __bool__(self) -> bool:
        return bool(self._queue)

    def drain(self) -> list[Text | Reached]:
        """Every event queued so far, oldest first, and the queue empty."""
        out = []
        while self._queue:
            out.append(self._queue.popleft())
        return out

    def texts(self) -> list[str]:
        """Drain, keeping the texts only (tests and in-process flights)."""
        return [e.text for e in self.drain() if isinstance(e, Text)]
