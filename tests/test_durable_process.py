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
