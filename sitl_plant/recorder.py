"""Truth-trajectory log: CSV written as it goes (survives a crash), or npz at close."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from morph_core.columnlog import ColumnLog, load_columns
from morph_core.simlink import ActuatorCommand

COLUMNS = ("time_s", "V_m_s", "alpha_rad", "theta_rad", "q_rad_s", "alt_m", "track_m",
           "elevator_rad", "throttle_pct", "span",
           "cmd_elevator_rad", "cmd_throttle_pct", "cmd_span")


class TruthRecorder:
    """One row per physics step: truth state, applied actuators, accepted demand."""

    def __init__(self, path: str | Path):
        self._log = ColumnLog(path, COLUMNS)
        self.path = self._log.path

    @property
    def count(self) -> int:
        return self._log.count

    def record(self, time_us: int, state, track_m: float, applied: ActuatorCommand,
               demand: ActuatorCommand) -> None:
        self._log.record((time_us / 1e6, *state, track_m,
                          applied.elevator_rad, applied.throttle_pct, applied.span_ratio,
                          demand.elevator_rad, demand.throttle_pct, demand.span_ratio))

    def close(self) -> None:
        self._log.close()


def load_truth_log(path: str | Path) -> dict[str, np.ndarray]:
    """Read a truth log (either format) as columns."""
    return load_columns(path, COLUMNS)
