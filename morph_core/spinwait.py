"""A short busy wait before a blocking one, for the two ends of a lockstep link.

In lockstep the plant and the autopilot take turns: each waits for the other's datagram, which
comes a few hundred microseconds later. A wait that blocks puts the process to sleep, and the
peer's ``send`` has to wake it; on a virtual machine that wake-up is an interrupt to an idle
virtual CPU, measured on the 2-core machines this is developed on at ~80 us in the sender's
``send`` plus the sleeper's own wake-up, twice per step. Polling the socket for a while instead
keeps the receiver awake: the datagram is read microseconds after it is sent, and the send is
cheap.

Polling only pays while each process has a core of its own. On a machine busy with other work
it takes the core from the peer it waits for, so :class:`SpinWait` gives up by itself:

- a poll that comes back late (more than ``preempted_s`` after the one before: the process was
  descheduled) ends the wait's polling at once, and the wait blocks;
- after ``misses_to_rest`` waits in a row whose polling ended so, or without an answer within
  ``budget_s`` (the peer takes longer, or is not there), the next ``rest_waits`` waits block at
  once; so do they after ``LATE_TO_REST`` late polls within ``WINDOW_WAITS`` waits, answered or
  not (a core shared with other work, where the peer still answers in time now and then). On an
  idle machine a poll comes back late about once in a thousand waits (another thread of the
  process, an interrupt): that is no reason to stop.

It decides how the process waits, never what it reads: the same datagrams are taken in the same
order as by a blocking wait, so a lockstep flight is the same with or without it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")

DEFAULT_BUDGET_US = 1000
PREEMPTED_S = 300e-6
REST_WAITS = 200
MISSES_TO_REST = 4
# late polls per window of waits that make it rest: an idle machine gives about one per thousand waits
WINDOW_WAITS = 64
LATE_TO_REST = 2


class SpinWait:
    """``poll()`` until it gives something, for at most ``budget_s``; None when it gave nothing."""

    def __init__(
        self,
        budget_s: float,
        *,
        preempted_s: float = PREEMPTED_S,
        rest_waits: int = REST_WAITS,
        misses_to_rest: int = MISSES_TO_REST,
        clock: Callable[[], float] = time.perf_counter,
    ):
        if not budget_s >= 0.0:
            raise ValueError(f"a spin budget is a time of zero or more seconds, got {budget_s}")
        self.budget_s = budget_s
        self.preempted_s = preempted_s
        self.rest_waits = rest_waits
        self.misses_to_rest = misses_to_rest
        self.clock = clock
        self.spins = 0  # waits that polled
        self.hits = 0  # of them, the ones the poll answered
        self.preempted = 0  # ... that stopped because the process lost its core
        self.rests = 0  # times it stopped polling for rest_waits waits
        self._misses = 0
        self._rest = 0
        self._window = 0  # waits that polled in this window
        self._late = 0  # of them, the ones with a late poll

    def wait(self, poll: Callable[[], T]) -> T | None:
        if self.budget_s == 0.0:
            return None
        if self._rest:
            self._rest -= 1
            return None
        self.spins += 1
        self._window += 1
        clock = self.clock
        before = clock()
        end = before + self.budget_s
        while True:
            got = poll()
            now = clock()
            late = now - before > self.preempted_s
            if late:
                self.preempted += 1
                self._late += 1
            if got:
                self.hits += 1
                self._misses = 0
                self._judge_window()
                return got
            if late or now >= end:
                self._misses += 1
                if self._misses >= self.misses_to_rest:
                    self._stop_for_a_while()
                else:
                    self._judge_window()
                return None
            before = now

    def _judge_window(self) -> None:
        """Rest once a window has seen LATE_TO_REST late polls (the core is shared, if not every time)."""
        if self._late >= LATE_TO_REST:
            self._stop_for_a_while()
        elif self._window >= WINDOW_WAITS:
            self._window = self._late = 0

    def _stop_for_a_while(self) -> None:
        self._misses = self._window = self._late = 0
        self._rest = self.rest_waits
        self.rests += 1

    def stats(self) -> dict:
        return {
            "budget_us": round(self.budget_s * 1e6, 3),
            "spins": self.spins,
            "hits": self.hits,
            "preempted": self.preempted,
            "rests": self.rests,
        }
