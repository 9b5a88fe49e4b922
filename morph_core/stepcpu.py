"""CPU and wall time per control step of one thread, for benchmarks.

A lockstep flight's wall time per step depends on how soon each process gets a core back; the CPU time
its loop thread spends per step does not (much). The thread's clock and the wall clock are read at the
first step and every ``every``-th one after it (a read costs a system call, ~0.5 us), so what comes before
the flight (start-up, waiting to be armed) and after it (the process's exit) is not counted, and neither is
any other thread of the process. The wall time per step between those samples is the loop's own pace:
what a lockstep flight's steps cost, without the fixed costs of starting and ending one.
"""

from __future__ import annotations

import time


class StepCpu:
    """:meth:`tick` once per step with the steps taken so far; :meth:`as_dict` then says the thread's CPU
    microseconds per step between the first and the last sample, and the wall microseconds per step between
    them (never read by anything that flies: a benchmark's figure)."""

    def __init__(self, every: int = 1000):
        self.every = every
        self._first: tuple[int, float, float] | None = None  # (steps, thread CPU s, wall s)
        self._last: tuple[int, float, float] | None = None

    def tick(self, steps: int) -> None:
        if (steps - 1) % self.every == 0:
            sample = (steps, time.thread_time(), time.perf_counter())
            if self._first is None:
                self._first = sample
            self._last = sample

    def as_dict(self) -> dict:
        if self._first is None or self._last is None or self._last[0] == self._first[0]:
            return {"steps": 0, "us_per_step": None, "wall_us_per_step": None}
        steps = self._last[0] - self._first[0]
        return {
            "steps": steps,
            "us_per_step": 1e6 * (self._last[1] - self._first[1]) / steps,
            "wall_us_per_step": 1e6 * (self._last[2] - self._first[2]) / steps,
        }
