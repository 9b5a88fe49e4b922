"""Seeds per class: a class's paired seeds spread over its scenarios (seed s flies scenario s mod n).

On the tests' own seeded computation (tests/test_campaign.py's toy side, flown in this process), and the
shipped full suite's plan (planned, not flown).
"""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
from test_campaign import Toy, _cells, _cli, _metrics, toy_fly, toy_side

from gcs_tools.campaign.campaign import Plan, estimate, run_campaign, tasks_of
from gcs_tools.campaign.cells import CampaignError, Task, assign_seeds
from gcs_tools.campaign.engines import InProcess
from gcs_tools.campaign.flight import scenario_side

# classes of one, two and three scenarios, the three-scenario class not contiguous in the suite
SUITE = (
    Toy("a0", "A", steps=100),
    Toy("b0", "B", steps=120),
    Toy("c0", "C", steps=80),
    Toy("b1", "B", steps=140),
    Toy("c1", "C", steps=90),
    Toy("c2", "C", steps=110),
)
MEMBERS = {"A": ["a0"], "B": ["b0", "b1"], "C": ["c0", "c1", "c2"]}
SEEDS = tuple(range(20))
SPREAD = Plan("toy", ("slow", "mid", "fast"), SEEDS, ("nominal", "less-lift"), spread="class")


def test_each_seed_flies_scenario_s_mod_n_of_its_class():
    given = assign_seeds(SUITE, SEEDS, name_of=lambda s: s.name, class_of=lambda s: s.scenario_class, spread="class")
    for names in MEMBERS.values():
        for i, name in enumerate(names):
            assert given[name] == tuple(s for s in SEEDS if s % len(names) == i) and given[name]
        flown = sorted(s for name in names for s in given[name])
        assert flown == list(SEEDS)  # the class's 20 seeds, each on one of its scenarios
    # by value, not by place: a longer range keeps every seed on its scenario
    longer = assign_seeds(
        SUITE, range(40), name_of=lambda s: s.name, class_of=lambda s: s.scenario_class, spread="class"
    )
    assert all(set(given[n]) <= set(longer[n]) for n in given)
    per_scenario = assign_seeds(SUITE, SEEDS, name_of=lambda s: s.name, class_of=lambda s: s.scenario_class)
    assert all(v == SEEDS for v in per_scenario.values())
    with pytest.raises(CampaignError, match="spread"):
        assign_seeds(SUITE, SEEDS, name_of=lambda s: s.name, class_of=lambda s: s.scenario_class, spread="cell")


def test_spread_cells_are_paired_and_the_statistics_pool_the_class(tmp_path):
    side = toy_side(SUITE)
    s = run_campaign(side, SPREAD, tmp_path, InProcess, formats=(), n_boot=50)
    assert s["counts"]["cells"] == 3 * 20 * 2 * 3 and s["counts"]["flown"] == 360 and not s["errors"]
    rows = _cells(tmp_path)
    pairs: dict = {}
    for r in rows:
        names = MEMBERS[r["class"]]
        assert r["scenario"] == names[int(r["seed"]) % len(names)]
        pairs.setdefault((r["scenario"], r["seed"], r["airframe"]), set()).add(r["controller"])
    assert all(v == set(SPREAD.controllers) for v in pairs.values()) and len(pairs) == 120
    # a cell's numbers are those of its own scenario at its seed (the toy's noise hashes both)
    by_key = _metrics(tmp_path)
    for t in tasks_of(side, SPREAD)[0][::37]:
        if t.cell.airframe == "nominal":
            assert by_key[t.key]["J"] == toy_fly(Task(t.cell, t.scenario))["J"]
    for k, names in MEMBERS.items():
        c = s["analysis"]["classes"][k]
        assert c["cells"] == 20 * 2 * 3 and c["seeds"] == 20 and c["scenarios"] == names
        for a, row in c["win_rate"].items():  # every class has 20 seeds x 2 airframes paired cells
            assert all(w["pairs"] == 40 for w in row.values()), (k, a)
        for i, name in enumerate(names):
            mine = c["per_scenario"][name]["mid"]
            assert mine["seeds"] == [x for x in SEEDS if x % len(names) == i]
            assert mine["cells"] == 2 * len(mine["seeds"])
        assert c["controllers"]["mid"]["cells"] == 40
    assert "20 per class and airframe, spread over the class's scenarios" in (tmp_path / "report.md").read_text()
    written = json.loads((tmp_path / "campaign.json").read_text())
    assert written["spread"] == "class" and Plan.from_dict(written) == SPREAD
    del written["spread"]  # a plan written before seeds could be spread per class
    assert Plan.from_dict(written) == replace(SPREAD, spread="scenario")


def test_spread_runs_resume_and_a_longer_range_reuses_the_shorter(tmp_path):
    side = toy_side(SUITE)
    short = replace(SPREAD, seeds=tuple(range(10)), airframes=None)
    a = run_campaign(side, short, tmp_path, InProcess, formats=(), n_boot=50)
    assert a["counts"]["flown"] == 10 * 3 * 3
    first = _metrics(tmp_path)
    again = run_campaign(side, short, tmp_path, InProcess, formats=(), n_boot=50)
    assert again["counts"]["flown"] == 0 and _metrics(tmp_path) == first
    assert again["analysis"] == a["analysis"]  # deterministic: the same table, the same statistics
    b = run_campaign(side, replace(short, seeds=SEEDS), tmp_path, InProcess, formats=(), n_boot=50)
    assert b["counts"]["skipped"] == 90 and b["counts"]["flown"] == 90


def test_cli_default_spread_seeds_override_and_per_scenario(tmp_path, capsys):
    said = {"seeds_per_class": 6, "controllers": ("mid", "fast")}
    side = replace(toy_side(SUITE), suite_campaign=lambda name: said)
    assert _cli(["toy", "--dry-run"], side) == 0
    out = capsys.readouterr().out
    assert "toy: 36 cells" in out and "2 controllers, 6 seeds per class" in out
    assert "  C: 12 cells, 6 seeds" in out
    assert _cli(["toy", "--dry-run", "--seeds", "2"], side) == 0  # fewer seeds than C has scenarios
    out = capsys.readouterr().out
    assert "toy: 12 cells" in out and "no seed falls on: c2" in out
    assert _cli(["toy", "--dry-run", "--seeds-per", "scenario", "--controllers", "slow"], side) == 0
    assert "toy: 36 cells" in capsys.readouterr().out  # 6 scenarios x 6 seeds x 1 controller
    assert _cli(["toy", "--dry-run"]) == 0  # a side that says nothing: seeds per scenario, every row
    assert "toy: 240 cells" in capsys.readouterr().out  # its 3 scenarios x 20 seeds x 4 controllers
    e = estimate(side, replace(SPREAD, seeds=(0, 1)))
    assert e["scenarios_without_seeds"] == ["c2"]


def test_the_full_suite_plans_twenty_paired_seeds_per_class_and_every_controller():
    from gcs_tools.campaign.commands import _plan
    from gcs_tools.cli import _parser

    side = scenario_side()
    plan = _plan(_parser().parse_args(["campaign", "full", "--dry-run"]), side)
    assert plan.spread == "class" and plan.seeds == SEEDS and len(plan.airframes) == 5
    builtins = {"lqr_fixed_span", "lqr_fixed_span_jw", "lqr_span_input", "lqr_learned", "sdre_coop"}
    assert set(plan.controllers) == builtins | {"csdre_manifold", "csdre_paper", "adp", "mpc"}
    tasks = tasks_of(side, plan)[0]
    classes: dict = {}
    for t in tasks:
        classes.setdefault(t.cell.scenario_class, set()).add(t.cell.seed)
        assert t.cell.airframe in plan.airframes
    assert len(classes) >= 8 and all(v == set(SEEDS) for v in classes.values())
    assert {t.cell.scenario for t in tasks} == {s.name for s in side.load_suite("full")}  # every scenario some
    assert len(tasks) == len(classes) * 20 * 5 * 9
    ablation = _plan(_parser().parse_args(["campaign", "full", "--controllers", "adp_zero_init,adp_airframe"]), side)
    assert ablation.controllers == ("adp_zero_init", "adp_airframe")


@pytest.mark.parametrize(
    "text, words",
    [
        ("seeds_per_class = 0", "seeds_per_class"),
        ("seeds_per_class = 2.5", "seeds_per_class"),
        ("seeds_per_class = true", "seeds_per_class"),
        ('seeds_per_class = "20"', "seeds_per_class"),
        ("controllers = []", "controllers"),
        ('controllers = ["adp", "adp"]', "controllers"),
        ("controllers = [1]", "controllers"),
        ('controllers = "adp"', "controllers"),
    ],
)
def test_a_bad_suite_campaign_key_is_one_error(tmp_path, monkeypatch, text, words):
    from gcs_tools.scenarios import ScenarioError, suites

    (tmp_path / "suites").mkdir()
    (tmp_path / "suites" / "bad.toml").write_text(f'scenarios = ["paper"]\n{text}\n')
    monkeypatch.setattr(suites, "_shipped", lambda folder: tmp_path / folder)
    with pytest.raises(ScenarioError, match=words):
        suites.suite_campaign("bad")
    assert suites.suite_campaign(str(tmp_path)) == {"seeds_per_class": None, "controllers": None}
