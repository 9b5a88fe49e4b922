"""The outputs a user reads: the tidy ``cells.csv``, ``summary.json`` and the Markdown report.

``cells.csv`` has one row per cell: the cell's columns first (scenario, class, seed, airframe,
controller), then J, failed, failure_reason, then every other metric the flight function reports (in
sorted order), then the flight's median control step (``step_median_ms``, from ``FlightResult.step_time_ms``;
empty for cells stored without it) and its wall and CPU time in its worker (``wall_s``, ``cpu_s``): not
metrics, they vary from run to run; then the store key (``key``, what ``campaign plot --cell`` takes). Floats are
written by repr, so the table holds exactly the numbers that were computed; failures keep their J
(often NaN). pandas reads it with ``read_csv``.
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

from morph_core.atomic import write_atomic

CELL_COLUMNS = ("scenario", "class", "seed", "airframe", "controller")
FIRST_METRICS = ("J", "failed", "failure_reason")


def table_rows(tasks, result) -> list[dict]:
    """One dict per task with metrics (flown now or stored), in the plan's order."""
    rows = []
    for t in tasks:
        m = result.metrics.get(t.key)
        if m is None:
            continue
        c = t.cell
        rows.append(
            {
                "scenario": c.scenario,
                "class": c.scenario_class,
                "seed": c.seed,
                "airframe": c.airframe,
                "controller": c.controller,
                **m,
                **result.timing.get(t.key, {"wall_s": 0.0, "cpu_s": 0.0}),
                "key": t.key,
            }
        )
    return rows


def write_cells_csv(rows: list[dict], path: Path) -> list[str]:
    last = ("step_median_ms", "wall_s", "cpu_s", "key")
    metrics = sorted({k for r in rows for k in r} - set(CELL_COLUMNS) - set(FIRST_METRICS) - set(last))
    columns = [*CELL_COLUMNS, *FIRST_METRICS, *metrics, *last]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n", restval="")
    w.writeheader()
    for r in rows:
        w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})
    write_atomic(path, buf.getvalue().encode())
    return columns


def _jsonable(o):
    """Strict JSON: inf and NaN become null (the Markdown says what they meant)."""
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    return o


def write_json(obj, path: Path) -> None:
    write_atomic(path, (json.dumps(_jsonable(obj), indent=1, allow_nan=False, default=str) + "\n").encode())


def _j(v: float) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    if v == math.inf:
        return "∞"
    return f"{v:.4g}" if abs(v) < 1e4 else f"{v:.0f}"


def _ci(pair) -> str:
    return f"[{_j(pair[0])}, {_j(pair[1])}]"


def _pct(v: float) -> str:
    return "-" if v is None or math.isnan(v) else f"{100 * v:.0f} %"


def _pct_ci(pair) -> str:
    return f"[{_pct(pair[0])}, {_pct(pair[1])}]"


def _win(w: dict) -> str:
    if not w["pairs"]:
        return "-"
    return f"{_pct(w['rate'])} {_pct_ci(w['ci'])} of {w['pairs']}"


def verdict(cls: dict) -> str:
    """One sentence: which controller wins the class, with its CI and win rate, and against the baseline."""
    w = cls.get("winner")
    if not w:
        return f"**{cls['class']}**: no cell flown."
    text = f"**{cls['class']}**: `{w['controller']}`, median J {_j(w['median'])} (95 % CI {_ci(w['median_ci'])})"
    if "runner_up" in w:
        r = w["win_rate_vs_runner_up"]
        how = "wins" if w["clear"] else "is not clearly ahead: it wins"
        text += (
            f"; it {how} {_pct(r['rate'])} (CI {_pct_ci(r['ci'])}) of {r['pairs']} paired cells against "
            f"`{w['runner_up']}` (median J {_j(cls['controllers'][w['runner_up']]['median'])})"
        )
    base = cls.get("baseline")
    if base and base != w["controller"] and w["controller"] in cls.get("vs_baseline", {}):
        v = cls["vs_baseline"][w["controller"]]
        text += (
            f"; against the weight-matched fixed-span baseline `{base}` it wins {_pct(v['win_rate']['rate'])} "
            f"(CI {_pct_ci(v['win_rate']['ci'])}) with a median paired saving of {_pct(v['saving']['median'])} "
            f"(CI {_pct_ci(v['saving']['ci'])})"
        )
    elif base == w["controller"]:
        text += "; the winner is the weight-matched fixed-span baseline itself"
    return text + "."


def _by_controller(title: str, first: str, ctl: list[str]) -> list[str]:
    """The title and header of a table with a column per controller."""
    head = f"| {first} | " if first else "| | "
    return ["", title, "", head + " | ".join(f"`{k}`" for k in ctl) + " |", "|---" * (len(ctl) + 1) + "|"]


def _seeds_of(c: dict, scenario: str) -> str:
    n = max((len(v["seeds"]) for v in c["per_scenario"][scenario].values()), default=0)
    return f"{n} seed" if n == 1 else f"{n} seeds"


def markdown(summary: dict) -> str:
    p, m = summary["plan"], summary["machine"]
    base = summary["analysis"]["baseline"]
    lines = [
        f"# Campaign `{p['suite']}`",
        "",
        f"{summary['date']}, {m['cpus']} CPUs ({m['platform']}, Python {m['python']}); {summary['engine']} "
        f"with {summary['workers']} worker(s); flown {p['through']}; {summary['counts']['cells']} cells "
        f"({summary['counts']['flown']} flown now, {summary['counts']['skipped']} from the store, "
        f"{summary['counts']['errors']} errors) in {summary['elapsed_s']:.0f} s wall.",
        "",
        f"Controllers: {', '.join(f'`{c}`' for c in p['controllers'])}. Seeds: {len(p['seeds'])} "
        + (
            "per class and airframe, spread over the class's scenarios (seed s flies its scenario s mod n)"
            if p.get("spread") == "class"
            else "per scenario and airframe"
        )
        + ", paired across controllers. Airframes: "
        f"{', '.join(p['airframes']) if p['airframes'] else 'each scenario its own'}.",
    ]
    if summary.get("one_seed_scenarios"):
        lines += [
            "",
            "Flown at one seed, since no noise or wind makes the seed matter (more seeds would repeat "
            "the same numbers): " + ", ".join(f"`{s}`" for s in summary["one_seed_scenarios"]) + ".",
        ]
    if base:
        lines += [
            "",
            f"Weight-matched fixed-span baseline: `{base}` (a fixed-span LQR designed with J's own "
            "weights, the fair reference for what morphing adds).",
        ]
    lines += [
        "",
        "## Which controller wins, per class",
        "",
        "The winner has the lowest median J (a failed cell counts as J = ∞); its win rate is the share of "
        "paired cells (same scenario, seed and airframe) where its J is lower, ties counted half.",
        "",
    ]
    lines += [f"- {verdict(c)}" for c in summary["analysis"]["classes"].values()]
    for c in summary["analysis"]["classes"].values():
        ctl = c["ranking"]
        lines += [
            "",
            f"## Class `{c['class']}`",
            "",
            f"{c['cells']} cells, {c['seeds']} seeds; scenarios: "
            + ", ".join(f"`{s}` ({_seeds_of(c, s)})" for s in c["scenarios"])
            + ".",
            "",
            "| controller | cells | failure rate [95 % CI] | median J [95 % CI] | IQR (q25-q75) "
            "| CVaR 90 % [95 % CI] |" + (f" wins vs `{base}` | saving vs `{base}` [95 % CI] |" if base in ctl else ""),
            "| --- | --- | --- | --- | --- | --- |" + (" --- | --- |" if base in ctl else ""),
        ]
        for k in ctl:
            d = c["controllers"][k]
            row = (
                f"| `{k}` | {d['cells']} | {_pct(d['failure_rate'])} {_pct_ci(d['failure_rate_ci'])} "
                f"| {_j(d['median'])} {_ci(d['median_ci'])} | {_j(d['iqr'])} ({_j(d['q25'])}-{_j(d['q75'])}) "
                f"| {_j(d['cvar90'])} {_ci(d['cvar90_ci'])} |"
            )
            if base in ctl:
                if k == base:
                    row += " - | - |"
                else:
                    v = c["vs_baseline"][k]
                    row += f" {_win(v['win_rate'])} | {_pct(v['saving']['median'])} {_pct_ci(v['saving']['ci'])} |"
            lines.append(row)
        reasons = {k: c["controllers"][k]["failure_reasons"] for k in ctl if c["controllers"][k]["failure_reasons"]}
        if reasons:
            lines += [
                "",
                "Failures: "
                + "; ".join(
                    f"`{k}` " + ", ".join(f"{why or 'unspecified'} x{n}" for why, n in r.items())
                    for k, r in reasons.items()
                )
                + ".",
            ]
        if len(c["scenarios"]) > 1:
            lines += _by_controller(
                "Median J per scenario (its cells pooled over seeds and airframes):", "scenario", ctl
            )
            for sc in c["scenarios"]:
                v = c["per_scenario"][sc]
                lines.append(f"| `{sc}` | " + " | ".join(_j(v[k]["median"]) if k in v else "-" for k in ctl) + " |")
        lines += _by_controller("Paired win rate of the row's controller against the column's:", "", ctl)
        for a in ctl:
            lines.append(
                f"| `{a}` | " + " | ".join("-" if a == b else _pct(c["win_rate"][a][b]["rate"]) for b in ctl) + " |"
            )
    t = summary.get("time_by", {}).get("controller")
    if t:
        lines += [
            "",
            "## Where the time goes",
            "",
            f"Workers were busy {summary['worker_busy_s']:.0f} s wall and {summary['worker_cpu_s']:.0f} s CPU "
            f"in this run ({summary['elapsed_s']:.0f} s elapsed); per controller, over the cells of the table "
            "(CPU seconds grow much less than wall seconds when other work shares the cores):",
            "",
            "| controller | cells | CPU (s) | CPU per cell (s) | wall (s) |",
            "| --- | --- | --- | --- | --- |",
        ]
        lines += [
            f"| `{k}` | {v['cells']} | {v['cpu_s']:.0f} | {v['cpu_s'] / v['cells']:.2f} | {v['wall_s']:.0f} |"
            for k, v in sorted(t.items(), key=lambda kv: -kv[1]["cpu_s"])
        ]
    if summary.get("errors"):
        lines += ["", f"## Errors ({len(summary['errors'])} cells not flown: they are flown again by a rerun)", ""]
        lines += [f"- {e['cell']}: {e['error']}" for e in summary["errors"][:20]]
    if summary.get("plots"):
        lines += ["", "## Plots", ""] + [f"- [{Path(q).name}]({Path(q).name})" for q in summary["plots"]]
    lines += [
        "",
        "Statistics: medians and quartiles by linear interpolation; 95 % CIs by a seeded percentile "
        f"bootstrap ({summary['n_boot']} resamples), the failure rate's by Wilson's score interval; CVaR 90 % is "
        "the mean of the worst tenth of the cells. Definitions: docs/campaigns.md.",
    ]
    return "\n".join(lines) + "\n"
