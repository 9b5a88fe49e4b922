"""The column logs (truth log, flight log): CSV text as the csv module wrote it, rows held and written
per ``flush_every``, and after a ``kill -9`` every row up to the last flush in the file, each whole."""

import csv
import io
import math
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from morph_core.columnlog import ColumnLog, load_columns

COLUMNS = ("time_s", "a", "b", "c")


def _csv_module_text(rows) -> str:
    """What the log wrote before rows were held: csv.writer, repr(float(v)) per value."""
    out = io.StringIO(newline="")
    w = csv.writer(out)
    w.writerow(COLUMNS)
    for row in rows:
        w.writerow([repr(float(v)) for v in row])
    return out.getvalue()


def test_csv_text_is_the_csv_modules_byte_for_byte(tmp_path):
    rng = np.random.default_rng(1)
    specials = [math.nan, math.inf, -math.inf, -0.0, 0.0, 1e-300, 1e300, 5e-324, 1, True, np.float64(2.5)]
    rows = []
    for k in range(1234):
        row = [k / 100.0, *rng.normal(0, 10.0 ** rng.integers(-8, 8), 3)]
        if k % 7 == 0:
            row[1 + k % 3] = specials[k % len(specials)]
        rows.append(tuple(row) if k % 2 else row)  # lists are copied, tuples kept
    path = tmp_path / "log.csv"
    log = ColumnLog(path, COLUMNS, flush_every=100)
    for row in rows:
        log.record(row)
    log.close()
    assert path.read_bytes().decode() == _csv_module_text(rows)
    back = load_columns(path, COLUMNS)
    assert len(back["time_s"]) == len(rows) and back["time_s"][-1] == rows[-1][0]


def test_rows_are_written_per_flush_every_and_the_rest_at_close(tmp_path):
    path = tmp_path / "log.csv"
    log = ColumnLog(path, COLUMNS, flush_every=10)

    def lines() -> int:
        return path.read_text().count("\n") - 1  # the header is on disk from the start

    assert lines() == 0
    for k in range(25):
        log.record((k, 1.0, 2.0, 3.0))
        assert lines() == (k + 1) // 10 * 10
    log.flush()
    assert lines() == 25
    log.record((25, 1.0, 2.0, 3.0))
    log.close()
    assert lines() == 26 and log.count == 26


def test_npz_is_written_at_close(tmp_path):
    path = tmp_path / "log.npz"
    log = ColumnLog(path, COLUMNS, flush_every=10)
    rows = [(k, 1.0, 2.0, 3.0) for k in range(25)]
    for row in rows:
        log.record(row)
    assert not path.exists()
    log.close()
    assert np.array_equal(load_columns(path, COLUMNS)["time_s"], np.arange(25.0))


@pytest.mark.process
@pytest.mark.parametrize("rows", [0, 99, 100, 250, 1000])
def test_after_kill_9_every_row_up_to_the_last_flush_is_there_whole(tmp_path, rows):
    """A process killed by SIGKILL (no handler, no close) leaves the header and every row up to the last
    multiple of flush_every, each whole, and nothing of the rows after it."""
    path = tmp_path / "log.csv"
    script = textwrap.dedent(
        f"""
        import os, signal
        from morph_core.columnlog import ColumnLog
        log = ColumnLog({str(path)!r}, {COLUMNS!r}, flush_every=100)
        for k in range({rows}):
            log.record((k / 100.0, k * 0.5, -k * 0.25, 1.0 / (k + 1)))
        os.kill(os.getpid(), signal.SIGKILL)
        """
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, timeout=60)
    assert proc.returncode == -signal.SIGKILL
    flushed = rows // 100 * 100
    expected = [(k / 100.0, k * 0.5, -k * 0.25, 1.0 / (k + 1)) for k in range(flushed)]
    assert path.read_bytes().decode() == _csv_module_text(expected)
