"""The vehicle's ``time_boot_ms``: simulated time while the plant steps, the wall clock while it is held.

A SITL autopilot counts simulated time, so a flight's plots line up with its
physics. But a lockstep plant is held until the first arm (and again after a
disarm), and simulated time stands still then; a clock that stood still
would tell a ground station the vehicle had frozen. So while the flight
clock advances the boot clock follows it step for step, and once it has not
advanced for ``hold_after_s`` while the vehicle is disarmed, the boot clock
runs on the wall clock from where it was. Armed, it stays with simulated
time: a plant that stops stepping in flight stops the clock, as a stalled
simulator stops an ArduPilot SITL's (ground stations read that as "not
stepping"). It starts at 0 when the autopilot starts and never goes back.

Telemetry only: nothing that flies reads it, so lockstep stays exact.
"""

from __future__ import annotations

import time
from collections.abc import Callable


class BootClock:
    def __init__(self, hold_after_s: Callable[[], float] = lambda: 1.0, wall: Callable[[], float] = time.monotonic):
        self.hold_after_s = hold_after_s
        self.wall = wall
        self._value_s = 0.0  # the clock at the last reading
        self._read_wall_s = wall()  # wall time of the last reading
        self._flight_s: float | None = None  # flight time at the last reading
        self._advanced_wall_s: float | None = None  # wall time the flight clock last advanced

    def seconds(self, flight_time_s: float | None, armed: bool = False) -> float:
        """The boot clock now, given the vehicle's current flight time (None: no plant data yet)."""
        now = self.wall()
        stepping = False
        if flight_time_s is not None and self._flight_s is not None and flight_time_s > self._flight_s:
            self._value_s += flight_time_s - self._flight_s
            self._advanced_wall_s = now
            stepping = True
        elif self._advanced_wall_s is not None and now - self._advanced_wall_s <= self.hold_after_s():
            stepping = True  # between two steps: simulated time has not moved yet
        if not stepping and not armed:
            self._value_s += max(0.0, now - self._read_wall_s)
        if flight_time_s is not None and (self._flight_s is None or flight_time_s > self._flight_s):
            self._flight_s = flight_time_s
        self._read_wall_s = now
        return self._value_s

    def stepping(self) -> bool:
        """Whether simulated time advanced within ``hold_after_s`` (as of the last reading)."""
        return self._advanced_wall_s is not None and self._read_wall_s - self._advanced_wall_s <= self.hold_after_s()
