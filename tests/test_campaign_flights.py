"""Campaigns of real flights (gcs_tools.scenarios.fly): the pool, a second flight and Ray agree bit for
bit; a variant airframe's model is learned once, cached and flown by its cells."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from gcs_tools.campaign.campaign import Plan, run_campaign
from gcs_tools.campaign.engines import InProcess, ProcessPool
from gcs_tools.campaign.flight import scenario_side
from gcs_tools.campaign.models import Learning
from gcs_tools.scenarios import fly, load_scenario

pytestmark = pytest.mark.slow

SHORT = """
[scenario]
class = "{cls}"
description = "a short step for the campaign's tests"
reference = "off"
duration_s = {{ value = {seconds}, unit = "s", source = "test" }}
xi_e = {{ value = 0.2, unit = "-", source = "paper Sec. V" }}
{noise}
[[target]]
time_s = 0.0
airspeed_m_s = 40.0
alt_m = 5000.0
source = "paper Sec. V"
"""
NOISE = """
[actuator_noise]
elevator_rad = { value = 0.07, unit = "rad", source = "5 % of travel" }
throttle_pct = { value = 5.0, unit = "%", source = "5 % of travel" }
span = { value = 0.05, unit = "-", source = "5 % of travel" }
"""


def _suite(folder: Path, seconds: float = 8.0) -> Path:
    folder.mkdir()
    (folder / "step.toml").write_text(SHORT.format(cls="step", seconds=seconds, noise=""))
    (folder / "noisy-step.toml").write_text(SHORT.format(cls="noisy", seconds=seconds, noise=NOISE))
    return folder


def _metrics(out: Path) -> dict:
    return {p.stem: json.loads(p.read_text())["metrics"] for p in (out / "cells").glob("*.json")}


def test_ray_and_the_pool_fly_the_same_cells_bit_for_bit(tmp_path):
    ray = pytest.importorskip("ray")
    from gcs_tools.campaign.ray_engine import RayEngine

    suite = _suite(tmp_path / "suite")
    assert load_scenario(suite / "noisy-step.toml").seeded and not load_scenario(suite / "step.toml").seeded
    plan = Plan(str(suite), ("lqr_fixed_span", "lqr_span_input", "csdre_manifold"), (0, 1, 2))
    side = scenario_side()
    pool = run_campaign(side, plan, tmp_path / "pool", lambda: ProcessPool(2), formats=(), n_boot=100)
    assert pool["counts"]["cells"] == (1 + 3) * 3 and pool["counts"]["errors"] == 0, pool["errors"]
    engines = []

    def local_ray():
        engines.append(RayEngine("local", cpus=2))
        return engines[-1]

    on_ray = run_campaign(side, plan, tmp_path / "ray", local_ray, formats=(), n_boot=100)
    assert engines[0].slots == 2 and not ray.is_initialized()  # shut down with its processes
    run_campaign(side, plan, tmp_path / "again", InProcess, formats=(), n_boot=100)
    a, b, c = _metrics(tmp_path / "pool"), _metrics(tmp_path / "ray"), _metrics(tmp_path / "again")
    assert a == b == c and len(a) == 12
    # 3 controllers x (the clean step once + the noisy one at 3 seeds): with seeds that did not move the
    # noise there would be at most 6 distinct J
    assert len({m["J"] for m in a.values()}) == 12
    assert on_ray["analysis"] == pool["analysis"]


def test_a_variant_model_is_learned_once_and_flown(tmp_path):
    suite = _suite(tmp_path / "suite", seconds=5.0)
    learning = Learning(minutes_per_span=0.05, iterations=30, polish=2)
    plan = Plan(str(suite), ("lqr_fixed_span", "lqr_learned"), (0,), ("nominal", "more-drag"), learning=learning)
    side = scenario_side()
    first = run_campaign(
        side, plan, tmp_path / "a", lambda: ProcessPool(2), formats=(), n_boot=50, cache_dir=tmp_path / "m"
    )
    assert first["counts"]["errors"] == 0, first["errors"]
    assert [(m["airframe"], m["cached"]) for m in first["models"].values()] == [("more-drag", False)]
    assert len(list((tmp_path / "m").glob("*.morph"))) == 1
    # a rerun with the cache learns nothing and flies the same numbers
    again = run_campaign(side, plan, tmp_path / "b", InProcess, formats=(), n_boot=50, cache_dir=tmp_path / "m")
    assert [m["cached"] for m in again["models"].values()] == [True] and _metrics(tmp_path / "a") == _metrics(
        tmp_path / "b"
    )
    # the variant cells flew the learned bundle, not the shipped one
    import csv

    with open(tmp_path / "a" / "cells.csv", newline="") as fh:
        row = next(
            r
            for r in csv.DictReader(fh)
            if r["airframe"] == "more-drag" and r["controller"] == "lqr_learned" and r["scenario"] == "step"
        )
    scenario = load_scenario(suite / "step.toml").with_airframe("more-drag")
    bundle = next((tmp_path / "m").glob("*.morph"))
    assert fly(scenario, "lqr_learned", 0, model=bundle).metrics["J"] == float(row["J"])
    assert fly(scenario, "lqr_learned", 0).metrics["J"] != float(row["J"])


def test_an_outside_controller_flies_in_a_campaign(tmp_path):
    """A controller of the registry's outside kind (a file:Class spec) is a campaign's controller like a row."""
    root = Path(__file__).resolve().parents[1]
    spec = f"{root / 'examples' / 'pid_controller.py'}:CascadedPd"
    suite = _suite(tmp_path / "suite", seconds=5.0)
    s = run_campaign(
        scenario_side(),
        Plan(str(suite), ("lqr_fixed_span", spec), (0,)),
        tmp_path / "out",
        InProcess,
        formats=(),
        n_boot=50,
    )
    assert s["counts"]["flown"] == 2 * 2 and s["counts"]["errors"] == 0, s["errors"]
    assert spec in s["analysis"]["classes"]["step"]["controllers"]
