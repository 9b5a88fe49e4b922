"""``morph-gcs campaign``: a Monte Carlo campaign over a scenario suite, and the plots of one of its cells.

    morph-gcs campaign SUITE --out DIR [--controllers ...] [--seeds ...] [--airframes ...] [--ray ADDRESS]
    morph-gcs campaign plot DIR (--cell KEY | --scenario NAME --seed N [--airframe A])

One parser for both forms (the first word ``plot`` selects the second), so ``morph-gcs campaign --help``
lists every flag.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from morph_core.cliargs import non_negative_int, positive_float, positive_int

from .cells import SPREADS, CampaignError, parse_seeds
from .models import MODEL_SOURCES

PLOT = "plot"
COMPARE = "compare"


def _say(line: str) -> None:
    print(f"campaign: {line}", file=sys.stderr, flush=True)


def _names(text: str) -> tuple[str, ...]:
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    if not names:
        raise argparse.ArgumentTypeError("give one name or more, comma-separated")
    return names


def _seeds(text: str) -> tuple[int, ...]:
    try:
        return parse_seeds(text)
    except CampaignError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _formats(text: str) -> tuple[str, ...]:
    from .plots import FORMATS

    names = _names(text)
    bad = [n for n in names if n not in FORMATS]
    if bad:
        raise argparse.ArgumentTypeError(f"{bad[0]!r}: formats are {', '.join(FORMATS)}")
    return tuple(dict.fromkeys(("png", *names)))


def add_commands(sub) -> None:
    p = sub.add_parser(
        "campaign",
        help="fly every scenario x seed x airframe x controller cell of a suite, "
        "with statistics, a report and plots (or: campaign plot DIR --cell KEY)",
        description=__doc__.split("\n\n")[0].replace("``", ""),
    )
    p.add_argument(
        "suite",
        metavar="SUITE|plot|compare",
        help="a shipped suite (quick, full) or a folder of scenario files; or the word plot, then the campaign "
        "folder; or the word compare, then a --model learned campaign's folder (and --against)",
    )
    p.add_argument("folder", nargs="?", metavar="DIR", help="with plot or compare: the campaign's --out folder")
    p.add_argument(
        "--out",
        type=Path,
        metavar="DIR",
        help="where the store, cells.csv, summary.json, report.md "
        "and plots go (a rerun with the same DIR skips the cells already flown)",
    )
    p.add_argument(
        "--controllers",
        type=_names,
        metavar="A,B,...",
        help="controllers to fly: rows (morph-gcs scenario lists them) or controller specs "
        "(module:Class, path/file.py:Class); default: the suite's (full: every built-in, "
        "without the ablation rows adp_zero_init, adp_airframe), else every row",
    )
    p.add_argument(
        "--seeds",
        type=_seeds,
        metavar="N|A-B|A,B,...",
        help="plant seeds, paired across controllers and airframes: a count (seeds 0..N-1), "
        "a range or a list (default: the suite's, quick 5 per scenario, full 20 per class)",
    )
    p.add_argument(
        "--seeds-per",
        choices=SPREADS,
        help="scenario: every scenario flies every seed; class: the seeds are each class's, seed s flying "
        "the class's scenario s mod n (default: the suite's; full: class, quick and folders: scenario)",
    )
    p.add_argument(
        "--airframes",
        type=_names,
        metavar="A,B,...",
        help="fly every scenario on each airframe: "
        "nominal, a named variant (more-drag, ...), seed:N, or a file (default: the suite's)",
    )
    p.add_argument(
        "--through",
        choices=("inprocess", "mavlink"),
        default="inprocess",
        help="inprocess (default): plant and control pipeline in the worker; mavlink: the full SITL, "
        "one stack per worker on free ports",
    )
    p.add_argument(
        "--workers",
        type=non_negative_int,
        metavar="N",
        help="worker processes (default: one per core); 0 flies in this process",
    )
    p.add_argument(
        "--ray",
        metavar="ADDRESS",
        help="run the cells as Ray tasks: local (start Ray here) or a "
        "cluster's address (needs pip install 'morph-sitl[cluster]')",
    )
    p.add_argument(
        "--campaign-seed",
        type=non_negative_int,
        default=0,
        metavar="N",
        help="the seed of the variant models' data campaigns (default 0); models are cached per seed",
    )
    p.add_argument(
        "--model-cache",
        type=Path,
        metavar="DIR",
        help="where learned variant models are kept "
        "(default DIR/models; share one between campaigns to learn each once)",
    )
    p.add_argument(
        "--learn-minutes-per-span",
        type=positive_float,
        metavar="MIN",
        help="data per span for a variant model (default: bench unknown's)",
    )
    p.add_argument(
        "--model",
        choices=MODEL_SOURCES,
        default="learned",
        help="what a variant airframe's model-based controllers fly: learned (default: a model learned "
        "from the variant's flights) or truth (the same bundle fitted to the variant's own equations "
        "without noise: the reference a learned model is judged against)",
    )
    p.add_argument("--learn-iterations", type=positive_int, metavar="N", help="DAIML iterations for a variant model")
    p.add_argument("--learn-polish", type=non_negative_int, metavar="N", help="L-BFGS steps for a variant model")
    p.add_argument("--bootstrap", type=positive_int, metavar="N", help="bootstrap resamples per CI (default 2000)")
    p.add_argument(
        "--dry-run",
        action="store_true",
        help="fly nothing: print the cells and simulated seconds per class and the models to learn",
    )
    p.add_argument(
        "--estimate-from",
        type=Path,
        metavar="CSV",
        help="with --dry-run: estimate the CPU time from "
        "the cells.csv of an earlier campaign (its CPU seconds per simulated second, per controller)",
    )
    p.add_argument(
        "--formats",
        type=_formats,
        default=("png",),
        metavar="png,pdf,svg",
        help="figure formats besides the 300 dpi PNG",
    )
    p.add_argument(
        "--against",
        type=Path,
        metavar="DIR",
        help="with compare: the --model truth campaign's folder (the same plan); writes the pairs, "
        "summary and report into --out",
    )
    g = p.add_argument_group("plot DIR: trajectories of one pairing (a cell's scenario, seed and airframe)")
    g.add_argument("--cell", metavar="KEY", help="the cell (the key column of cells.csv)")
    g.add_argument("--scenario", metavar="NAME", help="instead of --cell: the scenario ...")
    g.add_argument("--seed", type=non_negative_int, metavar="N", help="... and the seed ...")
    g.add_argument("--airframe", metavar="A", help="... and the airframe (default: the first flown)")
    p.set_defaults(func=_run)


def _engine(args):
    if args.ray is not None:
        from .ray_engine import RayEngine

        return RayEngine(args.ray)
    from .engines import InProcess, ProcessPool

    workers = len(os.sched_getaffinity(0)) if args.workers is None else args.workers
    return InProcess() if workers == 0 else ProcessPool(workers)


def _plan(args, side):
    from .campaign import suite_plan
    from .models import Learning

    base = Learning()
    plan = suite_plan(
        side,
        args.suite,
        controllers=args.controllers,
        seeds=args.seeds,
        airframes=args.airframes,
        spread=args.seeds_per,
        through=args.through,
        campaign_seed=args.campaign_seed,
        learning=Learning(
            args.learn_minutes_per_span or base.minutes_per_span,
            args.learn_iterations or base.iterations,
            base.polish if args.learn_polish is None else args.learn_polish,
        ),
        model=args.model,
    )
    known = set(side.controllers())
    for c in plan.controllers:  # a row, or (with the scenarios' side) any spec of the registry
        if side.check_controller is not None:
            side.check_controller(c)
        elif c not in known:
            raise CampaignError(f"unknown controller {c!r}; choose from {', '.join(sorted(known))}")
    return plan


def _run(args, side=None) -> int:
    from .flight import scenario_side

    side = side or scenario_side()
    if args.suite == PLOT:
        return _plot(args, side)
    if args.suite == COMPARE:
        return _compare(args)
    if args.folder is not None:
        raise CampaignError(f"unexpected {args.folder!r}: the campaign's folder is --out DIR")
    if args.estimate_from is not None and not args.dry_run:
        raise CampaignError("--estimate-from goes with --dry-run")
    if args.dry_run:
        return _dry_run(side, _plan(args, side), args)
    if args.out is None:
        raise CampaignError("give --out DIR: where the cells, table, summary and report go")
    if args.out.exists() and not args.out.is_dir():
        raise CampaignError(f"--out {args.out} is a file; give a folder")
    from ..progress import ProgressBar
    from .campaign import run_campaign
    from .stats import N_BOOT

    plan = _plan(args, side)
    if args.ray is not None and args.workers is not None:
        raise CampaignError("give --ray or --workers, not both (Ray uses the cluster's CPUs)")
    bar = ProgressBar("campaign", 0)
    summary = run_campaign(
        side,
        plan,
        args.out,
        lambda: _engine(args),
        cache_dir=args.model_cache,
        formats=args.formats,
        n_boot=args.bootstrap or N_BOOT,
        progress=bar,
        log=_say,
    )
    c = summary["counts"]
    _say(
        f"{c['cells']} cells ({c['flown']} flown, {c['skipped']} stored before) in {summary['elapsed_s']:.0f} s; "
        f"report {args.out / 'report.md'}"
    )
    for cls in summary["analysis"]["classes"].values():
        if "winner" in cls:
            w = cls["winner"]
            _say(f"  {cls['class']}: {w['controller']} (median J {w['median']:.4g})")
    if c["errors"]:
        first = summary["errors"][0]
        _say(f"{c['errors']} cells not flown (a rerun tries them again); first: {first['cell']}: {first['error']}")
        return 1
    return 0


def _dry_run(side, plan, args) -> int:
    from .campaign import estimate

    e = estimate(side, plan, args.estimate_from)
    print(
        f"{plan.suite}: {e['cells']} cells, {e['simulated_s']:.0f} s simulated; {len(plan.controllers)} "
        f"controllers, {len(plan.seeds)} seeds per {plan.spread}; variant models to learn: "
        f"{', '.join(e['models_to_learn']) or 'none'}"
    )
    for k, c in e["classes"].items():
        print(f"  {k}: {c['cells']} cells, {c['seeds']} seeds, {c['simulated_s']:.0f} s simulated")
    if e["scenarios_without_seeds"]:
        print(f"  no seed falls on: {', '.join(e['scenarios_without_seeds'])} (fewer seeds than scenarios)")
    est = e.get("cpu_estimate")
    if est is not None:
        cores = len(os.sched_getaffinity(0))
        print(
            f"CPU estimate from {est['from']}: {est['cpu_s']:.0f} s, so at least {est['cpu_s'] / cores / 60:.1f} min "
            f"on {cores} cores (without the variant models' learning)"
        )
        for c, v in sorted(est["per_controller"].items(), key=lambda kv: -kv[1]["cpu_s"]):
            print(f"  {c}: {v['cpu_s']:.0f} s ({v['cpu_per_simulated_s'] * 1e3:.1f} ms CPU per simulated s)")
        if est["controllers_without_timings"]:
            print(f"  no timings for: {', '.join(est['controllers_without_timings'])}")
    return 0


def _compare(args) -> int:
    from .against_truth import compare

    if args.folder is None or args.against is None or args.out is None:
        raise CampaignError(
            "campaign compare needs both folders and --out: "
            "morph-gcs campaign compare LEARNED --against TRUTH --out DIR"
        )
    summary = compare(Path(args.folder), args.against, args.out)
    for cls, entry in summary["classes"].items():
        _say(f"{cls}: goal {'met' if entry['goal_met'] else 'not met'}")
        for ctl, c in entry["controllers"].items():
            _say(
                f"  {ctl}: failed {c['failed_learned']} learned / {c['failed_truth']} truth of {c['cells']}, "
                f"median J ratio {c['median_ratio']:.3f}"
            )
        if entry["same_flight"]:
            _say(f"  the same flight on both (no model flown), not counted: {', '.join(entry['same_flight'])}")
    _say(f"report {args.out / 'report.md'}")
    return 0


def _plot(args, side) -> int:
    from .campaign import plot_cell

    if args.folder is None:
        raise CampaignError("campaign plot needs the campaign's folder: morph-gcs campaign plot DIR --cell KEY")
    if args.cell is None and (args.scenario is None or args.seed is None):
        raise CampaignError("campaign plot needs --cell KEY, or --scenario NAME and --seed N")
    paths = plot_cell(
        side,
        Path(args.folder),
        key=args.cell,
        scenario=args.scenario,
        seed=args.seed,
        airframe=args.airframe,
        controllers=args.controllers,
        formats=args.formats,
        cache_dir=args.model_cache,
        log=_say,
    )
    for p in paths:
        print(p)
    return 0
