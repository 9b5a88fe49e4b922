"""The autopilot's flight log: what it measured and commanded at every control step.

This is the flight data of the learning stage: states and actual actuator
positions as they came over the sim link (the MAVLink path of a real flight).
"""
from __future__ import annotations

import numpy as np

from morph_core.columnlog import ColumnLog, load_columns

COLUMNS = ("time_s", "V_m_s", "alpha_rad", "theta_rad", "q_rad_s", "alt_m",
           "elevator_rad", "throttle_pct", "span",          # actual positions, applied over the last step
           "cmd_elevator_rad", "cmd_throttle_pct", "cmd_span")


def flight_row(step, cmd) -> tuple[float, ...]:
    """One control step in COLUMNS order."""
    a = step.actuators
    return (step.time_us / 1e6, *step.state, a.elevator_rad, a.throttle_pct, a.span_ratio,
            cmd.elevator_rad, cmd.throttle_pct, cmd.span_ratio)


class FlightLog:
    def __init__(self, path):
        self._log = ColumnLog(path, COLUMNS)

    def record(self, step, cmd) -> None:
        self._log.record(flight_row(step, cmd))

    def close(self) -> None:
        self._log.close()


class FlightRing:
    """The last ``capacity`` rows in COLUMNS order, oldest dropped, without copying on append."""

    def __init__(self, capacity: int):
        self._data = np.zeros((capacity, len(COLUMNS)))
        self._n = 0

    def append(self, row) -> None:
        self._data[self._n % len(self._data)] = row
        self._n += 1

    def extend(self, rows: np.ndarray) -> None:
        cap = len(self._data)
        rows = np.asarray(rows, dtype=float)[-cap:]
        idx = (self._n + np.arange(len(rows))) % cap
        self._data[idx] = rows
        self._n += len(rows)

    def __len__(self) -> int:
        return min(self._n, len(self._data))

    def rows(self) -> np.ndarray:
        """The rows held, oldest first (a copy)."""
        cap = len(self._data)
        return self._data[:self._n].copy() if self._n <= cap else np.roll(self._data, -(self._n % cap), axis=0)

    def columns(self) -> dict[str, np.ndarray]:
        rows = self.rows()
        return {name: rows[:, i] for i, name in enumerate(COLUMNS)}


def load_flight_log(path):
    return load_columns(path, COLUMNS)
