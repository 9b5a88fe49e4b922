"""Fly the cells of a campaign on an engine, storing each as it lands; learn the variant models first.

The flight function is a parameter (``fly(task) -> metrics``, a module-level function so that workers
can import it): the campaign's machinery does not know what a flight is. Cells already in the store are
not flown again. Cells that need a variant model wait for it; the models missing from the cache are
learned first, on the same workers, while the cells that need none already fly.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from .cells import Task
from .models import ModelCache, ModelJob, learn
from .store import CellStore, clean_metrics

SHIPPED = "shipped"
#: what a flight function may report beside its metrics: timings (vary from run to run), kept with the
#: cell's wall and CPU time and out of the metrics and their digest
TIMING_KEYS = ("step_median_ms",)


def _timing(value) -> float:
    """A stored timing as a float (NaN for anything else: a store file is input)."""
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else math.nan


def split_timing(value: Mapping) -> tuple[dict, dict]:
    """A flight function's answer as (metrics, the timings of :data:`TIMING_KEYS` it holds)."""
    metrics = dict(value)
    return metrics, {k: metrics.pop(k) for k in TIMING_KEYS if k in metrics}


@dataclass(frozen=True)
class FlyJob:
    """A cell for a worker: the flight function and the task (engines may ship ``task.model`` apart)."""

    fly: Callable[[Task], Mapping]
    task: Task


def fly_job(job: FlyJob) -> dict:
    return clean_metrics(job.fly(job.task))


@dataclass
class RunResult:
    """What a run produced: metrics per task key (flown now or found stored), errors, counts, models."""

    metrics: dict[str, dict] = field(default_factory=dict)
    timing: dict[str, dict] = field(default_factory=dict)  # key -> {"wall_s", "cpu_s", TIMING_KEYS} of its flight
    errors: list[dict] = field(default_factory=list)
    store_problems: list[str] = field(default_factory=list)
    flown: int = 0
    skipped: int = 0
    models: dict[str, dict] = field(default_factory=dict)
    elapsed_s: float = 0.0
    busy_s: float = 0.0
    busy_cpu_s: float = 0.0


def run(
    tasks: list[Task],
    fly: Callable[[Task], Mapping],
    store: CellStore,
    engine,
    *,
    model_jobs: Mapping[str, ModelJob] = {},
    model_of: Mapping[str, str] = {},
    cache: ModelCache | None = None,
    learn: Callable[[ModelJob], dict] = learn,
    progress=None,
    log=lambda line: None,
) -> RunResult:
    """Every task not yet stored, on ``engine``. ``model_of``: task key -> model id (absent: the shipped
    model); ``model_jobs``: model id -> how to learn it; ``cache``: where learned models are kept."""
    t_start = time.monotonic()
    res = RunResult()
    todo: list[Task] = []
    for t in tasks:
        entry = store.get(t.key, t.cell)
        if entry is None:
            todo.append(t)
            continue
        res.metrics[t.key] = entry["metrics"]
        res.timing[t.key] = {
            "wall_s": entry.get("wall_s", 0.0),
            "cpu_s": entry.get("cpu_s", 0.0),
            **{k: _timing(entry[k]) for k in TIMING_KEYS if k in entry},
        }
        res.skipped += 1
        if progress is not None:
            progress.skip()
    res.store_problems = list(store.problems)
    if store.problems:
        log(
            f"store: {len(store.problems)} unusable entr{'y' if len(store.problems) == 1 else 'ies'} "
            f"(flown again): {store.problems[0]}" + (", ..." if len(store.problems) > 1 else "")
        )
    paths: dict[str, Path | None] = {SHIPPED: None}
    blocked: dict[str, list[Task]] = {}
    ready: list[Task] = []
    for t in todo:
        mid = model_of.get(t.key, SHIPPED)
        if mid not in paths and cache is not None and mid in model_jobs:
            found = cache.get(model_jobs[mid])
            if found is not None:
                paths[mid] = found
                res.models[mid] = {"airframe": model_jobs[mid].airframe, "cached": True, "path": str(found)}
        if mid in paths:
            ready.append(dataclasses.replace(t, model=paths[mid]))
        else:
            blocked.setdefault(mid, []).append(t)
    jobs: list[str | Task] = []  # a model id to learn, or a task to fly
    for mid in blocked:
        if mid not in model_jobs or cache is None:
            raise ValueError(f"no way to learn model {mid!r}")
        jobs.append(mid)
    jobs += ready
    if blocked and progress is not None:
        progress.set_note(f"learning {len(blocked)} variant model{'s' if len(blocked) > 1 else ''}")
    inflight: dict[int, str | Task] = {}
    counter = 0
    cap = 2 * engine.slots
    try:
        while jobs or inflight:
            while jobs and len(inflight) < cap:
                obj = jobs.pop(0)
                counter += 1
                inflight[counter] = obj
                if isinstance(obj, str):
                    engine.submit(counter, learn, model_jobs[obj])
                else:
                    engine.submit(counter, fly_job, FlyJob(fly, obj))
            for out in engine.collect(timeout_s=1.0):
                obj = inflight.pop(out.index)
                res.busy_s += out.wall_s
                res.busy_cpu_s += out.cpu_s
                if isinstance(obj, str):
                    waiting = blocked.pop(obj)
                    job = model_jobs[obj]
                    if out.error is not None:
                        log(f"model for {job.airframe}: learning failed: {out.error}")
                        res.models[obj] = {"airframe": job.airframe, "error": out.error}
                        for t in waiting:
                            res.errors.append(
                                {
                                    "cell": t.cell.label(),
                                    "key": t.key,
                                    "error": f"no model for {job.airframe}: {out.error}",
                                }
                            )
                            if progress is not None:
                                progress.advance()
                    else:
                        assert cache is not None  # a model is learned only with a cache to keep it (above)
                        path = cache.put(job, out.value)
                        res.models[obj] = {
                            "airframe": job.airframe,
                            "cached": False,
                            "path": str(path),
                            "wall_s": out.wall_s,
                            "cpu_s": out.cpu_s,
                            "report": out.value["report"],
                        }
                        log(f"model for {job.airframe}: learned in {out.wall_s:.0f} s")
                        jobs += [dataclasses.replace(t, model=path) for t in waiting]
                    if progress is not None:
                        progress.set_note(f"learning {len(blocked)} variant models" if blocked else "")
                    continue
                task = obj
                if out.error is not None:
                    res.errors.append({"cell": task.cell.label(), "key": task.key, "error": out.error})
                else:
                    metrics, steps = split_timing(out.value)
                    timing = {"wall_s": out.wall_s, "cpu_s": out.cpu_s, **steps}
                    store.put(task.key, task.cell, metrics, timing)
                    res.metrics[task.key] = metrics
                    res.timing[task.key] = timing
                    res.flown += 1
                if progress is not None:
                    progress.advance()
    finally:
        engine.close()
    res.elapsed_s = time.monotonic() - t_start
    return res
