"""From the tidy rows of a campaign to its summary: per class and controller the statistics of
:mod:`.stats`, the paired win-rate matrix, the comparison with the baseline and the winner.

Rows are dicts with at least ``scenario``, ``class``, ``seed``, ``airframe``, ``controller``, ``J`` and
``failed``. Pairs are the cells of two controllers with the same scenario, seed and airframe; a class's
pairs pool all its scenarios. Per scenario of a class, each controller's cells, seeds, median J and
failure rate say what each scenario contributed (with seeds spread per class, a scenario has only its
share of the class's seeds).
"""

from __future__ import annotations

import math

import numpy as np

from .stats import N_BOOT, describe, paired_saving, paired_win_rate, quartiles, stream_seed


def _cost(row: dict) -> float:
    return math.inf if row["failed"] else float(row["J"])


def ordered(values) -> list:
    return list(dict.fromkeys(values))


def paired(rows: list[dict], a: str, b: str) -> tuple[np.ndarray, np.ndarray]:
    """J of A and of B (inf: failed) over the pairings both flew, in a stable order."""
    ja, jb = {}, {}
    for r in rows:
        key = (r["scenario"], int(r["seed"]), r["airframe"])
        if r["controller"] == a:
            ja[key] = _cost(r)
        elif r["controller"] == b:
            jb[key] = _cost(r)
    common = sorted(set(ja) & set(jb))
    return np.array([ja[k] for k in common]), np.array([jb[k] for k in common])


def per_scenario(rows: list[dict], controllers: list[str]) -> dict:
    """Scenario -> controller -> cells, the seeds flown (sorted), median J (failed: inf), failure rate."""
    out: dict = {}
    for s in ordered(r["scenario"] for r in rows):
        out[s] = {}
        for c in controllers:
            mine = [r for r in rows if r["scenario"] == s and r["controller"] == c]
            if mine:
                out[s][c] = {
                    "cells": len(mine),
                    "seeds": sorted({int(r["seed"]) for r in mine}),
                    "median": quartiles([_cost(r) for r in mine])[1],
                    "failure_rate": sum(1 for r in mine if r["failed"]) / len(mine),
                }
    return out


def analyse_class(
    rows: list[dict], controllers: list[str], name: str, baseline: str | None, n_boot: int = N_BOOT
) -> dict:
    ctl = [c for c in controllers if any(r["controller"] == c for r in rows)]
    per = {}
    for c in ctl:
        mine = [r for r in rows if r["controller"] == c]
        per[c] = describe([r["J"] for r in mine], [r["failed"] for r in mine], n_boot=n_boot, seed=stream_seed(name, c))
        reasons = ordered(r["failure_reason"] for r in mine if r["failed"])
        per[c]["failure_reasons"] = {
            why: sum(1 for r in mine if r["failed"] and r["failure_reason"] == why) for why in reasons
        }
    wins = {a: {b: paired_win_rate(*paired(rows, a, b)).as_dict() for b in ctl if b != a} for a in ctl}
    # the ranking: median J (failures as inf), then the worst-decile mean, then the failure rate
    rank = sorted(ctl, key=lambda c: (per[c]["median"], per[c]["cvar90"], per[c]["failure_rate"], c))
    out = {
        "class": name,
        "cells": len(rows),
        "scenarios": ordered(r["scenario"] for r in rows),
        "seeds": len({int(r["seed"]) for r in rows}),
        "controllers": per,
        "per_scenario": per_scenario(rows, ctl),
        "win_rate": wins,
        "ranking": rank,
    }
    if rank:
        winner = rank[0]
        top = {"controller": winner, "median": per[winner]["median"], "median_ci": per[winner]["median_ci"]}
        out["winner"] = top
        if len(rank) > 1:
            w = wins[winner][rank[1]]
            top.update(
                {"runner_up": rank[1], "win_rate_vs_runner_up": w, "clear": bool(w["pairs"] and w["ci"][0] > 0.5)}
            )
    if baseline in per:
        out["baseline"] = baseline
        out["vs_baseline"] = {
            c: {
                "win_rate": wins[c][baseline],
                "saving": paired_saving(
                    *paired(rows, c, baseline), n_boot=n_boot, seed=stream_seed(name, c, baseline, "saving")
                ),
            }
            for c in ctl
            if c != baseline
        }
    return out


def analyse(rows: list[dict], controllers: list[str], baseline: str | None = None, n_boot: int = N_BOOT) -> dict:
    """Per class (in the order of the rows): :func:`analyse_class`."""
    classes = ordered(r["class"] for r in rows)
    return {
        "classes": {
            k: analyse_class([r for r in rows if r["class"] == k], controllers, k, baseline, n_boot) for k in classes
        },
        "baseline": baseline,
    }
