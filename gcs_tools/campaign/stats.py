"""The statistics of a campaign: pure functions of arrays, seeded, checked against known distributions.

Conventions (docs/campaigns.md, "Statistics"):

- Lower is better (J is a cost). A failed cell's J is taken as +inf: a failure is worse than any flight,
  so it drags a controller's median, quartiles and worst decile up instead of being left out.
- Confidence intervals of medians, CVaRs and savings are percentile bootstraps (``n_boot`` resamples,
  seeded: the same data give the same interval); none from fewer than two values. Proportions (the
  failure rate, the win rate) take Wilson's score interval, which stays honest at small n and at 0 or
  100 % (a bootstrap of 3 wins out of 3 would say [100 %, 100 %]).
- A paired win of A over B: for one (scenario, seed, airframe), J_A < J_B; a tie (equal J, or both
  failed) counts half. The win rate is (wins + ties / 2) / pairs.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numpy as np
from scipy.stats import norm

LEVEL = 0.95
N_BOOT = 2000
CVAR_LEVEL = 0.90


def stream_seed(*names: str) -> int:
    """A bootstrap seed from names (a class and controllers): stable across runs and machines, unlike hash()."""
    digest = hashlib.sha256("\x1f".join(names).encode()).digest()
    return int.from_bytes(digest[:8], "little")


def _vector(values) -> np.ndarray:
    a = np.asarray(values, dtype=float).ravel()
    if np.isnan(a).any():
        raise ValueError("statistics take finite values or +inf (a failure), not NaN")
    return a


def quantile(values, q: float) -> float:
    """The q-quantile by linear interpolation between order statistics (numpy's default method), where
    +inf stays +inf instead of becoming NaN (numpy interpolates inf - inf)."""
    a = np.sort(_vector(values))
    if not a.size:
        return math.nan
    pos = q * (a.size - 1)
    i = int(math.floor(pos))
    j, frac = min(i + 1, a.size - 1), pos - i
    if frac == 0.0 or a[i] == a[j]:
        return float(a[i])
    return float(a[i] + (a[j] - a[i]) * frac)


def quartiles(values) -> tuple[float, float, float]:
    """(25 %, 50 %, 75 %) as :func:`quantile`."""
    return quantile(values, 0.25), quantile(values, 0.5), quantile(values, 0.75)


def cvar(values, level: float = CVAR_LEVEL) -> float:
    """Mean of the worst (largest) ``1 - level`` share of the values: the k = ceil((1 - level) n) largest.

    For a continuous distribution this estimates E[X | X >= q_level] (exponential(1), level 0.9: 1 + ln 10).
    """
    a = np.sort(_vector(values))
    if not a.size:
        return math.nan
    k = max(1, math.ceil((1.0 - level) * a.size - 1e-9))
    return float(a[-k:].mean())


def _cvar_rows(m: np.ndarray, level: float) -> np.ndarray:
    k = max(1, math.ceil((1.0 - level) * m.shape[1] - 1e-9))
    return np.sort(m, axis=1)[:, -k:].mean(axis=1)


def bootstrap_ci(
    values, statistic: str = "median", *, level: float = LEVEL, n_boot: int = N_BOOT, seed: int = 0
) -> tuple[float, float]:
    """Percentile bootstrap interval of ``statistic`` ("median", "mean" or "cvar") of the values.

    One resample draws n values with replacement; the interval is the (1 - level)/2 and (1 + level)/2
    quantiles of the statistic over ``n_boot`` resamples. +inf values stay +inf (failures).
    """
    a = _vector(values)
    if a.size < 2:
        return math.nan, math.nan
    rng = np.random.default_rng(seed)
    m = a[rng.integers(0, a.size, size=(n_boot, a.size))]
    with np.errstate(invalid="ignore"):  # the mean of a resample holding inf is inf, not a warning
        if statistic == "median":
            s = np.median(m, axis=1)
        elif statistic == "mean":
            s = m.mean(axis=1)
        elif statistic == "cvar":
            s = _cvar_rows(m, CVAR_LEVEL)
        else:
            raise ValueError(f"statistic must be median, mean or cvar, got {statistic!r}")
    return quantile(s, (1.0 - level) / 2.0), quantile(s, (1.0 + level) / 2.0)


def wilson_interval(k: float, n: int, level: float = LEVEL) -> tuple[float, float]:
    """Wilson's score interval of a proportion k/n (defined at k = 0 and k = n, unlike the normal one);
    k may be a half-integer (ties counted half)."""
    if n <= 0:
        return math.nan, math.nan
    if not 0 <= k <= n:
        raise ValueError(f"need 0 <= k <= n, got k={k}, n={n}")
    z = float(norm.ppf(0.5 + level / 2.0))
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


@dataclass(frozen=True)
class WinRate:
    """A's paired wins over B: ``rate`` = (wins + ties / 2) / pairs, with Wilson's interval."""

    rate: float
    lo: float
    hi: float
    pairs: int
    wins: int
    ties: int
    losses: int

    def as_dict(self) -> dict:
        return {
            "rate": self.rate,
            "ci": [self.lo, self.hi],
            "pairs": self.pairs,
            "wins": self.wins,
            "ties": self.ties,
            "losses": self.losses,
        }


def paired_win_rate(a, b, *, level: float = LEVEL) -> WinRate:
    """A against B on paired costs (same index = same scenario, seed and airframe; +inf = failed)."""
    ja, jb = _vector(a), _vector(b)
    if ja.shape != jb.shape:
        raise ValueError(f"paired costs need equal lengths, got {ja.size} and {jb.size}")
    score = np.where(ja < jb, 1.0, np.where(ja == jb, 0.5, 0.0))  # inf == inf: both failed, a tie
    n = score.size
    if not n:
        return WinRate(math.nan, math.nan, math.nan, 0, 0, 0, 0)
    wins, ties = int((score == 1.0).sum()), int((score == 0.5).sum())
    lo, hi = wilson_interval(wins + ties / 2.0, n, level)
    return WinRate(float(score.mean()), lo, hi, n, wins, ties, n - wins - ties)


def paired_saving(a, b, *, level: float = LEVEL, n_boot: int = N_BOOT, seed: int = 0) -> dict:
    """Median over pairs of A's saving against B, 1 - J_A / J_B (0.25: A costs 25 % less), with its CI.

    Pairs where either cell failed have no saving and are counted apart (``excluded``)."""
    ja, jb = _vector(a), _vector(b)
    if ja.shape != jb.shape:
        raise ValueError(f"paired costs need equal lengths, got {ja.size} and {jb.size}")
    keep = np.isfinite(ja) & np.isfinite(jb) & (jb > 0)
    s = 1.0 - ja[keep] / jb[keep]
    lo, hi = bootstrap_ci(s, "median", level=level, n_boot=n_boot, seed=seed)
    return {
        "median": float(np.median(s)) if s.size else math.nan,
        "ci": [lo, hi],
        "pairs": int(s.size),
        "excluded": int((~keep).sum()),
    }


def describe(values, failed, *, level: float = LEVEL, n_boot: int = N_BOOT, seed: int = 0) -> dict:
    """One controller on one class: cells, failures (rate, Wilson CI), median with its bootstrap CI, IQR,
    CVaR 90 % (worst-decile mean) with its CI; failed cells count as J = +inf."""
    j = _costs(values, failed)
    n, k = j.size, int(np.asarray(failed, dtype=bool).sum())
    q25, q50, q75 = quartiles(j)
    return {
        "cells": n,
        "failed": k,
        "failure_rate": (k / n) if n else math.nan,
        "failure_rate_ci": list(wilson_interval(k, n, level)),
        "median": q50,
        "median_ci": list(bootstrap_ci(j, "median", level=level, n_boot=n_boot, seed=seed)),
        "q25": q25,
        "q75": q75,
        "iqr": q75 - q25 if math.isfinite(q75) else math.inf,
        "cvar90": cvar(j),
        "cvar90_ci": list(bootstrap_ci(j, "cvar", level=level, n_boot=n_boot, seed=seed)),
    }


def _costs(values, failed) -> np.ndarray:
    """J with failed cells (and a NaN J, which only a failed flight may have) as +inf."""
    j = np.asarray(values, dtype=float).ravel().copy()
    f = np.asarray(failed, dtype=bool).ravel()
    if f.shape != j.shape:
        raise ValueError(f"costs and failure flags need equal lengths, got {j.size} and {f.size}")
    if np.isnan(j[~f]).any():
        raise ValueError("a cell that did not fail has no J (NaN)")
    j[f] = math.inf
    return j
