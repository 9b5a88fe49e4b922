"""``morph-gcs bench BENCHMARK``: benchmarks written as JSON and Markdown, each a subcommand with its own options.

``bench all`` runs the set ``make bench`` runs (every benchmark but ``adapt``, minutes of real-time flight),
each with the options given to it (the union of theirs).
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

from morph_core.cliargs import check_output_files, non_negative_int, positive_float, positive_int, unit_interval
from morph_core.perturb import CASES

from ..progress import Ticker
from .unknown_defaults import FAMILY as UNKNOWN_FAMILY
from .unknown_defaults import ITERATIONS as UNKNOWN_ITERATIONS
from .unknown_defaults import MINUTES_PER_SPAN as UNKNOWN_MINUTES
from .unknown_defaults import POLISH as UNKNOWN_POLISH

FLIGHT_CONTROLLERS = ("lqr_fixed_span", "lqr_span_input", "csdre_manifold", "lqr_learned")


def _say(line: str) -> None:
    """Progress on stderr: stdout is the Markdown report."""
    print(f"bench: {line}", file=sys.stderr, flush=True)


def _stage(name: str, about: str, fn, *args, **kw):
    _say(f"{name}: {about}")
    t0 = time.monotonic()
    with Ticker(f"bench: {name}"):
        result = fn(*args, **kw)
    _say(f"{name}: done in {time.monotonic() - t0:.0f} s")
    return result


def _controller_spec(text: str) -> str:
    from autopilot.controllers import controller_spec  # the registry, loaded only when a spec is given

    return controller_spec(text)


def _variant(text: str) -> str:
    items = _family(text)
    if len(items) != 1:
        raise argparse.ArgumentTypeError(f"{text!r}: one variant, not a list")
    return items[0]


def _family(text: str) -> list[str]:
    items = [s.strip() for s in text.split(",") if s.strip()]
    if not items:
        raise argparse.ArgumentTypeError(f"{text!r} names no variant")
    for s in items:
        if s.startswith("seed:"):
            if not s[5:].isdigit():
                raise argparse.ArgumentTypeError(f"{s!r}: seed:N needs an integer N of 0 or more")
        elif s not in CASES:
            raise argparse.ArgumentTypeError(f"unknown variant {s!r}; give seed:N or one of {', '.join(CASES)}")
    return items


# --- each option once: (flags, keywords); a benchmark lists the ones it takes ---------------------------
OPTIONS = {
    "steps": (("--steps",), dict(type=positive_int, default=20000, help="plant steps per measurement")),
    "seconds": (("--seconds",), dict(type=positive_float, default=60.0, help="simulated seconds of flight")),
    "iterations": (
        ("--iterations",),
        dict(type=positive_int, default=None, help="DAIML meta-iterations (default: the training default)"),
    ),
    "datagrams": (
        ("--datagrams",),
        dict(type=positive_int, default=100_000, help="hostile datagrams per link (default 100000)"),
    ),
    "batches": (
        ("--batches",),
        dict(
            type=positive_int,
            default=300,
            help="flight batches per setup (default 300; and a third as many model/current queries)",
        ),
    ),
    "through": (
        ("--through",),
        dict(
            choices=["mavlink", "inprocess"],
            default=None,
            help="fly the scenario in the full SITL over MAVLink or the controllers in "
            "process (default: paper mavlink, unknown inprocess; unknown's campaigns "
            "are always through MAVLink)",
        ),
    ),
    "noise": (
        ("--noise",),
        dict(
            choices=["none", "paper"],
            default="none",
            help="plant actuator noise (paper = sitl_plant/data/noise_paper.toml; bench all "
            "with none flies the paper benchmark with both)",
        ),
    ),
    "span_jam": (
        ("--span-jam",),
        dict(
            type=unit_interval,
            default=None,
            metavar="XI",
            help="paper: the plant's span jammed at XI (0..1) whatever is commanded, no "
            "word to the autopilot (its actuator monitor has to find it)",
        ),
    ),
    "plots": (
        ("--plots",),
        dict(
            type=Path,
            default=None,
            metavar="DIR",
            help="write the plots here (paper: controls.png and states.png with the trim as target lines)",
        ),
    ),
    "controller": (
        ("--controller",),
        dict(
            action="append",
            default=[],
            type=_controller_spec,
            metavar="SPEC",
            help="one more row of the paper table, a controller spec (a built-in, an entry "
            "point, module:Class or FILE.py:Class; repeatable)",
        ),
    ),
    "family": (
        ("--family",),
        dict(
            type=_family,
            default=list(UNKNOWN_FAMILY),
            metavar="LIST",
            help="comma-separated variants, named cases (" + ", ".join(CASES) + ") or seed:N "
            f"(default {','.join(UNKNOWN_FAMILY)})",
        ),
    ),
    "minutes_per_span": (
        ("--minutes-per-span",),
        dict(
            type=positive_float,
            default=UNKNOWN_MINUTES,
            metavar="MIN",
            help=f"campaign minutes per span and variant (default {UNKNOWN_MINUTES:g})",
        ),
    ),
    "train_iterations": (
        ("--train-iterations",),
        dict(
            type=positive_int,
            default=UNKNOWN_ITERATIONS,
            metavar="N",
            help=f"DAIML meta-iterations per variant (default {UNKNOWN_ITERATIONS})",
        ),
    ),
    "polish": (
        ("--polish",),
        dict(
            type=non_negative_int,
            default=UNKNOWN_POLISH,
            metavar="N",
            help=f"L-BFGS polish steps per variant (default {UNKNOWN_POLISH})",
        ),
    ),
    "variant": (
        ("--variant",),
        dict(
            type=_variant,
            default="more-drag",
            metavar="NAME",
            help="the plant's variant, a named case or seed:N (default more-drag)",
        ),
    ),
    "speedup": (
        ("--speedup",),
        dict(
            type=positive_float,
            default=4.0,
            metavar="S",
            help="the plant's real-time factor during the adapted flight (default 4)",
        ),
    ),
    "flight_controller": (
        ("--flight-controller",),
        dict(
            choices=FLIGHT_CONTROLLERS,
            default="csdre_manifold",
            help="who flies the adapted flight (default csdre_manifold: "
            "the span moves; lqr_fixed_span holds it at 0.2)",
        ),
    ),
}


@dataclass(frozen=True)
class Benchmark:
    """One subcommand: its module (``run`` and ``markdown``), what it is, its options, and how it runs."""

    module: str
    help: str
    options: tuple[str, ...]
    run: Callable[[ModuleType, argparse.Namespace], object]  # (module, args) -> result


def _run_paper(m, a, noise=None):
    noise = a.noise if noise is None else noise
    rows = (*m.ROWS, *a.controller)
    return _stage(
        "paper",
        f"every controller through the scenario ({a.through or 'mavlink'}, noise {noise})",
        m.run,
        a.through or "mavlink",
        noise,
        controllers=rows,
        plots=a.plots if noise == a.noise else None,
        log=_say,
        span_jam=getattr(a, "span_jam", None),
    )


BENCHMARKS = {
    "plant": Benchmark(
        "plant",
        "the plant's physics step in process, then over UDP",
        ("steps",),
        lambda m, a: _stage("plant", f"{a.steps} steps in process, then over UDP", m.run, a.steps),
    ),
    "autopilot": Benchmark(
        "autopilot",
        "the whole loop: a lockstep flight through MAVLink",
        ("seconds",),
        lambda m, a: _stage("autopilot", f"{a.seconds:g} s of lockstep flight", m.run, a.seconds),
    ),
    "learning": Benchmark(
        "learning",
        "a data campaign, then DAIML training",
        ("iterations",),
        lambda m, a: _stage(
            "learning",
            f"a data campaign, then {a.iterations or 'the default'} DAIML iterations (minutes)",
            m.run,
            a.iterations,
        ),
    ),
    "reliability": Benchmark(
        "reliability",
        "hostile input, floods, a lossy sim link, lockstep under load",
        ("datagrams",),
        lambda m, a: _stage(
            "reliability",
            f"hostile datagrams ({a.datagrams} per link), floods, a lossy sim link, lockstep under load (minutes)",
            m.run,
            a.datagrams,
        ),
    ),
    "bus": Benchmark(
        "bus",
        "the learning loop's transport: direct peers, a plain and the secured router",
        ("batches",),
        lambda m, a: _stage(
            "bus",
            f"{a.batches} flight batches and model/current queries through "
            "direct peers, a plain router and the secured router",
            m.run,
            a.batches,
        ),
    ),
    "signing": Benchmark(
        "signing",
        "MAVLink signing's cost per frame",
        (),
        lambda m, a: _stage("signing", "signing a frame out and checking one in", m.run),
    ),
    "paper": Benchmark(
        "paper",
        "the controllers' comparison on the paper's scenario",
        ("through", "noise", "span_jam", "plots", "controller"),
        _run_paper,
    ),
    "unknown": Benchmark(
        "unknown",
        "aircraft that differ from the autopilot's file, each learned from its flights",
        ("family", "minutes_per_span", "train_iterations", "polish", "through", "plots"),
        lambda m, a: _stage(
            "unknown",
            f"{len(a.family)} unknown aircraft: a campaign, training and every controller on each (minutes)",
            m.run,
            a.family,
            through=a.through or "inprocess",
            minutes_per_span=a.minutes_per_span,
            iterations=a.train_iterations,
            polish=a.polish,
            plots=a.plots,
            log=_say,
        ),
    ),
    "mpc": Benchmark(
        "mpc",
        "the MPC's step time in lockstep and at real time, beside the others, and its campaign cost",
        ("seconds",),
        lambda m, a: _stage(
            "mpc",
            f"{a.seconds:g} s flights in process, through MAVLink and at real time (minutes)",
            m.run,
            a.seconds,
            log=_say,
        ),
    ),
    "adapt": Benchmark(
        "adapt",
        "the shipped model adapting in flight on an unknown aircraft (not part of all)",
        ("variant", "speedup", "flight_controller"),
        lambda m, a: _stage(
            "adapt",
            f"the shipped model adapting in flight on {a.variant} "
            f"({a.speedup:g}x real time), then the same plant learned offline",
            m.run,
            a.variant,
            speedup=a.speedup,
            log=_say,
            flight_controller=a.flight_controller,
        ),
    ),
}
ALL = ("plant", "autopilot", "learning", "reliability", "bus", "signing", "paper", "unknown", "mpc")  # make bench
TOP_LEVEL = ("paper", "unknown", "adapt")  # alone, these write their own documented shape at the top level


def _module(name: str) -> ModuleType:
    return importlib.import_module(f"{__package__}.{BENCHMARKS[name].module}")


def _bench(args) -> int:
    check_output_files(("--json", args.json), ("--markdown", args.markdown))  # before minutes of work
    names = ALL if args.which == "all" else (args.which,)
    if "unknown" in names:
        args.family = _module("unknown").check_family(args.family)  # every variant builds, before minutes of work
    results: dict[str, object] = {}
    parts: list[tuple[str, ModuleType]] = []
    for name in names:
        module = _module(name)
        results[name] = BENCHMARKS[name].run(module, args)
        parts.append((name, module))
        if name == "paper" and args.which == "all" and args.noise == "none":  # make bench: both noise settings
            results["paper_noise"] = _run_paper(module, args, noise="paper")
            parts.append(("paper_noise", module))
    report: object = results
    if args.which in TOP_LEVEL:
        report = results[args.which]
        md = _module(args.which).markdown(report)
    else:
        md = "\n".join(module.markdown(results[key]) for key, module in parts)
    for path, text in ((args.json, json.dumps(report, indent=2)), (args.markdown, md)):
        if path:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
    print(md)
    return 0


def add_commands(sub) -> None:
    b = sub.add_parser(
        "bench",
        help="benchmarks, written as JSON and Markdown (progress on stderr)",
        description="Benchmarks, each a subcommand with its own options (morph-gcs bench NAME --help).",
    )
    out = argparse.ArgumentParser(add_help=False)
    out.add_argument("--json", type=Path, default=None, metavar="PATH", help="write the results as JSON here")
    out.add_argument("--markdown", type=Path, default=None, metavar="PATH", help="write the Markdown tables here")
    which = b.add_subparsers(
        dest="which", required=True, metavar="BENCHMARK", help="which benchmark (all: " + ", ".join(ALL) + ")"
    )
    for name, bench in BENCHMARKS.items():
        _add(which, name, bench.help, bench.options, out)
    union = tuple(dict.fromkeys(o for name in ALL for o in BENCHMARKS[name].options))
    _add(
        which,
        "all",
        "every benchmark but adapt, as make bench runs them",
        union,
        out,
        owners={o: [n for n in ALL if o in BENCHMARKS[n].options] for o in union},
    )


def _add(which, name: str, about: str, options: tuple[str, ...], parent, owners: dict | None = None) -> None:
    p = which.add_parser(name, parents=[parent], help=about, description=about[:1].upper() + about[1:] + ".")
    for option in options:
        flags, kw = OPTIONS[option]
        if owners is not None:  # in bench all, say whose option it is
            kw = {**kw, "help": f"{', '.join(owners[option])}: {kw['help']}"}
        p.add_argument(*flags, **kw)
    p.set_defaults(func=_bench)
