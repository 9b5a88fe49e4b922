"""Truth-trajectory log: CSV written as it goes (survives a crash), or npz at close."""
from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from morph_core.atomic import write_atomic
from morph_core.simlink import ActuatorCommand

COLUMNS = ("time_s", "V_m_s", "alpha_rad", "theta_rad", "q_rad_s", "alt_m", "track_m",
           "elevator_rad", "throttle_pct", "span",
           "cmd_elevator_rad", "cmd_throttle_pct", "cmd_span")
_FLUSH_EVERY = 100


class TruthRecorder:
    """One row per physics step: truth state, applied actuators, accepted demand."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        suffix = self.path.suffix.lower()
        if suffix not in (".csv", ".npz"):
            raise ValueError(f"truth log must end in .csv or .npz, got {self.path.name!r}")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._rows: list[tuple[float, ...]] = []
        self._csv = None
        if suffix == ".csv":
            self._fh = self.path.open("w", newline="")
            self._csv = csv.writer(self._fh)
            self._csv.writerow(COLUMNS)
        self.count = 0

    def record(self, time_us: int, state, track_m: float, applied: ActuatorCommand,
               demand: ActuatorCommand) -> None:
        row = (time_us / 1e6, *state, track_m,
               applied.elevator_rad, applied.throttle_pct, applied.span_ratio,
               demand.elevator_rad, demand.throttle_pct, demand.span_ratio)
        self.count += 1
        if self._csv is not None:
            self._csv.writerow([repr(float(v)) for v in row])
            if self.count % _FLUSH_EVERY == 0:
                self._fh.flush()
        else:
            self._rows.append(row)

    def close(self) -> None:
        if self._csv is not None:
            self._fh.close()
            self._csv = None
            return
        if self._rows is None:
            return
        data = np.array(self._rows, dtype=float).reshape(-1, len(COLUMNS))
        buf = io.BytesIO()
        np.savez(buf, **{c: data[:, i] for i, c in enumerate(COLUMNS)})
        write_atomic(self.path, buf.getvalue())   # a reader never sees half a file
        self._rows = None


def load_truth_log(path: str | Path) -> dict[str, np.ndarray]:
    """Read a truth log (either format) as columns."""
    path = Path(path)
    if path.suffix.lower() == ".npz":
        with np.load(path, allow_pickle=False) as z:
            return {c: z[c] for c in COLUMNS}
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return {c: data[:, i] for i, c in enumerate(COLUMNS)}
