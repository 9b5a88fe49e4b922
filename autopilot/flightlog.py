"""The autopilot's flight log: what it measured and commanded at every control step.

This is the flight data of the learning stage: states, actual actuator
positions and the body specific force (accelerometer) as they came over the sim
link (the MAVLink path of a real flight). The specific force is what the
learning stage measures V' and alpha' from (:mod:`autopilot.learning.dataset`).
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from morph_core.columnlog import ColumnLog, load_columns

COLUMNS = (
    "time_s",
    "V_m_s",
    "alpha_rad",
    "theta_rad",
    "q_rad_s",
    "alt_m",
    "elevator_rad",
    "throttle_pct",
    "span",  # actual positions, applied over the last step
    "cmd_elevator_rad",
    "cmd_throttle_pct",
    "cmd_span",
    "accel_x_m_s2",
    "accel_z_m_s2",
)  # body specific force, x forward, z down
# Logs written before the accelerometer columns existed still load; without them the
# learning stage falls back to the derivative for V' and alpha' (and says so).
SPECIFIC_FORCE_COLUMNS = ("accel_x_m_s2", "accel_z_m_s2")
REQUIRED_COLUMNS = tuple(c for c in COLUMNS if c not in SPECIFIC_FORCE_COLUMNS)


def flight_row(step, cmd) -> tuple[float, ...]:
    """One control step in COLUMNS order."""
    a = step.actuators
    ax, _ay, az = step.accel_body_m_s2
    return (
        step.time_us / 1e6,
        *step.state,
        a.elevator_rad,
        a.throttle_pct,
        a.xi,
        cmd.elevator_rad,
        cmd.throttle_pct,
        cmd.xi,
        ax,
        az,
    )


class FlightLog:
    """``--flight-log``: a CSV is written 100 rows at a time, and by :meth:`flush` whatever is held (the
    loop's housekeeping calls it every :data:`autopilot.loop.FLIGHT_LOG_WRITE_S` of wall time). A crash,
    even ``kill -9``, leaves whole rows (:mod:`morph_core.columnlog`) and loses at most the last 99 and
    that much time of them; a control step only appends its row."""

    def __init__(self, path):
        self._log = ColumnLog(path, COLUMNS)

    def record(self, step, cmd) -> None:
        self._log.record(flight_row(step, cmd))

    def flush(self) -> None:
        """The rows held to the file now (nothing held: nothing written)."""
        self._log.flush()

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
        return self._data[: self._n].copy() if self._n <= cap else np.roll(self._data, -(self._n % cap), axis=0)

    def columns(self) -> dict[str, np.ndarray]:
        rows = self.rows()
        return {name: rows[:, i] for i, name in enumerate(COLUMNS)}


def load_flight_log(path) -> dict[str, np.ndarray]:
    """A flight log's columns; the specific-force columns only if the log has them."""
    path = Path(path)
    if path.suffix.lower() == ".npz":
        with np.load(path, allow_pickle=False) as z:
            present = set(z.files)
    else:
        with path.open(newline="") as fh:
            present = set(next(csv.reader(fh), []))
    missing = [c for c in REQUIRED_COLUMNS if c not in present]
    if missing:
        raise ValueError(f"{path} is not a flight log: no column(s) {', '.join(missing)}")
    wanted = COLUMNS if all(c in present for c in SPECIFIC_FORCE_COLUMNS) else REQUIRED_COLUMNS
    if path.suffix.lower() == ".npz":
        return load_columns(path, wanted)
    with path.open(newline="") as fh:
        header = next(csv.reader(fh))
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2).reshape(-1, len(header))
    return {c: data[:, header.index(c)] for c in wanted}
