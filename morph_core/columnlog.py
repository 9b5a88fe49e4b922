"""A log of numeric columns, one row per step: CSV written as it goes (a crash loses at most
the last ``flush_every`` rows) or npz written atomically at close. Readers never see half a file."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from .atomic import write_atomic


class ColumnLog:
    def __init__(self, path: str | Path, columns: tuple[str, ...], flush_every: int = 100):
        self.path = Path(path)
        self.columns = columns
        suffix = self.path.suffix.lower()
        if suffix not in (".csv", ".npz"):
            raise ValueError(f"log must end in .csv or .npz, got {self.path.name!r}")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.flush_every = flush_every
        self.count = 0
        self._rows: list | None = []
        self._csv = None
        if suffix == ".csv":
            self._fh = self.path.open("w", newline="")
            self._csv = csv.writer(self._fh)
            self._csv.writerow(columns)

    def record(self, row) -> None:
        self.count += 1
        if self._csv is not None:
            self._csv.writerow([repr(float(v)) for v in row])
            if self.count % self.flush_every == 0:
                self._fh.flush()
        elif self._rows is not None:
            self._rows.append(tuple(row))

    def close(self) -> None:
        if self._csv is not None:
            self._fh.close()
            self._csv = None
            return
        if self._rows is None:
            return
        data = np.array(self._rows, dtype=float).reshape(-1, len(self.columns))
        buf = io.BytesIO()
        np.savez(buf, allow_pickle=False, **{c: data[:, i] for i, c in enumerate(self.columns)})  # float columns
        write_atomic(self.path, buf.getvalue())
        self._rows = None


def load_columns(path: str | Path, columns: tuple[str, ...]) -> dict[str, np.ndarray]:
    path = Path(path)
    if path.suffix.lower() == ".npz":
        with np.load(path, allow_pickle=False) as z:
            return {c: z[c] for c in columns}
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return {c: data[:, i] for i, c in enumerate(columns)}
