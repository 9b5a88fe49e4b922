"""The paper's comparison: the cost and settling of the coordinated controller through the full
MAVLink SITL, and the benchmark command's documented JSON."""

import json
import re
import subprocess
import sys

import numpy as np
import pytest

from gcs_tools.bench import paper as bench_paper


def test_cost_matches_a_hand_computation():
    trim = type("T", (), {"state": (40.0, 0.1, 0.1, 0.0, 5000.0), "inputs": (-0.3, 40.0)})()
    t = np.arange(0, 60.01, 0.01)
    cols = {
        "time_s": t,
        "V_m_s": np.full_like(t, 41.0),
        "alpha_rad": np.full_like(t, 0.1),
        "theta_rad": np.full_like(t, 0.1),
        "q_rad_s": np.zeros_like(t),
        "alt_m": np.full_like(t, 5002.0),
        "elevator_rad": np.full_like(t, -0.3),
        "throttle_pct": np.full_like(t, 42.0),
        "span": np.full_like(t, 0.2),
        "cmd_elevator_rad": np.full_like(t, -0.3),
        "cmd_throttle_pct": np.full_like(t, 42.0),
        "cmd_span": np.full_like(t, 0.2),
    }
    c = bench_paper.cost(cols, trim)
    # 1/2 (20 * 1^2 + 2 * 2^2 + 0.25 * 2^2) per second, for 60 s
    assert c["cost"] == pytest.approx(0.5 * (20 + 8 + 1) * 60, rel=1e-9)
    assert c["settle_time_s"] is None  # 2 m off: never within 1 m
    cols["alt_m"][:] = 5000.5
    cols["V_m_s"][:] = 40.2
    cols["V_m_s"][:1000] = 42.0  # 2 m/s off until t = 9.99 s
    assert bench_paper.cost(cols, trim)["settle_time_s"] == pytest.approx(10.0)


@pytest.mark.process
def test_the_coordinated_controller_beats_fixed_span_lqr_through_mavlink():
    results = {}
    for name in ("lqr_fixed_span", "csdre_manifold"):
        r = bench_paper.fly_mavlink(name, "none")
        results[name] = (bench_paper.cost(r["columns"], r["trim"]), r)
    game, r = results["csdre_manifold"]
    lqr = results["lqr_fixed_span"][0]
    print(f"\nthrough MAVLink: J lqr_fixed_span {lqr['cost']:.0f}, csdre_manifold {game['cost']:.0f}")
    assert game["settle_time_s"] is not None and game["settle_time_s"] < 60
    assert abs(game["final_error"]["airspeed_m_s"]) <= 0.5 and abs(game["final_error"]["alt_m"]) <= 1.0
    assert game["cost"] < lqr["cost"]
    assert r["stats"]["fallbacks"] == 0 and r["stats"]["solver"]["usable"] > 5000
    assert game["samples"] == 6001  # every physics step of the 60 s in the truth log


@pytest.mark.process
def test_bench_paper_cli_writes_the_documented_json(tmp_path):
    out = tmp_path / "paper.json"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "gcs_tools.cli",
            "bench",
            "paper",
            "--through",
            "inprocess",
            "--json",
            str(out),
            "--plots",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    r = json.loads(out.read_text())
    assert set(r["controllers"]) == set(bench_paper.ROWS)
    assert {"adp", "adp_zero_init", "adp_airframe"} <= set(r["controllers"])
    for c in r["controllers"].values():
        assert {"cost", "final_state", "settle_time_s", "step_time_ms", "fallbacks", "iterations"} <= set(c)
        assert len(c["final_state"]) == 5 and {"median", "p99"} <= set(c["step_time_ms"])
        assert {"median", "max"} <= set(c["iterations"])
    assert set(r["saving_vs_lqr_fixed_span_pct"]) == set(bench_paper.ROWS) - {"lqr_fixed_span"}
    assert r["saving_vs_lqr_fixed_span_pct"]["csdre_manifold"] > 0
    assert set(r["csdre_manifold_saving_vs_adp_pct"]) == {"adp", "adp_zero_init", "adp_airframe"}
    assert r["step_time_ratio_vs_lqr_fixed_span"]["lqr_fixed_span"] == {"median": 1.0, "p99": 1.0}
    for name in ("adp", "adp_zero_init", "adp_airframe"):  # stable, settled, nothing non-finite
        c = r["controllers"][name]
        assert c["settle_time_s"] is not None and c["settle_time_s"] < 60
        assert all(np.isfinite(c["final_state"]))
    assert (tmp_path / "states.png").stat().st_size > 10_000 and (tmp_path / "controls.png").exists()
    assert "| csdre_manifold |" in proc.stdout and "| adp_zero_init |" in proc.stdout
    assert re.search(r"csdre_manifold (saves|costs) [0-9.]+ % (of|more than) adp.s J", proc.stdout)
    assert r["controllers"]["adp"]["adp"]["pre_convergence_s"] > 0
