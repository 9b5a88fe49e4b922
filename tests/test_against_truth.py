"""The truth models (a variant's own equations in a bundle) and the learned-against-truth comparison."""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict

import numpy as np
import pytest

from gcs_tools.campaign import commands
from gcs_tools.campaign.against_truth import GOAL_RATIO, compare
from gcs_tools.campaign.campaign import Plan
from gcs_tools.campaign.models import Learning, ModelJob, truth_samples
from gcs_tools.learning.plan import load_plan
from gcs_tools.scenarios.airframes import load_plant_airframe
from morph_core.airframe import load_airframe
from morph_core.longitudinal import control_matrix, derivatives


def test_truth_samples_are_the_variants_own_equations_over_the_plans_bands():
    variant = load_plant_airframe("weak-pitch")
    d = truth_samples(variant, 0.4, 600, np.random.default_rng(3))
    assert d is not None and d["x"].shape == (600, 5) and np.all(d["xi"] == 0.4)
    x, u = d["x"], d["u"]
    truth = np.column_stack(derivatives(variant, tuple(x.T), u[:, 0], u[:, 1], 0.4, lib=np))
    # y is x' less the autopilot file's g u (what the flight data carry), to float32 rounding
    from autopilot import DEFAULT_AIRFRAME, data_path

    g = control_matrix(load_airframe(data_path(DEFAULT_AIRFRAME)), tuple(x.T), lib=np)
    gu = np.column_stack([np.broadcast_to(r[0] * u[:, 0] + r[1] * u[:, 1], (600,)) for r in g])
    np.testing.assert_allclose(d["y"], truth - gu, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(d["xdot"], truth, rtol=1e-6, atol=1e-6)
    assert not np.array_equal(d["y"], truth - gu)  # rounded: a floor of exact zeros would be infinite ratios
    bands = load_plan().bands
    h = x[:, 4]
    inside = np.zeros(len(h), dtype=bool)
    for b in bands:
        inside |= (h >= b.alt_min_m - 50.0) & (h <= b.alt_max_m + 50.0)
    assert inside.all()
    # states about the variant's trims: the airspeed range of the plan, alpha positive at the slow end
    assert 25.0 < x[:, 0].min() < 30.0 and 50.0 < x[:, 0].max() <= 56.0


def test_a_learned_model_keeps_its_key_and_a_truth_model_has_another():
    learning = Learning()
    job = ModelJob("seed:1", "# airframe\n", 0, learning)
    what = json.dumps(
        {"airframe_sha256": hashlib.sha256(b"# airframe\n").hexdigest(), "campaign_seed": 0, **asdict(learning)},
        sort_keys=True,
    )
    assert job.key() == f"seed_1-seed0-{hashlib.sha256(what.encode()).hexdigest()[:16]}"  # caches stay valid
    truth = ModelJob("seed:1", "# airframe\n", 0, learning, "truth")
    assert truth.key().startswith("seed_1-truth-seed0-") and truth.key() != job.key()


def test_a_plan_written_before_truth_models_is_a_learned_one():
    d = Plan("s", ("a",), (0,)).as_dict()
    assert d["model"] == "learned"
    d.pop("model")
    assert Plan.from_dict(d).model == "learned"
    assert Plan.from_dict({**d, "model": "truth"}).model == "truth"


def _campaign(folder, model, rows):
    from gcs_tools.campaign.cells import Cell
    from gcs_tools.campaign.store import CellStore

    folder.mkdir(parents=True)
    (folder / "campaign.json").write_text(json.dumps({**Plan("s", ("a",), (0,)).as_dict(), "model": model}))
    store = CellStore(folder)
    for k, (s, c, seed, a, ctl, j, f, r) in enumerate(rows):
        store.put(f"k{k}", Cell(s, c, seed, a, ctl), {"J": j, "failed": f, "failure_reason": r})
    (store.dir / "garbage.json").write_text("{nan")  # skipped, as the campaign would skip it


@pytest.fixture
def two(tmp_path):
    learned = [
        ("big", "large", 0, "weak-pitch", "free", 10.0, False, ""),
        ("big", "large", 1, "weak-pitch", "free", 12.0, False, ""),
        ("big", "large", 0, "weak-pitch", "m", 105.0, False, ""),
        ("big", "large", 1, "weak-pitch", "m", 130.0, False, ""),
        ("big", "large", 2, "weak-pitch", "m", math.nan, True, "no trim: refused"),
        ("corner", "edge", 0, "weak-pitch", "m", 99.0, False, ""),
        ("corner", "edge", 1, "weak-pitch", "m", 50.0, False, ""),
        ("corner", "edge", 2, "weak-pitch", "m", 7.0, False, ""),  # the truth side lacks it
    ]
    truth = [
        ("big", "large", 0, "weak-pitch", "free", 10.0, False, ""),
        ("big", "large", 1, "weak-pitch", "free", 12.0, False, ""),
        ("big", "large", 0, "weak-pitch", "m", 100.0, False, ""),
        ("big", "large", 1, "weak-pitch", "m", 100.0, False, ""),
        ("big", "large", 2, "weak-pitch", "m", 80.0, False, ""),
        ("corner", "edge", 0, "weak-pitch", "m", 100.0, False, ""),
        ("corner", "edge", 1, "weak-pitch", "m", 50.0, False, ""),
    ]
    _campaign(tmp_path / "L", "learned", learned)
    _campaign(tmp_path / "T", "truth", truth)
    return tmp_path


def test_compare_pairs_cells_counts_failures_and_names_the_same_flights(two):
    s = compare(two / "L", two / "T", two / "out")
    assert s["pairs"] == 7 and s["missing"] == 1
    large, edge = s["classes"]["large"], s["classes"]["edge"]
    assert large["same_flight"] == ["free"] and "free" not in large["controllers"]
    m = large["controllers"]["m"]
    assert (m["cells"], m["failed_learned"], m["failed_truth"], m["paired"]) == (3, 1, 0, 2)
    assert m["median_ratio"] == pytest.approx((1.05 + 1.3) / 2) and m["max_ratio"] == pytest.approx(1.3)
    assert m["worst"]["seed"] == 2 and "refused" in m["worst"]["failure_learned"]  # a failure is the worst cell
    assert not m["goal_met"] and not large["goal_met"]
    e = edge["controllers"]["m"]
    assert e["median_ratio"] == pytest.approx(0.995) and e["within_10pct"] == 2 and e["goal_met"]
    assert edge["goal_met"] and GOAL_RATIO == 1.10
    report = (two / "out" / "report.md").read_text()
    assert "## large: goal not met" in report and "## edge: goal met" in report and "`free`" in report
    rows = (two / "out" / "cells.csv").read_text().splitlines()
    assert '"no trim: refused"' in rows[5]
    assert len(rows) == 8 and rows[0].startswith("scenario,class,seed,airframe,controller,J_learned,J_truth")
    json.loads((two / "out" / "summary.json").read_text())  # strict JSON: NaN written as null


@pytest.mark.parametrize(
    "argv, words",
    [
        (["compare", "L", "--out", "O"], "--against"),
        (["compare", "T", "--against", "L", "--out", "O"], "--model learned campaign and a --model truth"),
        (["compare", "L", "--against", "NONE", "--out", "O"], "not a campaign folder"),
    ],
)
def test_bad_compare_input_is_one_line_and_exit_2(two, capsys, argv, words):
    from gcs_tools import cli
    from morph_core.cliargs import run_guarded

    argv = [str(two / a) if a in ("L", "T", "O", "NONE") else a for a in argv]
    args = cli._parser().parse_args(["campaign", *argv])
    code = run_guarded("morph-gcs", commands._run, args)
    err = capsys.readouterr().err
    assert code == 2 and words in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_scenario_fly_takes_truth_or_a_bundle_path():
    from pathlib import Path

    from gcs_tools.scenarios.commands import TRUTH, _model_arg

    assert _model_arg("truth") == TRUTH and _model_arg("m.morph") == Path("m.morph")
