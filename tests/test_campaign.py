"""The campaign's machinery (cells, store, pool, Ray, resume, report, CLI) on a seeded computation.

The flight function is a parameter of the campaign; here it is a small seeded computation of the tests'
own (a noisy linear recursion whose gain the "controller" sets), not a flight, so these tests are fast
and say nothing about aircraft. The real flights are tested in tests/test_campaign_flights.py.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import zlib
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest

from gcs_tools.campaign import commands
from gcs_tools.campaign.campaign import Plan, run_campaign, tasks_of
from gcs_tools.campaign.engines import InProcess, ProcessPool
from gcs_tools.campaign.flight import FlightSide

GAINS = {"slow": 0.05, "mid": 0.3, "fast": 0.6, "wild": 1.99}


@dataclass(frozen=True)
class Toy:
    """A stand-in scenario: a name, a class, an airframe, a length."""

    name: str
    scenario_class: str
    airframe: str = "nominal"
    steps: int = 300

    def with_airframe(self, spec: str) -> Toy:
        return replace(self, airframe=spec)


SUITE = (Toy("calm", "easy"), Toy("rough", "hard", steps=400), Toy("rougher", "hard", steps=500))


def toy_columns(task) -> dict:
    """The seed alone fixes the noise (whatever the controller: paired cells); the controller sets the gain."""
    s = task.scenario
    rng = np.random.default_rng([task.cell.seed, zlib.crc32(s.name.encode()), zlib.crc32(s.airframe.encode())])
    noise = rng.normal(0.0, 1.0 if s.scenario_class == "easy" else 2.0, size=(s.steps, 3))
    if task.cell.controller == "crash":
        os._exit(3)  # a worker that dies mid-cell
    if task.cell.controller == "raise":
        raise RuntimeError("this controller raises")
    gain = GAINS[task.cell.controller]
    a = np.array([[0.95, 0.1, 0.0], [-0.1, 0.9, 0.05], [0.0, 0.0, 0.97]])
    x = np.zeros(3)
    xs = np.empty((s.steps, 3))
    for k in range(s.steps):
        x = a @ x - gain * x + 0.1 * noise[k]
        xs[k] = x
    if task.model is not None:  # a model changes the numbers: the right one must reach the worker
        xs *= 1.0 + Path(task.model).read_bytes()[0] / 1e4
    return {"time_s": np.arange(s.steps) * 0.01, "V_m_s": xs[:, 0], "alt_m": xs[:, 1], "span": xs[:, 2]}


def toy_fly(task) -> dict:
    xs = toy_columns(task)
    J = float(0.5 * np.sum(np.column_stack([xs["V_m_s"], xs["alt_m"], xs["span"]]) ** 2) * 0.01)
    failed = not J < 1e3  # the "wild" gain makes the recursion diverge
    return {
        "J": math.nan if failed else J,
        "failed": failed,
        "failure_reason": "divergence" if failed else "",
        "rms_V_m_s": float(np.sqrt(np.mean(xs["V_m_s"] ** 2))),
        "steps": len(xs["time_s"]),
        "model_byte": -1 if task.model is None else Path(task.model).read_bytes()[0],
        "flown_s": len(xs["time_s"]) * 0.01,
    }


def toy_fly_trajectory(task):
    return toy_fly(task), toy_columns(task)


def toy_learn(job) -> dict:
    data = hashlib.sha256(f"{job.airframe_toml}|{job.campaign_seed}".encode()).digest()
    return {"bundle": data, "report": {"toy": True}}


def toy_side(suite=SUITE) -> FlightSide:
    return FlightSide(
        load_suite=lambda name: suite,
        name_of=lambda s: s.name,
        class_of=lambda s: s.scenario_class,
        airframe_of=lambda s: s.airframe,
        with_airframe=lambda s, a: s.with_airframe(a),
        airframe_toml=lambda spec: f"# airframe {spec}\n",
        fly=toy_fly,
        fly_trajectory=toy_fly_trajectory,
        controllers=lambda: tuple(GAINS),
        baseline="slow",
        learn=toy_learn,
        duration_of=lambda s: s.steps * 0.01,
    )


PLAN = Plan("toy", ("slow", "mid", "fast", "wild"), (0, 1, 2, 3, 4), None)


def _cells(out: Path) -> list[dict]:
    with open(out / "cells.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def _metrics(out: Path) -> dict:
    """key -> metrics, as stored (exact floats)."""
    return {p.stem: json.loads(p.read_text())["metrics"] for p in (out / "cells").glob("*.json")}


def _threads_of_a_worker(_) -> tuple[int, str | None, str]:
    import numpy  # noqa: F401  (both bring their OpenBLAS, which starts its threads at import)
    import scipy.linalg  # noqa: F401

    return len(os.listdir("/proc/self/task")), os.environ.get("OPENBLAS_NUM_THREADS"), os.environ.get("HOME", "")


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="counts threads in /proc (Linux)")
def test_a_pool_worker_has_one_thread_and_the_parent_keeps_its_environment(monkeypatch):
    """OpenBLAS threads started at import spun beside the flight (and on the other worker's core)."""
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    pool = ProcessPool(1)
    try:
        pool.submit(0, _threads_of_a_worker, None)
        done: list = []
        while not done:
            done = pool.collect(60.0)
    finally:
        pool.close()
    assert done[0].error is None, done[0].error
    assert done[0].value == (1, "1", os.environ.get("HOME", ""))
    assert "OPENBLAS_NUM_THREADS" not in os.environ and "OMP_NUM_THREADS" not in os.environ


def test_pool_and_in_process_agree_bit_for_bit(tmp_path):
    a = run_campaign(toy_side(), PLAN, tmp_path / "a", InProcess, formats=(), n_boot=200)
    b = run_campaign(toy_side(), PLAN, tmp_path / "b", lambda: ProcessPool(2), formats=(), n_boot=200)
    assert a["counts"]["cells"] == b["counts"]["cells"] == 3 * 5 * 4
    assert a["counts"]["flown"] == 60 and b["engine"] == "process pool" and b["workers"] == 2
    ma, mb = _metrics(tmp_path / "a"), _metrics(tmp_path / "b")
    assert ma == mb and len(ma) == 60
    strip = lambda p: [line.rsplit(",", 3)[0] for line in p.read_text().splitlines()]  # noqa: E731
    assert strip(tmp_path / "a" / "cells.csv") == strip(tmp_path / "b" / "cells.csv")  # all but the times
    # the divergent controller fails everywhere; the others never do; the pairing holds the noise
    rows = _cells(tmp_path / "b")
    assert {r["failed"] for r in rows if r["controller"] == "wild"} == {"True"}
    assert {r["failed"] for r in rows if r["controller"] != "wild"} == {"False"}
    hard = a["analysis"]["classes"]["hard"]
    assert hard["cells"] == 40 and hard["controllers"]["wild"]["failure_rate"] == 1.0
    assert hard["win_rate"]["wild"]["mid"]["rate"] == 0.0 and hard["winner"]["controller"] != "wild"
    assert "vs_baseline" in hard and hard["baseline"] == "slow"


def test_tidy_table_and_outputs(tmp_path):
    s = run_campaign(toy_side(), PLAN, tmp_path, InProcess, n_boot=200, formats=("png", "svg"))
    rows = _cells(tmp_path)
    assert list(rows[0])[:8] == ["scenario", "class", "seed", "airframe", "controller", "J", "failed", "failure_reason"]
    assert list(rows[0])[-3:] == ["wall_s", "cpu_s", "key"] and {"rms_V_m_s", "steps"} <= set(rows[0])
    assert [(r["scenario"], r["seed"], r["controller"]) for r in rows[:5]] == [
        ("calm", "0", "slow"),
        ("calm", "0", "mid"),
        ("calm", "0", "fast"),
        ("calm", "0", "wild"),
        ("calm", "1", "slow"),
    ]
    stored = _metrics(tmp_path)
    assert all(float(r["J"]) == stored[r["key"]]["J"] or r["failed"] == "True" for r in rows)  # repr round trip
    summary = json.loads((tmp_path / "summary.json").read_text())  # strict JSON: no NaN, no Infinity
    assert summary["counts"] == s["counts"] and summary["plan"]["seeds"] == [0, 1, 2, 3, 4]
    md = (tmp_path / "report.md").read_text()
    assert "## Which controller wins, per class" in md and "`slow`" in md and "CVaR 90 %" in md
    for name in ("box_per_class.png", "box_per_class.svg", "win_rate_matrix.png"):
        assert (tmp_path / name).stat().st_size > 1000
    pd = pytest.importorskip("pandas")
    frame = pd.read_csv(tmp_path / "cells.csv")
    assert len(frame) == 60 and frame["failed"].dtype == bool and frame.loc[~frame["failed"], "J"].notna().all()


def toy_fly_timed(task) -> dict:
    """The toy flight, reporting a median control step beside its metrics (as the scenario flight does)."""
    return {**toy_fly(task), "step_median_ms": 0.01 * (task.cell.seed + 1)}


def test_the_step_time_is_a_column_beside_the_times_not_a_metric(tmp_path):
    side = replace(toy_side(), fly=toy_fly_timed)
    run_campaign(side, PLAN, tmp_path / "a", InProcess, formats=(), n_boot=50)
    rows = _cells(tmp_path / "a")
    assert list(rows[0])[-4:] == ["step_median_ms", "wall_s", "cpu_s", "key"]
    assert {float(r["step_median_ms"]) for r in rows if r["seed"] == "2"} == {0.03}
    stored = _metrics(tmp_path / "a")
    assert all("step_median_ms" not in m for m in stored.values())  # nor in the digest: a timing varies
    # the same cells without a step time: the same stored metrics, the column empty
    run_campaign(toy_side(), PLAN, tmp_path / "b", InProcess, formats=(), n_boot=50)
    assert _metrics(tmp_path / "b") == stored and {r["step_median_ms"] for r in _cells(tmp_path / "b")} == {""}
    # a resumed campaign reads it back from the store; a hostile stored value is NaN, not a crash
    entry = next((tmp_path / "a" / "cells").glob("*.json"))
    doc = json.loads(entry.read_text())
    doc["step_median_ms"] = "garbage"
    entry.write_text(json.dumps(doc))
    run_campaign(side, PLAN, tmp_path / "a", InProcess, formats=(), n_boot=50)
    again = {r["key"]: r["step_median_ms"] for r in _cells(tmp_path / "a")}
    assert again[entry.stem] == "nan" and {float(v) for k, v in again.items() if k != entry.stem} <= {
        0.01 * (s + 1) for s in PLAN.seeds
    }


def test_resume_skips_stored_cells_and_reflies_broken_ones(tmp_path):
    first = run_campaign(toy_side(), PLAN, tmp_path, InProcess, formats=(), n_boot=100)
    before = _metrics(tmp_path)
    again = run_campaign(toy_side(), PLAN, tmp_path, InProcess, formats=(), n_boot=100)
    assert again["counts"]["flown"] == 0 and again["counts"]["skipped"] == 60
    files = sorted((tmp_path / "cells").glob("*.json"))
    files[0].write_bytes(files[0].read_bytes()[:40])  # truncated by a crash
    files[1].write_bytes(b"\x00\xff garbage")
    entry = json.loads(files[2].read_text())
    entry["metrics"]["J"] = 0.0  # edited: the digest no longer matches
    files[2].write_text(json.dumps(entry))
    files[3].write_text("[1, 2]")
    (tmp_path / "cells" / f".{files[4].name}.abc.tmp").write_bytes(b"half")  # a killed writer's temp
    logs = []
    third = run_campaign(toy_side(), PLAN, tmp_path, InProcess, formats=(), n_boot=100, log=logs.append)
    assert third["counts"]["flown"] == 4 and third["counts"]["store_problems"] == 4
    assert len([line for line in logs if line.startswith("store:")]) == 1  # reported once
    assert _metrics(tmp_path) == before and not list((tmp_path / "cells").glob(".*.tmp"))
    assert first["analysis"] == third["analysis"]


def test_a_changed_scenario_is_flown_again(tmp_path):
    run_campaign(toy_side(), PLAN, tmp_path, InProcess, formats=(), n_boot=100)
    longer = (SUITE[0], replace(SUITE[1], steps=401), SUITE[2])
    s = run_campaign(toy_side(longer), PLAN, tmp_path, InProcess, formats=(), n_boot=100)
    assert s["counts"]["flown"] == 20 and s["counts"]["skipped"] == 40


def test_variant_models_are_learned_once_and_cached(tmp_path):
    plan = replace(PLAN, controllers=("slow", "mid"), seeds=(0, 1), airframes=("nominal", "more-drag", "seed:3"))
    s = run_campaign(
        toy_side(), plan, tmp_path / "a", lambda: ProcessPool(2), formats=(), n_boot=100, cache_dir=tmp_path / "cache"
    )
    assert s["counts"]["flown"] == 3 * 3 * 2 * 2
    assert sorted(m["airframe"] for m in s["models"].values()) == ["more-drag", "seed:3"]
    assert not any(m["cached"] for m in s["models"].values())
    assert len(list((tmp_path / "cache").glob("*.morph"))) == 2
    rows = _cells(tmp_path / "a")
    assert {r["model_byte"] for r in rows if r["airframe"] == "nominal"} == {"-1"}
    bytes_by_airframe = {a: {r["model_byte"] for r in rows if r["airframe"] == a} for a in ("more-drag", "seed:3")}
    assert all(len(v) == 1 and v != {"-1"} for v in bytes_by_airframe.values())
    # another campaign with the same cache and seed learns nothing; another campaign seed learns again
    s2 = run_campaign(toy_side(), plan, tmp_path / "b", InProcess, formats=(), n_boot=100, cache_dir=tmp_path / "cache")
    assert all(m["cached"] for m in s2["models"].values()) and _metrics(tmp_path / "a") == _metrics(tmp_path / "b")
    s3 = run_campaign(
        toy_side(),
        replace(plan, campaign_seed=1),
        tmp_path / "c",
        InProcess,
        formats=(),
        n_boot=100,
        cache_dir=tmp_path / "cache",
    )
    assert not any(m["cached"] for m in s3["models"].values())
    # a damaged cached bundle is learned again, not flown
    bundle = next((tmp_path / "cache").glob("more-drag-seed0-*.morph"))
    bundle.write_bytes(b"x")
    s4 = run_campaign(toy_side(), plan, tmp_path / "d", InProcess, formats=(), n_boot=100, cache_dir=tmp_path / "cache")
    assert [m["cached"] for m in s4["models"].values() if m["airframe"] == "more-drag"] == [False]


def test_a_dying_worker_and_a_raising_flight_are_reported_not_stored(tmp_path):
    side = replace(toy_side(), controllers=lambda: (*GAINS, "crash", "raise"))
    plan = replace(PLAN, controllers=("mid", "crash", "raise"), seeds=(0,))
    logs = []
    s = run_campaign(side, plan, tmp_path, lambda: ProcessPool(2), formats=(), n_boot=100, log=logs.append)
    assert s["counts"]["flown"] == 3 and s["counts"]["errors"] == 6
    crashed = [e for e in s["errors"] if " crash" in e["cell"]]
    assert crashed and all("worker process died (exit code 3)" in e["error"] for e in crashed)
    assert all("RuntimeError: this controller raises" in e["error"] for e in s["errors"] if " raise" in e["cell"])
    assert len(_metrics(tmp_path)) == 3 and "## Errors" in (tmp_path / "report.md").read_text()


def _cli(argv, side=None):
    from gcs_tools import cli  # here, not at the top: the pool's workers import this module

    args = cli._parser().parse_args(["campaign", *argv])
    return commands._run(args, side or toy_side())


def test_cli_runs_resumes_and_plots(tmp_path, capsys):
    out = tmp_path / "c"
    assert (
        _cli(
            [
                "toy",
                "--out",
                str(out),
                "--seeds",
                "3",
                "--controllers",
                "slow,mid",
                "--workers",
                "0",
                "--bootstrap",
                "100",
            ]
        )
        == 0
    )
    err = capsys.readouterr().err
    assert "campaign: [" in err and "6/18 cells" not in err and "18/18 cells" in err
    assert (
        _cli(
            [
                "toy",
                "--out",
                str(out),
                "--seeds",
                "3",
                "--controllers",
                "slow,mid",
                "--workers",
                "0",
                "--bootstrap",
                "100",
            ]
        )
        == 0
    )
    assert "(0 flown, 18 stored before)" in capsys.readouterr().err
    key = _cells(out)[7]["key"]
    assert _cli(["plot", str(out), "--cell", key]) == 0
    printed = capsys.readouterr().out.split()
    assert len(printed) == 1 and Path(printed[0]).stat().st_size > 1000
    assert _cli(["plot", str(out), "--scenario", "rough", "--seed", "2", "--formats", "pdf"]) == 0
    assert [Path(p).suffix for p in capsys.readouterr().out.split()] == [".png", ".pdf"]


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    root = tmp_path_factory.mktemp("folders")
    (root / "NOCAMPAIGN").mkdir()
    (root / "BADPLAN").mkdir()
    (root / "BADPLAN" / "campaign.json").write_text("{nan")
    run_campaign(
        toy_side(), replace(PLAN, seeds=(0,), controllers=("mid",)), root / "GOOD", InProcess, formats=(), n_boot=50
    )
    return root


@pytest.mark.parametrize(
    "argv, words",
    [
        (["toy", "--out", "X", "--seeds", "abc"], "--seeds"),
        (["toy", "--out", "X", "--seeds", "3-1"], "seeds"),
        (["toy", "--out", "X", "--controllers", "nope"], "unknown controller 'nope'"),
        (["toy", "--out", "X", "--controllers", "mid,mid"], "named twice"),
        (["toy", "--out", "X", "--airframes", "nominal,nominal"], "named twice"),
        (["toy"], "give --out"),
        (["toy", "--out", "X", "--workers", "-1"], "--workers"),
        (["toy", "--out", "X", "--formats", "gif"], "formats are"),
        (["toy", "--out", "X", "--ray", "local", "--workers", "2"], "not both"),
        (["plot"], "folder"),
        (["plot", "NOCAMPAIGN", "--cell", "k"], "not a campaign folder"),
        (["plot", "BADPLAN", "--cell", "k"], "campaign.json"),
        (["plot", "GOOD", "--cell", "nosuchkey"], "no cell with key"),
        (["plot", "GOOD"], "--cell KEY"),
        (["plot", "GOOD", "--scenario", "calm", "--seed", "99"], "no cell of scenario"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(folders, capsys, argv, words):
    argv = [str(folders / a) if a in ("X", "NOCAMPAIGN", "BADPLAN", "GOOD") else a for a in argv]
    from gcs_tools import cli
    from morph_core.cliargs import run_guarded

    try:
        args = cli._parser().parse_args(["campaign", *argv])
    except SystemExit as exc:
        code = exc.code
    else:
        code = run_guarded("morph-gcs", lambda a: commands._run(a, toy_side()), args)
    err = capsys.readouterr().err
    assert code == 2 and words in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_a_scenario_the_seed_cannot_change_is_flown_once(tmp_path):
    side = replace(toy_side(), seeded=lambda s: s.scenario_class != "easy")
    s = run_campaign(side, PLAN, tmp_path, InProcess, formats=(), n_boot=50)
    assert s["counts"]["cells"] == (1 + 5 + 5) * 4 and s["one_seed_scenarios"] == ["calm"]
    assert "Flown at one seed" in (tmp_path / "report.md").read_text()


def test_cells_pair_seeds_across_controllers():
    tasks, jobs, model_of = tasks_of(toy_side(), replace(PLAN, airframes=("nominal", "less-lift")))
    assert len(tasks) == 3 * 2 * 5 * 4 and len(jobs) == 1
    by_pair = {}
    for t in tasks:
        by_pair.setdefault(t.cell.pairing(), set()).add(t.cell.controller)
    assert all(v == set(PLAN.controllers) for v in by_pair.values())
    assert len({t.key for t in tasks}) == len(tasks)
    assert sum(1 for t in tasks if t.key in model_of) == len(tasks) // 2


@pytest.mark.slow
def test_ray_gives_the_pool_s_numbers(tmp_path):
    """A local Ray instance with 2 CPUs flies the same cells as the process pool, bit for bit."""
    ray_module = pytest.importorskip("ray")
    import sys

    from gcs_tools.campaign.ray_engine import RayEngine

    # Ray's workers do not see the tests folder: the toy flight travels by value (real flights are imported)
    ray_module.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    plan = replace(PLAN, seeds=(0, 1, 2), airframes=("nominal", "more-drag"))
    pool = run_campaign(
        toy_side(),
        plan,
        tmp_path / "pool",
        lambda: ProcessPool(2),
        formats=(),
        n_boot=100,
        cache_dir=tmp_path / "cache",
    )
    engines = []

    def local_ray():
        engines.append(RayEngine("local", cpus=2))
        return engines[-1]

    ray = run_campaign(
        toy_side(), plan, tmp_path / "ray", local_ray, formats=(), n_boot=100, cache_dir=tmp_path / "cache"
    )
    assert ray["engine"] == "ray" and ray["counts"]["flown"] == pool["counts"]["flown"] == 3 * 2 * 3 * 4
    assert _metrics(tmp_path / "pool") == _metrics(tmp_path / "ray")
    assert engines[0].slots == 2 and not ray_module.is_initialized()


def test_progress_bar_counts_work_of_this_run_for_its_eta(monkeypatch):
    import io

    from gcs_tools import progress

    clock = [100.0]
    monkeypatch.setattr(progress.time, "monotonic", lambda: clock[0])
    out = io.StringIO()
    bar = progress.ProgressBar("campaign", 10, stream=out, period_s=0.0)
    bar.skip(4)  # found stored: moves the bar, not the rate
    assert "4/10 cells" in out.getvalue() and "ETA" not in out.getvalue()
    clock[0] += 20.0
    bar.advance(2)  # 2 cells in 20 s: 0.1 cells/s, 4 left: 40 s
    last = out.getvalue().splitlines()[-1]
    assert "[##############..........] 6/10 cells, 0.10 cells/s, ETA 40 s" in last
    bar.close()


@pytest.mark.parametrize(
    "argv, words",
    [
        (["nosuchsuite", "--out", "X"], "nosuchsuite"),
        (["BADFOLDER", "--out", "X"], "bad.toml"),
        (["quick", "--out", "X", "--airframes", "nominal,no-such-variant"], "no-such-variant"),
        (["quick", "--out", "X", "--controllers", "lqr_fixed_span,nope"], "unknown controller 'nope'"),
        (["quick", "--out", "FILE"], "is a file"),
    ],
)
def test_bad_suites_and_cells_of_the_real_flights_exit_2_before_any_flight(tmp_path, capsys, argv, words):
    from gcs_tools import cli
    from morph_core.cliargs import run_guarded

    (tmp_path / "BADFOLDER").mkdir()
    (tmp_path / "BADFOLDER" / "bad.toml").write_text("[scenario\nclass = 3")
    (tmp_path / "FILE").write_text("")
    argv = [str(tmp_path / a) if a in ("X", "BADFOLDER", "FILE") else a for a in argv]
    args = cli._parser().parse_args(["campaign", *argv])
    code = run_guarded("morph-gcs", commands._run, args)
    err = capsys.readouterr().err
    assert code == 2 and words in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "X" / "cells").exists()


def test_dry_run_plans_and_estimates_from_an_earlier_table(tmp_path, capsys):
    from gcs_tools.campaign.campaign import estimate

    s = run_campaign(toy_side(), PLAN, tmp_path, InProcess, formats=(), n_boot=50)
    e = estimate(toy_side(), PLAN, tmp_path / "cells.csv")
    assert e["cells"] == 60 and e["classes"]["hard"] == {
        "cells": 40,
        "seeds": 5,
        "simulated_s": pytest.approx(20 * 4 + 20 * 5),
    }
    cpu = sum(float(r["cpu_s"]) for r in _cells(tmp_path))  # the same plan: the estimate is its CPU time
    assert e["cpu_estimate"]["cpu_s"] == pytest.approx(cpu) and s["worker_cpu_s"] == pytest.approx(cpu)
    assert (
        _cli(
            ["toy", "--dry-run", "--estimate-from", str(tmp_path / "cells.csv"), "--controllers", "mid", "--seeds", "5"]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert "toy: 15 cells, 60 s simulated" in out and "CPU estimate" in out and not (tmp_path / "X").exists()
