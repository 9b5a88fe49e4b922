"""csdre_paper's failure explained from the shipped model: the numbers docs/metrics.md quotes."""

import json
import subprocess
import sys

import numpy as np

from gcs_tools.scenarios.csdre_failure import explain, markdown


def test_the_game_asks_for_drift_the_span_cannot_deliver_and_believes_in_a_loop_it_does_not_fly():
    r = explain()
    a = r["at_x0"]
    assert a["nash_converged"] and r["at_trim"]["nash_converged"]
    lo, hi = a["deliverable_range_dx_dt"]["V_m_s2"]
    req = a["requested_dx_dt"]["V_m_s2"]
    assert req > 20 * max(abs(lo), abs(hi))  # far beyond the span's whole travel
    assert lo <= a["delivered_dx_dt"]["V_m_s2"] <= hi
    assert a["throttle_gain_pct_per_m_s"] < 0.1 * a["lqr_throttle_gain_pct_per_m_s"]
    assert a["believed_loop"]["time_constant_s"] < 2.0 < 10.0 < a["flown_loop"]["time_constant_s"]
    # without the span the flight player's loop is not even stable: the span's small help is all it has
    assert a["flight_player_alone_loop"]["slowest_real_1_s"] > 0
    K = np.array(a["K_u"])
    assert K[1, 0] == a["throttle_gain_pct_per_m_s"]
    assert "x_n(0)" in markdown(r)


def test_the_command_prints_and_writes_them(tmp_path):
    out = tmp_path / "explain.json"
    proc = subprocess.run(
        [sys.executable, "-m", "gcs_tools.cli", "scenario", "explain-csdre", "--json", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert "morphing player asks for" in proc.stdout
    assert json.loads(out.read_text())["at_x0"]["span_command"] > 0.2
