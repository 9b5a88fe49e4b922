"""A log of numeric columns, one row per step: CSV or npz. Readers never see half a file.

CSV rows are held and written together, ``flush_every`` at a time (formatted in one go, handed to the
operating system and flushed), and the rest at close. So a crash of the process, even ``kill -9``,
leaves every row up to the last multiple of ``flush_every`` in the file, each whole, and loses at most
the ``flush_every - 1`` rows after it; the per-step cost is appending a tuple. npz is written
atomically at close (a crash leaves no file)."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from .atomic import write_atomic


class ColumnLog:
    """``record`` a row of ``columns`` numbers per step; ``flush`` writes the held CSV rows now;
    ``close`` writes the rest (and the npz)."""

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
        self._fh = None
        if suffix == ".csv":
            self._fh = self.path.open("w", newline="")
            csv.writer(self._fh).writerow(columns)
            self._fh.flush()
            # the csv module's text of repr(float(v)) per value: no value needs quoting, rows end in CRLF
            self._line = ",".join(["%r"] * len(columns)) + "\r\n"

    def record(self, row) -> None:
        self.count += 1
        if self._rows is not None:
            self._rows.append(tuple(row))  # a tuple is kept as it is; a list is copied
            if self._fh is not None and len(self._rows) >= self.flush_every:
                self.flush()

    def flush(self) -> None:
        """The held CSV rows to the file and the operating system, whole rows in one write."""
        if self._fh is None or not self._rows:
            return
        line = self._line
        text = "".join([line % tuple(map(float, row)) for row in self._rows])
        self._rows = []
        self._fh.write(text)
        self._fh.flush()

    def close(self) -> None:
        if self._fh is not None:
            self.flush()
            self._fh.close()
            self._fh = None
            self._rows = None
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
