"""A whole campaign: plan the cells, fly what the store lacks, write the table, summary, report and plots.

``DIR`` receives ``campaign.json`` (the plan, so ``campaign plot`` and a rerun know it), ``cells/`` (the
store), ``cells.csv``, ``summary.json``, ``report.md`` and the plots; learned variant models go to
``DIR/models`` unless another cache folder is given.
"""

from __future__ import annotations

import json
import os
import platform
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from . import analysis, plots, report, runner
from .cells import CampaignError, Task, cell_key, fingerprint
from .cells import plan as plan_cells
from .flight import DEFAULT_SEEDS, SUITE_DEFAULTS, FlightSide, is_nominal
from .models import MODEL_SOURCES, Learning, ModelCache, ModelJob
from .stats import N_BOOT
from .store import CellStore

PLAN_FILE = "campaign.json"


@dataclass(frozen=True)
class Plan:
    """What to fly: the suite, controllers, seeds and airframes (None: each scenario's own), how; ``spread``:
    every scenario flies every seed ("scenario") or the seeds are each class's, spread over its
    scenarios ("class", :func:`.cells.assign_seeds`)."""

    suite: str
    controllers: tuple[str, ...]
    seeds: tuple[int, ...]
    airframes: tuple[str, ...] | None = None
    through: str = "inprocess"
    campaign_seed: int = 0
    learning: Learning = field(default_factory=Learning)
    spread: str = "scenario"
    model: str = "learned"  # a variant's model: learned from its flights, or its own equations (models.py)

    def as_dict(self) -> dict:
        return {
            **asdict(self),
            "controllers": list(self.controllers),
            "seeds": list(self.seeds),
            "airframes": None if self.airframes is None else list(self.airframes),
        }

    @classmethod
    def from_dict(cls, d: dict) -> Plan:
        try:
            return cls(
                str(d["suite"]),
                tuple(d["controllers"]),
                tuple(int(s) for s in d["seeds"]),
                None if d["airframes"] is None else tuple(d["airframes"]),
                str(d["through"]),
                int(d["campaign_seed"]),
                Learning(**d["learning"]),
                str(d.get("spread", "scenario")),  # a plan written before seeds could be spread per class
                str(d.get("model", "learned")),  # a plan written before the truth models
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise CampaignError(f"{PLAN_FILE}: not a campaign plan ({exc})") from None


def suite_plan(
    side: FlightSide,
    suite: str,
    *,
    controllers=None,
    seeds=None,
    airframes=None,
    spread: str | None = None,
    through: str = "inprocess",
    campaign_seed: int = 0,
    learning: Learning | None = None,
    model: str = "learned",
) -> Plan:
    """The plan of ``suite`` with what its file and :data:`.flight.SUITE_DEFAULTS` say, each overridden
    by the argument given (None: the suite's). A suite with ``seeds_per_class = N`` flies seeds 0..N-1
    spread per class; one without, the default count of seeds per scenario."""
    defaults = SUITE_DEFAULTS.get(suite, {"seeds": DEFAULT_SEEDS, "airframes": None})
    said = side.suite_campaign(suite)
    per_class = said.get("seeds_per_class")
    return Plan(
        suite,
        tuple(controllers or said.get("controllers") or side.controllers()),
        tuple(seeds or range(per_class or defaults["seeds"])),
        tuple(airframes) if airframes else defaults["airframes"],
        through,
        campaign_seed,
        learning or Learning(),
        spread or ("class" if per_class else "scenario"),
        model,
    )


def tasks_of(side: FlightSide, plan: Plan) -> tuple[list[Task], dict[str, ModelJob], dict[str, str]]:
    """(tasks in plan order, model id -> how to learn it, task key -> model id for variant airframes)."""
    if plan.through not in ("inprocess", "mavlink"):
        raise CampaignError(f"through must be inprocess or mavlink, got {plan.through!r}")
    if plan.model not in MODEL_SOURCES:
        raise CampaignError(f"model must be one of {', '.join(MODEL_SOURCES)}, got {plan.model!r}")
    scenarios = side.load_suite(plan.suite)
    if not scenarios:
        raise CampaignError(f"suite {plan.suite!r} has no scenario")
    cells = plan_cells(
        scenarios,
        plan.seeds,
        plan.controllers,
        plan.airframes,
        name_of=side.name_of,
        class_of=side.class_of,
        airframe_of=side.airframe_of,
        seeded=side.seeded,
        spread=plan.spread,
    )
    by_name = {side.name_of(s): s for s in scenarios}
    placed: dict[tuple[str, str], object] = {}
    model_jobs: dict[str, ModelJob] = {}
    model_for: dict[str, str] = {}
    tasks, model_of = [], {}
    for c in cells:
        if (c.scenario, c.airframe) not in placed:
            s = by_name[c.scenario]
            placed[(c.scenario, c.airframe)] = s if plan.airframes is None else side.with_airframe(s, c.airframe)
        scenario = placed[(c.scenario, c.airframe)]
        mid = runner.SHIPPED
        if not is_nominal(c.airframe):
            if c.airframe not in model_for:
                job = ModelJob(
                    c.airframe, side.airframe_toml(c.airframe), plan.campaign_seed, plan.learning, plan.model
                )
                model_for[c.airframe] = job.key()
                model_jobs[job.key()] = job
            mid = model_for[c.airframe]
        key = cell_key(c, fingerprint(scenario), plan.through, mid)
        tasks.append(Task(c, scenario, plan.through, None, key))
        if mid != runner.SHIPPED:
            model_of[key] = mid
    return tasks, model_jobs, model_of


def _machine() -> dict:
    return {
        "cpus": os.cpu_count(),
        "platform": platform.platform(terse=True),
        "python": platform.python_version(),
        "processor": platform.processor() or platform.machine(),
    }


def run_campaign(
    side: FlightSide,
    plan: Plan,
    out: Path,
    make_engine,
    *,
    cache_dir: Path | None = None,
    formats=("png",),
    n_boot: int = N_BOOT,
    progress=None,
    log=lambda line: None,
) -> dict:
    """Fly ``plan`` into ``out`` on the engine ``make_engine()`` returns (started once the plan is known
    to be sound, closed when done); returns the summary."""
    out = Path(out)
    tasks, model_jobs, model_of = tasks_of(side, plan)
    out.mkdir(parents=True, exist_ok=True)
    report.write_json(plan.as_dict(), out / PLAN_FILE)
    engine = make_engine()
    log(
        f"{plan.suite}: {len(tasks)} cells ({len(plan.controllers)} controllers, {len(plan.seeds)} seeds) on "
        f"{engine.name} ({engine.slots} worker{'s' if engine.slots != 1 else ''}), flown {plan.through}"
    )
    if progress is not None:
        progress.total = len(tasks)
    store = CellStore(out)
    cache = ModelCache(Path(cache_dir) if cache_dir is not None else out / "models")
    workers, engine_name = engine.slots, engine.name
    result = runner.run(
        tasks,
        side.fly,
        store,
        engine,
        model_jobs=model_jobs,
        model_of=model_of,
        cache=cache,
        progress=progress,
        log=log,
        learn=side.learn,
    )
    if progress is not None:
        progress.close()
    rows = report.table_rows(tasks, result)
    columns = report.write_cells_csv(rows, out / "cells.csv")
    baseline = side.baseline if side.baseline in plan.controllers else None
    summary_stats = analysis.analyse(rows, list(plan.controllers), baseline, n_boot=n_boot)
    figures = []
    if rows and formats:  # no formats: no figures (the tests, a quick look at the table)
        figures += plots.box_plots(rows, summary_stats, list(plan.controllers), out / "box_per_class", formats)
        figures += plots.win_matrix(summary_stats, out / "win_rate_matrix", formats)
    summary = {
        "format": "morph-campaign-summary/1",
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        "machine": _machine(),
        "plan": plan.as_dict(),
        "engine": engine_name,
        "workers": workers,
        "counts": {
            "cells": len(tasks),
            "flown": result.flown,
            "skipped": result.skipped,
            "errors": len(result.errors),
            "store_problems": len(result.store_problems),
        },
        "elapsed_s": result.elapsed_s,
        "worker_busy_s": result.busy_s,
        "worker_cpu_s": result.busy_cpu_s,
        "time_by": _time_by(rows),
        "columns": columns,
        "models": result.models,
        "errors": result.errors,
        "store_problems": result.store_problems,
        "n_boot": n_boot,
        "one_seed_scenarios": _one_seed(side, tasks, plan),
        "analysis": summary_stats,
        "plots": [p.name for p in figures],
    }
    report.write_json(summary, out / "summary.json")
    (out / "report.md").write_text(report.markdown(summary))
    return summary


def _one_seed(side: FlightSide, tasks: list[Task], plan: Plan) -> list[str]:
    """Scenarios the seed cannot change, flown at their first seed only (:func:`.cells.plan`)."""
    if len(plan.seeds) < 2:
        return []
    return list(dict.fromkeys(t.cell.scenario for t in tasks if not side.seeded(t.scenario)))


def _time_by(rows: list[dict]) -> dict:
    """Where the time goes: the flights' wall and CPU seconds in their workers, summed per controller and
    per class (stored cells count with the times of the run that flew them)."""
    out: dict[str, dict[str, dict]] = {"controller": {}, "class": {}}
    for r in rows:
        for what in ("controller", "class"):
            t = out[what].setdefault(r[what], {"cells": 0, "wall_s": 0.0, "cpu_s": 0.0})
            t["cells"] += 1
            t["wall_s"] += r["wall_s"]
            t["cpu_s"] += r["cpu_s"]
    return out


def load_plan(out: Path) -> Plan:
    p = Path(out) / PLAN_FILE
    try:
        data = json.loads(p.read_text())
    except FileNotFoundError:
        raise CampaignError(
            f"{out}: no {PLAN_FILE}: not a campaign folder (run morph-gcs campaign SUITE --out DIR)"
        ) from None
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        raise CampaignError(f"{p}: unreadable ({type(exc).__name__})") from None
    if not isinstance(data, dict):
        raise CampaignError(f"{p}: not a campaign plan")
    return Plan.from_dict(data)


def plot_cell(
    side: FlightSide,
    out: Path,
    *,
    key: str | None = None,
    scenario: str | None = None,
    seed: int | None = None,
    airframe: str | None = None,
    controllers=None,
    formats=("png",),
    cache_dir: Path | None = None,
    log=lambda line: None,
) -> list[Path]:
    """Fly again, with trajectories, every controller of one pairing (a cell's scenario, seed and airframe)
    and plot them; a re-flown J that differs from the stored one is reported (cells are deterministic)."""
    out = Path(out)
    plan = load_plan(out)
    tasks, model_jobs, model_of = tasks_of(side, plan)
    if key is not None:
        match = [t for t in tasks if t.key == key]
        if not match:
            raise CampaignError(f"no cell with key {key!r} in this campaign (see the key column of cells.csv)")
        scenario, seed, airframe = match[0].cell.pairing()
    chosen = [
        t
        for t in tasks
        if t.cell.scenario == scenario
        and t.cell.seed == seed
        and (airframe is None or t.cell.airframe == airframe)
        and (controllers is None or t.cell.controller in controllers)
    ]
    if not chosen:
        raise CampaignError(
            f"no cell of scenario {scenario!r}, seed {seed}"
            + (f", airframe {airframe!r}" if airframe else "")
            + " in this campaign"
        )
    airframe = chosen[0].cell.airframe
    chosen = [t for t in chosen if t.cell.airframe == airframe]
    cache = ModelCache(Path(cache_dir) if cache_dir is not None else out / "models")
    store = CellStore(out)
    flights = {}
    for t in chosen:
        model = None
        if t.key in model_of:
            model = cache.get(model_jobs[model_of[t.key]])
            if model is None:
                raise CampaignError(f"the model for {airframe} is not in the cache: run the campaign first")
        metrics, columns = side.fly_trajectory(Task(t.cell, t.scenario, t.through, model, t.key))
        stored = store.get(t.key, t.cell)
        if stored is not None and repr(stored["metrics"]["J"]) != repr(float(metrics["J"])):
            log(f"note: {t.cell.label()}: J {metrics['J']!r} flown again, {stored['metrics']['J']!r} stored")
        flights[t.cell.controller] = columns
    stem = f"trajectory_{scenario}_seed{seed}_{airframe}".replace(":", "_").replace("/", "_")
    return plots.trajectories(
        flights, out / stem, f"{scenario}, seed {seed}, airframe {airframe} ({plan.through})", formats
    )


def estimate(side: FlightSide, plan: Plan, timings: Path | None = None) -> dict:
    """The plan without flying it: cells and simulated seconds per class, the models to learn, and, from
    the ``cells.csv`` of an earlier campaign (``timings``), the CPU seconds it will take: per controller,
    its CPU seconds per simulated second there (its cells' ``cpu_s`` over their ``flown_s``, pooled)
    times the simulated seconds planned. Cells of a controller the table lacks are counted apart."""
    tasks, model_jobs, _ = tasks_of(side, plan)
    per_class: dict[str, dict] = {}
    seeds: dict[str, set] = {}
    sim: dict[str, float] = {}
    for t in tasks:
        d = side.duration_of(t.scenario)
        c = per_class.setdefault(t.cell.scenario_class, {"cells": 0, "simulated_s": 0.0})
        c["cells"] += 1
        c["simulated_s"] += d
        seeds.setdefault(t.cell.scenario_class, set()).add(t.cell.seed)
        sim[t.cell.controller] = sim.get(t.cell.controller, 0.0) + d
    for k, c in per_class.items():
        c["seeds"] = len(seeds[k])
    flown = {t.cell.scenario for t in tasks}
    out = {
        "cells": len(tasks),
        "classes": per_class,
        "models_to_learn": sorted(j.airframe for j in model_jobs.values()),
        "simulated_s": sum(sim.values()),
        # spread per class with fewer seeds than a class has scenarios: some get none
        "scenarios_without_seeds": [n for n in map(side.name_of, side.load_suite(plan.suite)) if n not in flown],
    }
    if timings is not None:
        import csv

        try:
            with open(timings, newline="") as fh:
                rows = list(csv.DictReader(fh))
            cpu: dict[str, float] = {}
            flown_s: dict[str, float] = {}
            for r in rows:
                if r.get("cpu_s") and r.get("flown_s") not in (None, "", "nan"):
                    cpu[r["controller"]] = cpu.get(r["controller"], 0.0) + float(r["cpu_s"])
                    flown_s[r["controller"]] = flown_s.get(r["controller"], 0.0) + float(r["flown_s"])
        except (OSError, KeyError, ValueError) as exc:
            raise CampaignError(f"{timings}: not a campaign's cells.csv with cpu_s ({exc})") from None
        rate = {c: cpu[c] / flown_s[c] for c in cpu if flown_s[c] > 0}
        per = {c: {"cpu_per_simulated_s": rate[c], "cpu_s": rate[c] * s} for c, s in sim.items() if c in rate}
        out["cpu_estimate"] = {
            "from": str(timings),
            "per_controller": per,
            "cpu_s": sum(v["cpu_s"] for v in per.values()),
            "controllers_without_timings": sorted(set(sim) - set(rate)),
        }
    return out
