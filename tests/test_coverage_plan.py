"""The campaign plan (bands over the scenario suite's altitudes, legs over the airspeeds the file trims at)
and the coverage a model carries (the (V, h, alpha, xi) cells its data visited), and the flyable check's
refusal of a target outside it."""

import numpy as np
import pytest
from test_model_security import design, shipped  # noqa: F401  (fixtures: the autopilot's airframe, the shipped model)

from autopilot.learning.bundle import BundleError
from autopilot.learning.coverage import CELL, Coverage
from gcs_tools.learning.plan import DEFAULT_PLAN, PlanError, airspeed_range, load_plan, mission, sorties
from morph_core.trim import trim_level


def _cloud(n=2000, seed=0, v=(38.0, 42.0), h=(4950.0, 5050.0), alpha=(0.10, 0.14), xi=0.2):
    rng = np.random.default_rng(seed)
    x = np.column_stack(
        [rng.uniform(*v, n), rng.uniform(*alpha, n), rng.uniform(*alpha, n), np.zeros(n), rng.uniform(*h, n)]
    )
    return x, xi


def test_coverage_counts_cells_and_measures_the_distance_in_cells():
    x, xi = _cloud()
    cov = Coverage.from_samples(x, xi)
    assert len(cov.cells) and np.all(cov.counts >= cov.min_samples) and cov.counts.sum() <= len(x)
    assert cov.distance(40.0, 5000.0, 0.12, 0.2)[0] == 0.0 and cov.outside(40.0, 5000.0, 0.12, 0.2) == ""
    # under one airspeed cell beyond the flown 37.5..42.5 m/s box: within reach; three: refused, nearest named
    assert cov.distance(44.0, 5000.0, 0.12, 0.2)[0] == pytest.approx((44.0 - 42.5) / CELL[0])
    why = cov.outside(50.0, 5000.0, 0.12, 0.2)
    assert "cells from the learned model's data" in why and "the nearest flown: V = 41.2" in why
    assert cov.outside(40.0, 8800.0, 0.12, 0.2) and cov.outside(40.0, 5000.0, 0.12, 0.8)
    # a cell grazed by fewer than min_samples samples does not count
    few = Coverage.from_samples(x[: cov.min_samples - 1], xi)
    assert len(few.cells) == 0 and few.distance(40.0, 5000.0, 0.12, 0.2)[0] == np.inf
    assert "records no coverage cells" in few.outside(40.0, 5000.0, 0.12, 0.2)


def test_coverage_round_trips_through_a_bundle_and_bad_ones_are_refused():
    x, xi = _cloud()
    cov = Coverage.from_samples(x, xi)
    meta, arrays = cov.to_bundle()
    back = Coverage.from_bundle({"coverage": meta}, arrays)
    assert np.array_equal(back.cells, cov.cells) and back.reach == cov.reach and back.cell == cov.cell
    assert Coverage.from_bundle({}, {}) is None  # an older bundle: no coverage, no refusal
    s = cov.summary()
    assert s[0]["xi"] == pytest.approx(0.2) and s[0]["airspeed_m_s"] == [37.5, 42.5] and s[0]["samples"] > 0
    bad = [
        ({"coverage": {**meta, "reach": -1.0}}, arrays),
        ({"coverage": {**meta, "cell": [1, 2]}}, arrays),
        ({"coverage": meta}, {**arrays, "coverage.cells": arrays["coverage.cells"] + 0.5}),
        ({"coverage": meta}, {"coverage.cells": arrays["coverage.cells"]}),
        ({}, arrays),
        ({"coverage": meta}, {**arrays, "coverage.cells": arrays["coverage.cells"][:, :3]}),
    ]
    for m, a in bad:
        with pytest.raises(BundleError):
            Coverage.from_bundle(m, a)


def test_the_shipped_plan_covers_the_scenario_suites_altitudes_and_speeds(airframe):
    plan = load_plan()
    assert plan.minutes_per_span == 3.0 and abs(sum(b.share for b in plan.bands) - 1.0) < 1e-9
    lo, hi = min(b.alt_min_m for b in plan.bands), max(b.alt_max_m for b in plan.bands)
    assert lo <= 4900.0 and hi >= 8900.0  # the suite's low band and its high-altitude corner
    assert plan.airspeed_min_m_s <= 30.0 and plan.airspeed_max_m_s >= 50.0
    planned, skipped = sorties(plan, airframe, 0.2, seed=3)
    assert {s.band for s in planned} == {b.name for b in plan.bands} and not skipped
    for s in planned:
        band = next(b for b in plan.bands if b.name == s.band)
        v_lo, v_hi = s.airspeed_range_m_s
        assert all(v_lo - 1e-9 <= v <= v_hi + 1e-9 and band.alt_min_m <= h <= band.alt_max_m for v, h in s.legs)
        assert s.duration_s == pytest.approx(60 * plan.minutes_per_span * band.share)
        # the sortie starts at the file's own trim of its first leg, so the first leg starts settled
        t = trim_level(airframe, s.legs[0][0], s.legs[0][1], 0.2)
        assert s.start.alpha_rad == pytest.approx(t.alpha_rad, abs=1e-9)
        assert len(mission(s, plan.leg_s)) == 1 + 3 * len(s.legs)
        assert np.max(np.abs(np.diff([v for v, _ in s.legs]))) <= plan.speed_step_m_s + 1e-9
    again, _ = sorties(plan, airframe, 0.2, seed=3)
    assert [s.legs for s in again] == [s.legs for s in planned]  # deterministic
    assert [s.legs for s in sorties(plan, airframe, 0.2, seed=4)[0]] != [s.legs for s in planned]
    assert (
        airspeed_range(plan, airframe, 0.2, plan.bands[-1])[0] > airspeed_range(plan, airframe, 0.2, plan.bands[0])[0]
    )


@pytest.mark.parametrize(
    "text, why",
    [
        ("", "campaign"),
        ("[campaign]\nminutes_per_span = 3\n", "minutes_per_span"),
        ("garbage = = =", None),
    ],
)
def test_bad_plan_files_are_refused_with_a_plan_error(tmp_path, text, why):
    p = tmp_path / "plan.toml"
    p.write_text(text)
    with pytest.raises(PlanError, match=why):
        load_plan(p)
    with pytest.raises(PlanError):
        load_plan(tmp_path / "missing.toml")


def test_a_plan_without_bands_is_refused(tmp_path):
    p = tmp_path / "plan.toml"
    p.write_text(DEFAULT_PLAN.read_text().split("[[band]]")[0])
    with pytest.raises(PlanError, match="band"):
        load_plan(p)
    with pytest.raises(PlanError):
        load_plan().scaled(float("nan"))


def test_the_flyable_check_refuses_a_target_outside_the_models_data(shipped, design, tmp_path):
    """The shipped model with coverage only at 8800 m: the check's target (the paper's trim, 5000 m) is refused
    with the reason; with coverage around it, the same model flies; without coverage (older bundles) too."""
    from autopilot.flyable import ControllerCheck
    from autopilot.learning.model import LearnedModel
    from autopilot.params import CONTROLLERS, ParamStore

    meta, arrays = shipped
    params = ParamStore(tmp_path / "params.json")
    params.set("CTRL_TYPE", float(CONTROLLERS.index("csdre_manifold")))
    check = ControllerCheck(params, design)

    def with_coverage(h):
        m, a = Coverage.from_samples(*_cloud(h=(h - 50.0, h + 50.0), alpha=(0.09, 0.16))).to_bundle()
        return LearnedModel({**meta, "coverage": m}, {**arrays, **a})

    far = check(with_coverage(8800.0))
    assert not far.passed and "from the learned model's data" in far.reason and "h = 8750 m" in far.reason
    near = check(with_coverage(5000.0))
    assert near.passed, near.reason
    assert check(LearnedModel(meta, arrays)).passed


@pytest.mark.parametrize(
    "old, new",
    [
        ("leg_s                 = { value = 8.0,", "leg_s                 = { value = nan,"),
        ("leg_s                 = { value = 8.0,", "leg_s                 = { value = inf,"),
        ("leg_s                 = { value = 8.0,", "leg_s                 = { value = -8.0,"),
        ("leg_s                 = { value = 8.0,", 'leg_s                 = { value = "8",'),
        ('unit = "min"', 'unit = "s"'),
        ("share                 = { value = 0.5,", "share                 = { value = -0.5,"),
        ("alt_min_m             = { value = 4800.0,", "alt_min_m             = { value = 5300.0,"),
    ],
)
def test_a_plan_value_that_is_not_finite_out_of_range_or_mistyped_is_a_plan_error(tmp_path, old, new):
    text = DEFAULT_PLAN.read_text()
    assert old in text
    p = tmp_path / "plan.toml"
    p.write_text(text.replace(old, new, 1))
    with pytest.raises(PlanError):
        load_plan(p)
