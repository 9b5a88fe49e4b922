"""Acknowledged means durable, against processes: the autopilot killed with SIGKILL right after each
echo of a PARAM_SET burst and right after each MISSION_ACK keeps every acknowledged value
(``morph-gcs bench reliability`` runs the same 50 times). With the echo sent before the write had reached
the disk, the same campaign lost the last value or two of most bursts."""

from __future__ import annotations

import pytest

from gcs_tools.bench.reliability import durable_acks

pytestmark = [pytest.mark.process, pytest.mark.slow]


def test_sigkill_right_after_each_acknowledgement_loses_nothing(tmp_path):
    r = durable_acks(tmp_path, kills=6, seed=3)
    assert r["kills"] == 6 and r["param_bursts"] == 3 and r["uploads"] == 3
    assert r["torn_files"] == 0
    assert r["acknowledged_lost"] == 0, r["lost"]


def test_a_flying_autopilot_writes_its_flight_log_as_it_goes_and_kill_9_leaves_whole_rows(sitl, tmp_path):
    """--flight-log is written per 100 rows and every FLIGHT_LOG_WRITE_S of wall time: a reader sees a
    count between two 100-row writes while the vehicle flies, and SIGKILL leaves no torn row."""
    import time

    from conftest import PATIENCE_S

    from autopilot.flightlog import COLUMNS

    path = tmp_path / "flight.csv"
    s = sitl("--flight-log", str(path))
    s.client.arm()
    seen: set[int] = set()
    deadline = time.monotonic() + PATIENCE_S
    while not any(n % 100 for n in seen) and time.monotonic() < deadline:
        seen.add(max(0, path.read_bytes().count(b"\r\n") - 1))
        time.sleep(0.02)
    assert any(n % 100 for n in seen), sorted(seen)
    s.autopilot.proc.kill()
    s.autopilot.proc.wait()
    data = path.read_bytes()
    assert data.endswith(b"\r\n")
    rows = data.decode().split("\r\n")[1:-1]
    assert len(rows) >= max(seen) and all(len(r.split(",")) == len(COLUMNS) for r in rows)
