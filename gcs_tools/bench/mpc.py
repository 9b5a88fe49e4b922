"""``bench mpc``: the MPC's step time against its goal (p99 under 5 ms on 2 cores, in lockstep and at real
time), beside the other learned-model controllers in the same run, and what one MPC flight costs a campaign.

1. **In process, lockstep** (:func:`gcs_tools.scenarios.fly`): the paper scenario and moderate turbulence
   with every row of :data:`ROWS`, seed 0. The step is the vehicle's ``on_step`` + ``after_command`` (the
   MPC's feedback solve at a control instant, its preparation phase the step before), wall clock per step;
   the flight's CPU seconds (``time.process_time`` around the whole call: set-up included).
2. **Through MAVLink, lockstep**: the paper scenario through the whole SITL; the autopilot's latency from
   the sim-link state in to the command out (the preparation runs after the command is out, so it is not in
   it), and the MPC's own solve and preparation times.
3. **Real time**: the same SITL with the plant at ``--speedup 1`` (the MPC budgets MPC_BUDGET of wall clock
   per solve there), GUIDED from x_n(0) to the paper's target for ``seconds``: latency, the gap between
   commands, solve times, fallbacks and J.
4. **Campaign cost**: CPU seconds per simulated second of the MPC (pooled over part 1) times the simulated
   seconds the full suite flies per controller (its default cells: 20 seeds of the seeded scenarios, one of
   the others, 5 airframes).

Timings on a shared machine are noisy: the load average before and after each part is recorded, and the
ratios to ``lqr_learned`` in the same part are given beside the absolute numbers.
"""

from __future__ import annotations

import json
import math
import os
import platform
import tempfile
import time
from dataclasses import replace
from pathlib import Path

ROWS = ("mpc", "lqr_learned", "sdre_coop", "csdre_manifold", "lqr_fixed_span_jw")
SCENARIOS = ("paper", "turbulence-moderate")
REFERENCE = "lqr_learned"
GOAL_P99_MS = 5.0
GOAL_CAMPAIGN_MIN = 30.0  # a full suite (every controller) on 2 cores
CORES = 2


def _load() -> float:
    return os.getloadavg()[0]


def _in_process(seconds: float, log) -> dict:
    from ..scenarios import fly, load_scenario

    out: dict[str, dict[str, dict]] = {}
    for name in SCENARIOS:
        s = load_scenario(name)
        s = replace(s, duration_s=min(seconds, s.duration_s))
        for row in ROWS:
            log(f"in process: {name}, {row}")
            load0, c0 = _load(), time.process_time()
            r = fly(s, row, 0)
            cpu = time.process_time() - c0
            st = r.stats
            out.setdefault(name, {})[row] = {
                "J": r.metrics["J"],
                "failed": r.metrics["failed"],
                "fallbacks": r.metrics["fallbacks"],
                "step_ms": {"median": r.step_time_ms["median"], "p99": r.step_time_ms["p99"]},
                "cpu_s": cpu,
                "flown_s": r.metrics["flown_s"],
                "cpu_per_simulated_s": cpu / r.metrics["flown_s"],
                "iterations": st.get("iterations"),
                "solver": st.get("solver"),
                "load_average": [load0, _load()],
            }
        ref = out[name].get(REFERENCE)
        for v in out[name].values():
            if ref is not None:
                v["p99_ratio_to_" + REFERENCE] = v["step_ms"]["p99"] / ref["step_ms"]["p99"]
    return out


def _mavlink(seconds: float, log) -> dict:
    from ..scenarios import fly, load_scenario

    s = replace(load_scenario("paper"), duration_s=seconds)
    out = {}
    for row in ("mpc", REFERENCE):
        log(f"through MAVLink, lockstep: paper, {row}")
        load0 = _load()
        r = fly(s, row, 0, through="mavlink")
        out[row] = {
            "J": r.metrics["J"],
            "latency_ms": {"median": r.step_time_ms["median"], "p99": r.step_time_ms["p99"]},
            "fallbacks": r.metrics["fallbacks"],
            "solver": r.stats.get("solver"),
            "iterations": r.stats.get("iterations"),
            "load_average": [load0, _load()],
        }
    return out


def _real_time(seconds: float, log) -> dict:
    from autopilot.controllers.mpc import PHYSICS_STEP_S

    from ..api import Sitl
    from ..scenarios import load_scenario
    from ..scenarios.airframes import load_plant_airframe
    from ..scenarios.flight import truth_trims
    from .paper import NO_CLIPPING, TARGET, cost

    paper = load_scenario("paper")
    trim = truth_trims(paper, load_plant_airframe(paper.airframe))[0]
    out = {}
    for row in ("mpc", REFERENCE):
        log(f"real time: paper, {row}, {seconds:g} s of wall clock")
        with tempfile.TemporaryDirectory(prefix="morph-bench-mpc-") as tmp:
            stats_path = Path(tmp) / "autopilot.json"
            args = ["--stats-json", str(stats_path)]
            for p in NO_CLIPPING:
                args += ["--param", p]
            load0 = _load()
            with Sitl(
                controller=row,
                speedup=1.0,
                autopilot_args=args,
                plant_args=["--max-steps", str(int(round(seconds / PHYSICS_STEP_S)))],
            ) as sitl:
                sitl.guided_to(TARGET.airspeed_m_s, TARGET.alt_m)
                sitl.wait_plant_exit()
                sitl.autopilot.stop()
                cols = sitl.truth()
            stats = json.loads(stats_path.read_text())
        c = stats["controller"]
        lat, gap = stats["latency"], stats["command_gap"]
        out[row] = {
            "J": cost(cols, trim, seconds)["cost"],
            "latency_ms": {"median": lat["median_us"] / 1e3, "p99": lat["p99_us"] / 1e3, "max": lat["max_us"] / 1e3},
            "command_gap_ms": {"median": gap["median_ms"], "p99": gap["p99_ms"], "max": gap["max_ms"]},
            "fallbacks": c.get("fallbacks"),
            "fallback_kinds": c.get("fallback_kinds"),
            "failures": c.get("failures"),
            "solver": c.get("solver"),
            "iterations": c.get("iterations"),
            "load_average": [load0, _load()],
        }
    return out


def _campaign_cost(in_process: dict) -> dict:
    from ..campaign.campaign import estimate, suite_plan
    from ..campaign.flight import scenario_side

    side = scenario_side()
    plan = estimate(side, suite_plan(side, "full", controllers=("mpc",)))  # one controller's share
    simulated = plan["simulated_s"]
    cpu: dict[str, float] = {}
    flown: dict[str, float] = {}
    for rows in in_process.values():
        for row, v in rows.items():
            cpu[row] = cpu.get(row, 0.0) + v["cpu_s"]
            flown[row] = flown.get(row, 0.0) + v["flown_s"]
    per = {
        row: {
            "cpu_per_simulated_s": cpu[row] / flown[row],
            "full_suite_cpu_s": cpu[row] / flown[row] * simulated,
            "full_suite_min_on_2_cores": cpu[row] / flown[row] * simulated / CORES / 60.0,
            "cpu_s_per_60_s_flight": cpu[row] / flown[row] * 60.0,
        }
        for row in cpu
    }
    return {
        "full_suite_simulated_s_per_controller": simulated,
        "cells_per_controller": plan["cells"],
        "per_controller": per,
        "goal_min_every_controller": GOAL_CAMPAIGN_MIN,
    }


def run(seconds: float = 60.0, log=lambda line: None) -> dict:
    """Every part of the module docstring; ``seconds`` of flight in each (real time: of wall clock)."""
    result = {
        "benchmark": "mpc",
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(terse=True),
            "python": platform.python_version(),
            "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
        },
        "seconds": seconds,
        "goal_p99_ms": GOAL_P99_MS,
    }
    result["in_process"] = in_process = _in_process(seconds, log)
    result["mavlink_lockstep"] = mavlink = _mavlink(seconds, log)
    result["real_time"] = real_time = _real_time(seconds, log)
    result["campaign_cost"] = _campaign_cost(in_process)
    p99 = {
        "in_process_lockstep": max(v["mpc"]["step_ms"]["p99"] for v in in_process.values()),
        "mavlink_lockstep": mavlink["mpc"]["latency_ms"]["p99"],
        "real_time": real_time["mpc"]["latency_ms"]["p99"],
    }
    goals = {"p99_ms": p99, "p99_met": {k: v < GOAL_P99_MS for k, v in p99.items()}}
    goals.update(cpu_goals(result))
    result["goals"] = goals
    return result


def cpu_goals(r: dict) -> dict:
    """The work the MPC asks of a core in one physics step at its worst percentile, per part: the larger of its
    solve's CPU p99 and its preparation's (they run in different 10 ms steps: the preparation in the step before
    a control instant, after its command is out; the solve at the instant), against the same goal. On a machine
    shared with other jobs the wall-clock p99 measures the scheduler as much as the controller; this measures
    the controller."""
    parts = {
        "in_process_lockstep": [v["mpc"].get("solver") for v in r["in_process"].values()],
        "mavlink_lockstep": [r["mavlink_lockstep"]["mpc"].get("solver")],
        "real_time": [r["real_time"]["mpc"].get("solver")],
    }
    ms = {
        k: max((1e3 * max(s["solve_cpu_p99_s"], s["prepare_cpu_p99_s"]) for s in v if s), default=math.nan)
        for k, v in parts.items()
    }
    return {"cpu_p99_ms": ms, "cpu_p99_met": {k: bool(v < GOAL_P99_MS) for k, v in ms.items()}}


def _f(v, fmt=".3f") -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, fmt)


def markdown(r: dict) -> str:
    m = r["machine"]
    lines = [
        f"MPC step time, {r['date']}, {m['cpus']} CPUs ({m['platform']}, Python {m['python']}), "
        f"{r['seconds']:g} s flights, goal p99 < {r['goal_p99_ms']:g} ms",
        "",
        "In process, lockstep (step = on_step + after_command, wall clock):",
        "",
        "| scenario | controller | J | step median / p99 (ms) | p99 / lqr_learned's | MPC solve p99 wall / CPU (ms) "
        "| MPC preparation p99 wall / CPU (ms) | CPU s per 60 s | fallbacks | iterations median / max "
        "| load average |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, rows in r["in_process"].items():
        for row, v in rows.items():
            it = v.get("iterations") or {}
            its = "-" if it.get("median") is None else f"{it['median']:g} / {it['max']}"
            sv = v.get("solver") or {}
            ms = lambda k, sv=sv: _f(None if sv.get(k) is None else sv[k] * 1e3, ".2f")  # noqa: E731
            mine = row == "mpc"
            lines.append(
                f"| {name} | {row} | {v['J']:.0f} | {_f(v['step_ms']['median'])} / {_f(v['step_ms']['p99'])} "
                f"| {_f(v.get('p99_ratio_to_lqr_learned'), '.0f')} "
                f"| {ms('solve_time_p99_s') + ' / ' + ms('solve_cpu_p99_s') if mine else '-'} "
                f"| {ms('prepare_time_p99_s') + ' / ' + ms('prepare_cpu_p99_s') if mine else '-'} "
                f"| {v['cpu_per_simulated_s'] * 60:.2f} "
                f"| {v['fallbacks']} | {its} | {v['load_average'][0]:.1f}-{v['load_average'][1]:.1f} |"
            )
    for part, title in (("mavlink_lockstep", "Through MAVLink, lockstep"), ("real_time", "Real time (--speedup 1)")):
        lines += [
            "",
            f"{title}, the paper scenario (latency = sim-link state in to command out):",
            "",
            "| controller | J | latency median / p99 (ms) | solve median / p99 (ms) | preparation median / p99 (ms) "
            "| fallbacks | load average |",
            "| --- | --- | --- | --- | --- | --- | --- |",
        ]
        for row, v in r[part].items():
            s = v.get("solver") or {}
            ms = lambda k, s=s: _f(None if s.get(k) is None else s[k] * 1e3)  # noqa: E731
            lines.append(
                f"| {row} | {v['J']:.0f} | {_f(v['latency_ms']['median'])} / {_f(v['latency_ms']['p99'])} "
                f"| {ms('solve_time_median_s')} / {ms('solve_time_p99_s')} "
                f"| {ms('prepare_time_median_s')} / {ms('prepare_time_p99_s')} | {v['fallbacks']} "
                f"| {v['load_average'][0]:.1f}-{v['load_average'][1]:.1f} |"
            )
    c = r["campaign_cost"]
    lines += [
        "",
        f"Campaign cost: the full suite flies {c['full_suite_simulated_s_per_controller']:.0f} simulated s "
        f"({c['cells_per_controller']} cells) per controller:",
        "",
        "| controller | CPU s per simulated s | CPU s per 60 s flight | full suite CPU s | min on 2 cores |",
        "| --- | --- | --- | --- | --- |",
    ]
    for row, v in c["per_controller"].items():
        lines.append(
            f"| {row} | {v['cpu_per_simulated_s']:.4f} | {v['cpu_s_per_60_s_flight']:.2f} "
            f"| {v['full_suite_cpu_s']:.0f} | {v['full_suite_min_on_2_cores']:.1f} |"
        )
    g = r["goals"]
    lines += [
        "",
        "Goal p99 < 5 ms: "
        + ", ".join(f"{k} {v:.2f} ms ({'met' if g['p99_met'][k] else 'NOT met'})" for k, v in g["p99_ms"].items()),
    ]
    if "cpu_p99_ms" in g:
        lines += [
            "",
            "In CPU time (the larger of the solve's and the preparation's p99): "
            + ", ".join(
                f"{k} {v:.2f} ms ({'met' if g['cpu_p99_met'][k] else 'NOT met'})" for k, v in g["cpu_p99_ms"].items()
            ),
        ]
    return "\n".join(lines)


# -- the MPC against the others, from a campaign's table ---------------------------------------------------------


def read_cells(path) -> list[dict]:
    """The rows of a campaign's ``cells.csv`` with the fields :func:`versus` needs typed (J float, failed bool,
    seed int); the rest as read."""
    import csv

    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    for r in rows:
        r["J"] = float(r["J"]) if r["J"] not in ("", None) else math.nan
        r["failed"] = str(r["failed"]).strip().lower() in ("true", "1")
        r["seed"] = int(r["seed"])
    return rows


def versus(rows: list[dict], mpc: str = "mpc", n_boot: int = 2000) -> dict:
    """Per class: every controller against the MPC on the paired cells (same scenario, seed, airframe), with the
    campaign's own statistics (:func:`gcs_tools.campaign.analysis.analyse_class` with the MPC as the baseline):
    the median J with its CI, the win rate against the MPC (Wilson CI), the median paired saving against it
    (bootstrap CI); and who wins against the MPC: the controllers whose win-rate CI lies above 50 %, else the
    best win rate (with "not clear")."""
    from ..campaign.analysis import analyse_class, ordered

    controllers = ordered(r["controller"] for r in rows)
    out = {}
    for k in ordered(r["class"] for r in rows):
        cls = analyse_class([r for r in rows if r["class"] == k], controllers, k, mpc, n_boot)
        if mpc not in cls["controllers"]:
            continue
        rival = {
            c: {
                "median": cls["controllers"][c]["median"],
                "median_ci": cls["controllers"][c]["median_ci"],
                "failure_rate": cls["controllers"][c]["failure_rate"],
                **v,
            }
            for c, v in cls["vs_baseline"].items()
        }
        clear = [c for c, v in rival.items() if v["win_rate"]["pairs"] and v["win_rate"]["ci"][0] > 0.5]
        best = max(rival, key=lambda c: (rival[c]["win_rate"]["rate"], -rival[c]["median"]), default=None)
        out[k] = {
            "cells": cls["cells"],
            "scenarios": cls["scenarios"],
            "mpc": cls["controllers"][mpc],
            "ranking": cls["ranking"],
            "rivals": rival,
            "beat_mpc_clearly": clear,
            "best_against_mpc": best,
        }
    return out


def campaign_header(campaign_dir: Path) -> str:
    """The dated first line of the versus report: the campaign's date and machine (its summary.json)."""
    try:
        summary = json.loads((campaign_dir / "summary.json").read_text())
        m = summary["machine"]
        return (
            f"The MPC against the others per class, campaign `{summary['plan']['suite']}` of {summary['date']}, "
            f"{m['cpus']} CPUs ({m['platform']}, Python {m['python']})"
        )
    except (OSError, KeyError, ValueError, TypeError):
        return "The MPC against the others per class (the campaign's summary.json was not found: no date)"


def versus_markdown(v: dict, mpc: str = "mpc", header: str | None = None) -> str:
    def pct(x):
        return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{100 * x:.0f} %"

    def j(x):
        return "∞" if x == math.inf else ("-" if x is None or math.isnan(x) else f"{x:.0f}")

    lines = [header, ""] if header else []
    for k, c in v.items():
        m = c["mpc"]
        lines += [
            f"**{k}** ({', '.join(c['scenarios'])}; {c['cells']} cells): `{mpc}` median J {j(m['median'])} "
            f"(95 % CI [{j(m['median_ci'][0])}, {j(m['median_ci'][1])}]), rank "
            f"{c['ranking'].index(mpc) + 1} of {len(c['ranking'])}. "
            + (
                "Clearly better than the MPC (win-rate CI above 50 %): "
                f"{', '.join(f'`{x}`' for x in c['beat_mpc_clearly'])}."
                if c["beat_mpc_clearly"]
                else "No controller is clearly better than the MPC; the best win rate against it: "
                f"`{c['best_against_mpc']}`."
            ),
            "",
            "| controller | median J [95 % CI] | win rate vs mpc [95 % CI] (pairs) | median saving vs mpc [95 % CI] |",
            "| --- | --- | --- | --- |",
        ]
        for name in sorted(c["rivals"], key=lambda x: -c["rivals"][x]["win_rate"]["rate"]):
            r = c["rivals"][name]
            w, s = r["win_rate"], r["saving"]
            lines.append(
                f"| {name} | {j(r['median'])} [{j(r['median_ci'][0])}, {j(r['median_ci'][1])}] | "
                f"{pct(w['rate'])} [{pct(w['ci'][0])}, {pct(w['ci'][1])}] ({w['pairs']}) | "
                f"{pct(s.get('median'))} [{pct(s['ci'][0])}, {pct(s['ci'][1])}] |"
            )
        lines.append("")
    return "\n".join(lines)


# -- design variants: what each MPC_* lever does to J, fallbacks and the solve's CPU ---------------------------------

#: name -> MPC_* parameters over the defaults: the control period, the actuator rates, the span's weight and the
#: iteration budget (docs/mpc.md, "Design experiments")
VARIANTS: dict[str, tuple[tuple[str, float], ...]] = {
    "default": (),
    "MPC_DT=0.05": (("MPC_DT", 0.05),),
    "MPC_DT=0.02": (("MPC_DT", 0.02),),
    "rates x10/x20": (("MPC_ELEV_RATE", 10.0), ("MPC_THR_RATE", 1000.0)),
    "MPC_R_SPAN=50": (("MPC_R_SPAN", 50.0),),
    "MPC_R_SPAN=25": (("MPC_R_SPAN", 25.0),),
    "MPC_MAX_ITER=250": (("MPC_MAX_ITER", 250),),
}
VARIANT_SCENARIOS = (("turbulence-moderate", (0, 1, 2, 3, 4)), ("paper", (0,)), ("span-jam-0.2", (0,)))


def variants(
    log=lambda line: None, names=tuple(VARIANTS), scenarios=VARIANT_SCENARIOS, duration_s: float | None = None
) -> dict:
    """Fly ``mpc`` with each variant's parameters (set as the scenario's vehicle parameters) on each scenario and
    seed, in process: J, fallbacks, the solve's CPU p99 and the iterations; ``lqr_learned`` beside it.
    ``duration_s`` shortens every flight (the scenario's own duration by default)."""
    from ..scenarios import fly, load_scenario

    load_average = [_load()]
    flights: list[dict] = []
    out = {
        "benchmark": "mpc variants",
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(terse=True),
            "python": platform.python_version(),
        },
        "load_average": load_average,
        "flights": flights,
    }
    for name, seeds in scenarios:
        base = load_scenario(name)
        if duration_s is not None:
            base = replace(base, duration_s=min(duration_s, base.duration_s))
        for v in (*names, REFERENCE):
            extra = VARIANTS.get(v, ())
            s = replace(base, vehicle_params=(*base.vehicle_params, *extra))
            for seed in seeds:
                log(f"variants: {name}, seed {seed}, {v}")
                r = fly(s, "mpc" if v in VARIANTS else v, seed)
                sol = r.stats.get("solver") or {}
                flights.append(
                    {
                        "scenario": name,
                        "seed": seed,
                        "variant": v,
                        "J": r.metrics["J"],
                        "failed": r.metrics["failed"],
                        "fallbacks": r.metrics["fallbacks"],
                        "solve_cpu_p99_ms": 1e3 * sol["solve_cpu_p99_s"] if sol else None,
                        "iterations_max": (r.stats.get("iterations") or {}).get("max"),
                    }
                )
    load_average.append(_load())
    return out


def variants_markdown(r: dict) -> str:
    import numpy as np

    fl = r["flights"]
    scen = list(dict.fromkeys(f["scenario"] for f in fl))
    names = list(dict.fromkeys(f["variant"] for f in fl))
    lines = [
        f"MPC design variants, {r['date']}, {r['machine']['cpus']} CPUs ({r['machine']['platform']}, Python "
        f"{r['machine']['python']}), load average {r['load_average'][0]:.1f}-{r['load_average'][-1]:.1f}; "
        "J per seed (median over seeds), fallbacks per flight, the solve's CPU p99 per flight",
        "",
        "| variant | " + " | ".join(f"{s} J" for s in scen) + " | fallbacks | solve CPU p99 (ms) |",
        "| --- | " + " | ".join("---" for _ in scen) + " | --- | --- |",
    ]
    for v in names:
        mine = [f for f in fl if f["variant"] == v]
        cells = []
        for s in scen:
            j = [f["J"] for f in mine if f["scenario"] == s]
            txt = ", ".join(f"{x:.0f}" for x in j)
            cells.append(txt + (f" ({float(np.median(j)):.0f})" if len(j) > 1 else ""))
        fb = [f["fallbacks"] for f in mine]
        cpu = [f["solve_cpu_p99_ms"] for f in mine if f["solve_cpu_p99_ms"] is not None]
        lines.append(
            f"| {v} | "
            + " | ".join(cells)
            + f" | {min(fb)}-{max(fb)} | "
            + (f"{min(cpu):.2f}-{max(cpu):.2f}" if cpu else "-")
            + " |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    """``python -m gcs_tools.bench.mpc versus CAMPAIGN_DIR``: the MPC against the others, per class, from a
    campaign's cells.csv; ``python -m gcs_tools.bench.mpc variants``: the design variants (:data:`VARIANTS`)."""
    import argparse

    p = argparse.ArgumentParser(prog="python -m gcs_tools.bench.mpc", description=main.__doc__)
    sub = p.add_subparsers(dest="what", required=True)
    vs = sub.add_parser("versus", help="per class, every controller against the MPC, from a campaign")
    vs.add_argument("campaign", type=Path, help="a campaign's --out folder (with cells.csv) or the csv itself")
    va = sub.add_parser("variants", help="fly the MPC's design variants (minutes)")
    for q in (vs, va):
        q.add_argument("--json", type=Path, help="also write the results here")
        q.add_argument("--markdown", type=Path, help="also write the table here")
    a = p.parse_args(argv)
    if a.what == "versus":
        path = a.campaign / "cells.csv" if a.campaign.is_dir() else a.campaign
        result = versus(read_cells(path))
        text = versus_markdown(result, header=campaign_header(path.parent))
    else:
        result = variants(log=lambda line: print(line, flush=True))
        text = variants_markdown(result)
    print(text)
    if a.json:
        a.json.write_text(json.dumps(result, indent=1, default=str) + "\n")
    if a.markdown:
        a.markdown.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
