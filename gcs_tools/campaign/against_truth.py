"""A campaign flown on learned variant models against the same campaign on truth models, cell by cell.

``morph-gcs campaign compare LEARNED --against TRUTH --out DIR`` reads the stores of two campaign folders
with the same plan but for ``--model`` (learned, truth; finished or not: the cells flown so far), pairs
their cells (same scenario, seed, airframe and
controller: the same weather, the same aircraft, the same controller; only its model differs) and
writes ``DIR/cells.csv`` (one row per pair), ``DIR/summary.json`` and ``DIR/report.md``: per class and
controller the failures on each side, the median and the worst J ratio learned / truth, and the goal
"no failure on the learned model, median J within 10 % of the truth model's".

A controller that does not fly the model (the fixed-span LQRs) flies the very same flight on both sides:
where every pair of a controller has the same J and the same failure, it is named as such and not
counted. A cell that one side lacks (not flown yet, or another plan) is counted as missing.
"""

from __future__ import annotations

import json
import math
import statistics
import time
from pathlib import Path

from morph_core.atomic import write_atomic

from .cells import CampaignError

GOAL_RATIO = 1.10  # median J on the learned model at most 10 % above the truth model's
PAIR = ("scenario", "seed", "airframe", "controller")
COLUMNS = (
    "scenario",
    "class",
    "seed",
    "airframe",
    "controller",
    "J_learned",
    "J_truth",
    "ratio",
    "failed_learned",
    "failed_truth",
    "failure_learned",
    "failure_truth",
)


def _read(folder: Path) -> tuple[dict, dict]:
    """(the plan of campaign.json, {pair: row}) from the folder's store: every cell flown so far, so a
    campaign still flying (or stopped) compares on what it has; an entry whose digest fails is skipped."""
    from .cells import Cell
    from .store import CellStore

    try:
        plan = json.loads((folder / "campaign.json").read_text())
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        raise CampaignError(f"{folder}: not a campaign folder ({exc})") from None
    if not isinstance(plan, dict) or not (folder / "cells").is_dir():
        raise CampaignError(f"{folder}: not a campaign folder (no plan or no cells/)")
    store, rows = CellStore(folder), {}  # pair -> row: str keys, J float, failed bool
    for path in sorted(store.dir.glob("*.json")):
        try:
            c = json.loads(path.read_bytes())["cell"]
            cell = Cell(c["scenario"], c["scenario_class"], int(c["seed"]), c["airframe"], c["controller"])
        except (OSError, ValueError, UnicodeDecodeError, KeyError, TypeError):
            continue
        entry = store.get(path.stem, cell)
        if entry is None:
            continue
        m = entry["metrics"]
        row: dict = {"scenario": cell.scenario, "class": cell.scenario_class, "seed": str(cell.seed)}
        row.update(airframe=cell.airframe, controller=cell.controller)
        row.update(J=float(m["J"]), failed=bool(m["failed"]), failure_reason=m["failure_reason"])
        rows[tuple(row[k] for k in PAIR)] = row
    if not rows:
        raise CampaignError(f"{folder}: no cell flown yet")
    return plan, rows


def pairs(learned: dict, truth: dict) -> list[dict]:
    out = []
    for key in sorted(set(learned) & set(truth), key=lambda k: (k[0], int(k[1]), k[2], k[3])):
        lr, tr = learned[key], truth[key]
        jl, jt = lr["J"], tr["J"]
        fl, ft = lr["failed"], tr["failed"]
        ok = not fl and not ft and math.isfinite(jl) and math.isfinite(jt) and jt > 0
        out.append(
            {
                "scenario": key[0],
                "class": lr["class"],
                "seed": int(key[1]),
                "airframe": key[2],
                "controller": key[3],
                "J_learned": jl,
                "J_truth": jt,
                "ratio": jl / jt if ok else math.nan,
                "failed_learned": fl,
                "failed_truth": ft,
                "failure_learned": lr.get("failure_reason", ""),
                "failure_truth": tr.get("failure_reason", ""),
            }
        )
    return out


def _same_flight(rows: list[dict]) -> bool:
    same_j = all(
        r["J_learned"] == r["J_truth"] or (math.isnan(r["J_learned"]) and math.isnan(r["J_truth"])) for r in rows
    )
    return same_j and all(r["failed_learned"] == r["failed_truth"] for r in rows)


def _worst(rows: list[dict]) -> dict:
    """The worst pair of a group: a failure on the learned model first, else the largest ratio."""
    failed = [r for r in rows if r["failed_learned"] and not r["failed_truth"]]
    pick = (
        failed[0]
        if failed
        else max((r for r in rows if math.isfinite(r["ratio"])), key=lambda r: r["ratio"], default=None)
    )
    if pick is None:
        return {}
    return {k: pick[k] for k in ("scenario", "seed", "airframe", "ratio", "failure_learned", "failure_truth")}


def summarize(rows: list[dict]) -> dict:
    """Per class and controller: cells, failures each side, median and worst ratio, the goal."""
    out: dict = {
        "goal": f"no failure on the learned model and median J within {GOAL_RATIO - 1:.0%} of the truth model's",
        "classes": {},
    }
    for cls in sorted({r["class"] for r in rows}):
        in_cls = [r for r in rows if r["class"] == cls]
        entry: dict = {"controllers": {}, "same_flight": []}
        for ctl in sorted({r["controller"] for r in in_cls}):
            group = [r for r in in_cls if r["controller"] == ctl]
            if _same_flight(group):
                entry["same_flight"].append(ctl)
                continue
            ratios = [r["ratio"] for r in group if math.isfinite(r["ratio"])]
            fl = sum(r["failed_learned"] for r in group)
            ft = sum(r["failed_truth"] for r in group)
            med = statistics.median(ratios) if ratios else math.nan
            entry["controllers"][ctl] = {
                "cells": len(group),
                "failed_learned": fl,
                "failed_truth": ft,
                "paired": len(ratios),
                "median_ratio": med,
                "max_ratio": max(ratios) if ratios else math.nan,
                "within_10pct": sum(x <= GOAL_RATIO for x in ratios),
                "worst": _worst(group),
                "goal_met": bool(fl == 0 and ratios and med <= GOAL_RATIO),
            }
        entry["goal_met"] = bool(entry["controllers"]) and all(c["goal_met"] for c in entry["controllers"].values())
        out["classes"][cls] = entry
    return out


def _fmt(v: float, pct: bool = False) -> str:
    if not math.isfinite(v):
        return "-"
    return f"{v:.4f}" if not pct else f"{100 * (v - 1):+.2f} %"


def report_markdown(summary: dict, learned_dir: Path, truth_dir: Path) -> str:
    lines = [
        "# Learned variant models against truth models",
        "",
        f"{summary['date']}, {summary['machine']}. Learned: `{learned_dir}`; truth: `{truth_dir}` "
        "(the same plan, `--model learned` and `--model truth`). A pair is one scenario, seed, airframe and "
        "controller flown on both; the ratio is J on the learned model over J on the truth model.",
        "",
        f"Goal: {summary['goal']}.",
        "",
    ]
    for cls, entry in summary["classes"].items():
        verdict = "met" if entry["goal_met"] else "not met"
        lines += [f"## {cls}: goal {verdict}", ""]
        lines += [
            "| controller | pairs | failed learned | failed truth | median J ratio | worst ratio | within 10 % "
            "| worst cell | goal |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        for ctl, c in entry["controllers"].items():
            w = c["worst"]
            where = f"{w['scenario']} seed {w['seed']} {w['airframe']}" if w else "-"
            if w and w.get("failure_learned"):
                where += f": {w['failure_learned'][:160]}"
            lines.append(
                f"| `{ctl}` | {c['cells']} | {c['failed_learned']} | {c['failed_truth']} | "
                f"{_fmt(c['median_ratio'])} ({_fmt(c['median_ratio'], True)}) | {_fmt(c['max_ratio'])} | "
                f"{c['within_10pct']} of {c['paired']} | {where} | {'yes' if c['goal_met'] else 'no'} |"
            )
        if entry["same_flight"]:
            lines += [
                "",
                "The same flight on both sides (every pair the same J and outcome: the controller does not fly "
                f"the model), not counted: {', '.join(f'`{c}`' for c in entry['same_flight'])}.",
            ]
        lines.append("")
    if summary["missing"]:
        lines.append(f"Cells in one campaign only (not compared): {summary['missing']}.")
    return "\n".join(lines) + "\n"


def compare(learned_dir: Path, truth_dir: Path, out: Path) -> dict:
    """Pair the two campaigns' cells and write cells.csv, summary.json and report.md into ``out``."""
    import os
    import platform

    plan_l, learned = _read(Path(learned_dir))
    plan_t, truth = _read(Path(truth_dir))
    if plan_l.get("model", "learned") != "learned" or plan_t.get("model") != "truth":
        raise CampaignError(
            f"compare wants a --model learned campaign and a --model truth one: {learned_dir} is "
            f"{plan_l.get('model', 'learned')!r}, {truth_dir} is {plan_t.get('model', 'learned')!r}"
        )
    rows = pairs(learned, truth)
    if not rows:
        raise CampaignError(f"{learned_dir} and {truth_dir} have no cell in common")
    summary = {
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "machine": f"{os.cpu_count()} CPUs, {platform.platform(terse=True)}",
        "learned": str(learned_dir),
        "truth": str(truth_dir),
        "pairs": len(rows),
        "missing": len(set(learned) ^ set(truth)),
        **summarize(rows),
    }
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    lines = [",".join(COLUMNS)]
    for r in rows:
        cells = []
        for k in COLUMNS:
            v = r[k]
            cells.append(json.dumps(v) if isinstance(v, str) else repr(v) if isinstance(v, float) else str(v))
        lines.append(",".join(cells))
    write_atomic(out / "cells.csv", ("\n".join(lines) + "\n").encode())
    strict = json.loads(json.dumps(summary, default=str).replace("NaN", "null"))
    write_atomic(out / "summary.json", (json.dumps(strict, indent=1) + "\n").encode())
    write_atomic(out / "report.md", report_markdown(summary, Path(learned_dir), Path(truth_dir)).encode())
    return summary
