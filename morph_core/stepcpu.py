"""CPU time per control step of one thread, for benchmarks: load-independent where wall time is not.

A lockstep flight's wall time per step depends on how soon each process gets a core back; the CPU time
its loop thread spends per step does not (much). The thread's clock is read at the first step and every
``every``-th one after it (a read costs a system call, ~0.5 us), so what comes before the flight (start-up,
waiting to be armed) and after it is not counted, and neither is any other thread of the process.
"""

from __future__ import annotations

import time


class StepCpu:
    """:meth:`tick` once per step with the steps taken so far; :meth:`as_dict` then says the thread's CPU
    microseconds per step between the first and the last sample."""

    def __init__(self, every: int = 1000):
        self.every = every
        self._first: tuple[int, float] | None = None
        self._last: tuple[int, float] | None = None

    def tick(self, steps: int) -> None:
        if (steps - 1) % self.every == 0:
            sample = (steps, time.thread_time())
            if self._first is None:
                self._first = sample
            self._last = sample

    def as_dict(self) -> dict:
        if self._first is None or self._last is None or self._last[0] == self._first[0]:
            return {"steps": 0, "us_per_step": None}
        steps = self._last[0] - self._first[0]
        return {"steps": steps, "us_per_step": 1e6 * (self._last[1] - self._first[1]) / steps}
