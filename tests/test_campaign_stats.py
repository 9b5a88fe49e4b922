"""The campaign's statistics against distributions whose answers are known in closed form."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import norm

from gcs_tools.campaign import stats
from gcs_tools.campaign.analysis import analyse


def test_cvar_of_known_distributions():
    rng = np.random.default_rng(1)
    # E[X | X >= q_0.9]: uniform(0, 1) -> 0.95; exponential(1) -> 1 + ln 10 (memoryless tail)
    assert stats.cvar(rng.uniform(size=200_000)) == pytest.approx(0.95, abs=2e-3)
    assert stats.cvar(rng.exponential(size=200_000)) == pytest.approx(1 + math.log(10), rel=1e-2)
    assert stats.cvar([1, 2, 3, 4, 5, 6, 7, 8, 9, 10]) == 10.0  # k = ceil(0.1 * 10) = 1 worst value
    assert stats.cvar([1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11]) == 10.5  # k = 2
    assert stats.cvar([1.0, math.inf]) == math.inf


def test_quartiles_and_iqr_of_a_normal():
    rng = np.random.default_rng(2)
    q25, q50, q75 = stats.quartiles(rng.normal(3.0, 2.0, size=400_000))
    assert q50 == pytest.approx(3.0, abs=0.02)
    assert q75 - q25 == pytest.approx(2.0 * (norm.ppf(0.75) - norm.ppf(0.25)), rel=0.01)  # 1.349 sigma
    assert stats.quartiles([1.0, 2.0, math.inf, math.inf]) == (1.75, pytest.approx(math.inf), math.inf)


def test_bootstrap_median_ci_covers_the_true_median_95_percent_of_the_time():
    rng = np.random.default_rng(3)
    hits = 0
    trials = 300
    for k in range(trials):
        lo, hi = stats.bootstrap_ci(rng.lognormal(0.0, 1.0, size=81), "median", n_boot=1000, seed=k)
        hits += lo <= 1.0 <= hi  # the lognormal(0, 1)'s median is e^0 = 1
    assert 0.90 <= hits / trials <= 0.99
    assert stats.bootstrap_ci([2.0] * 10) == (2.0, 2.0)


def test_bootstrap_is_seeded():
    x = np.random.default_rng(4).normal(size=50)
    assert stats.bootstrap_ci(x, seed=7) == stats.bootstrap_ci(x, seed=7)
    assert stats.bootstrap_ci(x, seed=7) != stats.bootstrap_ci(x, seed=8)
    assert stats.stream_seed("turbulence", "lqr") == stats.stream_seed("turbulence", "lqr")


def test_wilson_interval_known_values():
    assert stats.wilson_interval(0, 10) == (0.0, pytest.approx(0.2775, abs=1e-4))
    lo, hi = stats.wilson_interval(5, 10)
    assert (lo, hi) == (pytest.approx(0.2366, abs=1e-4), pytest.approx(0.7634, abs=1e-4))
    rng = np.random.default_rng(5)
    k = rng.binomial(40, 0.2, size=4000)
    cover = np.mean([lo <= 0.2 <= hi for lo, hi in (stats.wilson_interval(int(x), 40) for x in k)])
    assert 0.92 <= cover <= 0.98


def test_paired_win_rate_of_two_normals():
    rng = np.random.default_rng(6)
    a, b = rng.normal(0.0, 1.0, 20_000), rng.normal(0.5, 1.0, 20_000)
    w = stats.paired_win_rate(a, b)
    assert w.rate == pytest.approx(norm.cdf(0.5 / math.sqrt(2.0)), abs=0.01)  # P(A < B) = 0.638
    assert w.lo < w.rate < w.hi and w.hi - w.lo < 0.03
    assert w.wins + w.ties + w.losses == w.pairs == 20_000


def test_ties_and_failures():
    w = stats.paired_win_rate([1.0, math.inf, 3.0, math.inf], [2.0, 5.0, 3.0, math.inf])
    assert (w.wins, w.ties, w.losses) == (1, 2, 1)
    assert w.rate == 0.5
    few = stats.paired_win_rate([1.0, 1.0, 1.0], [2.0, 2.0, 2.0])  # 3 of 3: Wilson, not [100 %, 100 %]
    assert few.rate == 1.0 and few.lo == pytest.approx(0.4385, abs=1e-3) and few.hi == 1.0
    assert all(math.isnan(v) for v in stats.bootstrap_ci([5.0]))  # one value: no interval
    s = stats.paired_saving([75.0, 50.0, math.inf], [100.0, 100.0, 100.0])
    assert s["median"] == pytest.approx(0.375) and s["pairs"] == 2 and s["excluded"] == 1


def test_describe_counts_failures_as_worst():
    d = stats.describe([1.0, 2.0, 3.0, float("nan")], [False, False, False, True])
    assert d["failure_rate"] == 0.25 and d["cvar90"] == math.inf and d["median"] == 2.5
    with pytest.raises(ValueError):
        stats.describe([1.0, float("nan")], [False, False])  # a flight that did not fail has a J


def _rows(rng, shift):
    rows = []
    for scenario, cls in (("s1", "A"), ("s2", "A"), ("s3", "B")):
        for seed in range(30):
            base = rng.lognormal(0.0, 0.3)
            for c, f in (("good", 1.0), ("base", shift)):
                rows.append(
                    {
                        "scenario": scenario,
                        "class": cls,
                        "seed": seed,
                        "airframe": "nominal",
                        "controller": c,
                        "J": base * f,
                        "failed": False,
                        "failure_reason": "",
                    }
                )
    return rows


def test_analyse_names_the_winner_and_pairs_by_scenario_seed_airframe():
    rows = _rows(np.random.default_rng(7), 1.3)
    s = analyse(rows, ["good", "base"], baseline="base", n_boot=300)
    a = s["classes"]["A"]
    assert a["cells"] == 120 and a["winner"]["controller"] == "good" and a["winner"]["clear"]
    assert a["win_rate"]["good"]["base"]["pairs"] == 60 and a["win_rate"]["good"]["base"]["rate"] == 1.0
    assert a["vs_baseline"]["good"]["saving"]["median"] == pytest.approx(1 - 1 / 1.3)
    assert s["classes"]["B"]["win_rate"]["base"]["good"]["rate"] == 0.0
