"""``morph-gcs scenario``: list, show, check and fly scenarios (docs/scenarios.md)."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from morph_core.cliargs import check_output_files, non_negative_int


def _scenarios(args):
    from .suites import load_scenario, load_suite, shipped_suites

    out: list = []
    for item in args.what:
        if item in shipped_suites() or Path(item).is_dir():
            out.extend(load_suite(item))
        else:
            out.append(load_scenario(item))
    return out


def _list(args) -> int:
    from .suites import load_suite, shipped_scenarios, shipped_suites

    for name in shipped_suites():
        print(f"suite {name}: {', '.join(s.name for s in load_suite(name))}")
    for name in shipped_scenarios():
        print(f"scenario {name}")
    from .controllers import controller_rows

    print(f"controllers: {', '.join(controller_rows())}")
    return 0


def _check(args) -> int:
    from .airframes import load_plant_airframe
    from .flight import truth_trims

    for s in _scenarios(args):
        trims = truth_trims(s, load_plant_airframe(s.airframe))  # raises TrimError (one line) without one
        print(
            f"{s.name} ({s.scenario_class}): {len(s.targets)} targets over {s.duration_s:g} s, airframe "
            f"{s.airframe}, trims ok (alpha {min(t.alpha_rad for t in trims):.3f}.."
            f"{max(t.alpha_rad for t in trims):.3f} rad)"
        )
    return 0


def _show(args) -> int:
    from dataclasses import asdict

    for s in _scenarios(args):
        print(json.dumps(asdict(s), indent=1, default=str))
    return 0


def _fmt(v) -> str:
    if isinstance(v, float):
        return "nan" if math.isnan(v) else f"{v:.6g}"
    return str(v)


TRUTH = "truth"


def _model_arg(text: str) -> str | Path:
    return TRUTH if text == TRUTH else Path(text)


def _truth_model(scenario, cache_dir: Path | None) -> Path:
    """The truth model of the scenario's airframe (gcs_tools.campaign.models.truth_model), cached."""
    import tempfile

    from ..campaign.models import Learning, ModelCache, ModelJob, cached_model
    from .airframes import plant_airframe

    job = ModelJob(scenario.airframe, plant_airframe(scenario.airframe).read_text(), 0, Learning(), TRUTH)
    cache = ModelCache(cache_dir or Path(tempfile.gettempdir()) / "morph-sitl-truth-models")
    return cached_model(job, cache, log=lambda line: print(line, flush=True))


def _fly(args) -> int:
    check_output_files(("--json", args.json))
    from .flight import fly

    rows = []
    for s in _scenarios(args):
        model = _truth_model(s, args.model_cache) if args.model == TRUTH else args.model
        for controller in args.controller or ["lqr_span_input"]:
            r = fly(s, controller, args.seed, through=args.through, model=model)
            m = r.metrics
            print(
                f"{s.name} {controller} seed {args.seed} ({args.through}): J {_fmt(m['J'])}, J_total "
                f"{_fmt(m['J_total'])}, settle {_fmt(m['settle_time_s'])} s"
                + (f", FAILED: {m['failure_reason']}" if m["failed"] else ""),
                flush=True,
            )
            rows.append(
                {
                    "scenario": r.scenario,
                    "class": r.scenario_class,
                    "controller": controller,
                    "seed": r.seed,
                    "airframe": r.airframe,
                    "through": r.through,
                    **m,
                    "wall_s": r.wall_s,
                }
            )
    if args.json:
        import os
        import platform
        import time

        doc = {
            "date": time.strftime("%Y-%m-%d %H:%M:%S"),
            "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
            "flights": rows,
        }
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(doc, indent=1, default=_fmt))
    return 0


def _parity(args) -> int:
    check_output_files(("--json", args.json))
    from . import parity

    r = parity.run(
        _scenarios(args),
        args.controller or ["lqr_fixed_span", "lqr_span_input"],
        args.seed,
        log=lambda line: print(f"parity: {line}", file=sys.stderr, flush=True),
    )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(r, indent=1))
    sys.stdout.write(parity.markdown(r))
    return 0


def _explain(args) -> int:
    from .csdre_failure import explain, markdown

    r = explain(model=args.model)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(r, indent=1))
    sys.stdout.write(markdown(r))
    return 0


def add_commands(sub) -> None:
    p = sub.add_parser("scenario", help="scenarios as data: list, show, check and fly them")
    ssub = p.add_subparsers(
        dest="scenario_command",
        required=True,
        metavar="ACTION",
        help="list, check, show, fly, parity or explain-csdre (morph-gcs scenario ACTION --help)",
    )
    ls = ssub.add_parser("list", help="the shipped suites and scenarios")
    ls.set_defaults(func=_list)
    what = dict(
        nargs="+",
        metavar="SCENARIO",
        help="a shipped scenario or suite name, a scenario .toml file, or a folder of them",
    )
    ck = ssub.add_parser("check", help="read scenarios and check every target has a trim in the plant")
    ck.add_argument("what", **what)
    ck.set_defaults(func=_check)
    sh = ssub.add_parser("show", help="print scenarios as read (JSON)")
    sh.add_argument("what", **what)
    sh.set_defaults(func=_show)
    fl = ssub.add_parser("fly", help="fly scenarios and print their metrics (docs/metrics.md)")
    fl.add_argument("what", **what)
    fl.add_argument(
        "--controller",
        action="append",
        metavar="NAME",
        help="a controller or benchmark row (repeatable; default lqr_span_input; morph-gcs scenario list names them)",
    )
    fl.add_argument(
        "--seed",
        type=non_negative_int,
        default=0,
        help="the cell's seed: plant noise, turbulence, excitation (default 0)",
    )
    fl.add_argument(
        "--through",
        choices=["inprocess", "mavlink"],
        default="inprocess",
        help="in process (default) or through the full MAVLink SITL in lockstep",
    )
    fl.add_argument(
        "--model",
        type=_model_arg,
        default=None,
        metavar="PATH|truth",
        help="learned model bundle (default: the shipped one); truth: the scenario airframe's own equations "
        "fitted into a bundle (built once, a few minutes, and cached: docs/campaigns.md)",
    )
    fl.add_argument(
        "--model-cache",
        type=Path,
        default=None,
        metavar="DIR",
        help="with --model truth: where the truth models are kept (default: the system's temporary folder)",
    )
    fl.add_argument("--json", type=Path, default=None, metavar="PATH", help="write every flight's metrics here")
    fl.set_defaults(func=_fly)
    pa = ssub.add_parser("parity", help="fly cells in process and through MAVLink and compare their J")
    pa.add_argument("what", **what)
    pa.add_argument(
        "--controller",
        action="append",
        metavar="NAME",
        help="a controller or row (repeatable; default lqr_fixed_span and lqr_span_input)",
    )
    pa.add_argument("--seed", type=non_negative_int, default=0, help="the cells' seed (default 0)")
    pa.add_argument("--json", type=Path, default=None, metavar="PATH", help="write the cells here")
    pa.set_defaults(func=_parity)
    ex = ssub.add_parser(
        "explain-csdre",
        help="why csdre_paper fails: its players' requests against what the "
        "span delivers, gains and time constants at x_n(0)",
    )
    ex.add_argument("--model", type=Path, default=None, help="learned model bundle (default: the shipped one)")
    ex.add_argument("--json", type=Path, default=None, metavar="PATH", help="write the numbers here as JSON")
    ex.set_defaults(func=_explain)
