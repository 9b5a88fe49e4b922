"""Truth-trajectory log: CSV written 100 rows at a time (:mod:`morph_core.columnlog`) and, by the server,
every :data:`sitl_plant.server.LOG_FLUSH_PERIOD_S` of wall time (real time or lockstep), so a crash, even
``kill -9``, leaves whole rows and loses at most the last 99 and that much time of them, and a reader of a
running plant's log is never further behind; or npz at close.

``V_m_s`` and ``alpha_rad`` are the air-relative airspeed and angle of attack. A plant
flying in a wind adds :data:`WIND_COLUMNS`: the total wind in earth axes (``wind_x_m_s``
along the track, + tailwind; ``wind_z_m_s`` + up) and the Dryden turbulence alone in body
axes (``gust_u_m_s`` along body x, ``gust_w_m_s`` along body z, down), all at the row's
time. Without a wind the log has the original columns only, byte for byte; the readers
give both kinds the wind columns (zero for a log without them).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from morph_core.columnlog import ColumnLog
from morph_core.simlink import ActuatorCommand

from .wind import WindSample

COLUMNS = (
    "time_s",
    "V_m_s",
    "alpha_rad",
    "theta_rad",
    "q_rad_s",
    "alt_m",
    "track_m",
    "elevator_rad",
    "throttle_pct",
    "span",
    "cmd_elevator_rad",
    "cmd_throttle_pct",
    "cmd_span",
)
WIND_COLUMNS = ("wind_x_m_s", "wind_z_m_s", "gust_u_m_s", "gust_w_m_s")
ALL_COLUMNS = COLUMNS + WIND_COLUMNS


class TruthRecorder:
    """One row per physics step: truth state, applied actuators, accepted demand (and the wind)."""

    def __init__(self, path: str | Path, *, wind: bool = False):
        self.wind = wind
        self._log = ColumnLog(path, ALL_COLUMNS if wind else COLUMNS)
        self.path = self._log.path

    @property
    def count(self) -> int:
        return self._log.count

    def record(
        self,
        time_us: int,
        state,
        track_m: float,
        applied: ActuatorCommand,
        demand: ActuatorCommand,
        wind: WindSample | None = None,
    ) -> None:
        row = (
            time_us / 1e6,
            *state,
            track_m,
            applied.elevator_rad,
            applied.throttle_pct,
            applied.xi,
            demand.elevator_rad,
            demand.throttle_pct,
            demand.xi,
        )
        if self.wind:
            w = wind or WindSample(0.0, 0.0, 0.0, 0.0)
            row += (w.x_m_s, w.z_m_s, w.gust_u_m_s, w.gust_w_m_s)
        self._log.record(row)

    def flush(self) -> None:
        self._log.flush()

    def close(self) -> None:
        self._log.close()


def _complete(cols: dict[str, np.ndarray], where: str) -> dict[str, np.ndarray]:
    missing = [c for c in COLUMNS if c not in cols]
    if missing:
        raise ValueError(f"{where}: no column(s) {', '.join(missing)}")
    rows = len(cols["time_s"])
    out = {c: cols[c] for c in COLUMNS}
    out.update({c: cols[c] if c in cols else np.zeros(rows) for c in WIND_COLUMNS})
    return out


def truth_columns_from_csv(data: bytes, where: str = "truth log") -> dict[str, np.ndarray]:
    """Columns of a truth CSV's text, by its header; a log of only a header gives empty columns."""
    header, _, body = data.partition(b"\n")
    names = header.decode("ascii", "replace").strip().split(",")
    if body.strip():
        table = np.loadtxt(io.BytesIO(body), delimiter=",", ndmin=2)
        if table.shape[1] != len(names):
            raise ValueError(f"{where}: {table.shape[1]} values a row under {len(names)} column names")
    else:
        table = np.zeros((0, len(names)))
    return _complete({c: table[:, i] for i, c in enumerate(names)}, where)


def load_truth_log(path: str | Path) -> dict[str, np.ndarray]:
    """Read a truth log (either format, with or without the wind columns) as columns."""
    path = Path(path)
    if path.suffix.lower() == ".npz":
        with np.load(path, allow_pickle=False) as z:
            return _complete({c: z[c] for c in z.files if c in ALL_COLUMNS}, str(path))
    return truth_columns_from_csv(path.read_bytes(), str(path))
