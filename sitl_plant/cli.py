"""``sitl-plant``: trim, linearize, and run the truth plant behind its sim link; check its Dryden gusts."""

from __future__ import annotations

import argparse
import json
import logging
import signal
import socket
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from morph_core.airframe import load_airframe
from morph_core.cliargs import (
    OneLineParser,
    add_traceback_flag,
    add_version,
    check_output_files,
    finite_float,
    mavlink_url,
    non_negative_int,
    positive_float,
    positive_int,
    run_guarded,
    unit_interval,
)
from morph_core.errors import MorphError
from morph_core.spinwait import DEFAULT_BUDGET_US
from morph_core.trim import linearize, trim_level

from . import DEFAULT_AIRFRAME, data_path
from .plant import Plant, PlantDiverged
from .recorder import TruthRecorder
from .server import SimLinkServer
from .settings import InitialState, load_settings
from .wind import SEVERITIES, dryden_parameters, load_wind, shipped_winds

log = logging.getLogger("sitl_plant")

EXIT_USAGE, EXIT_DIVERGED = 2, 3


def _target_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--airspeed", type=positive_float, required=True, metavar="M_S", help="airspeed, m/s")
    p.add_argument("--altitude", type=finite_float, required=True, metavar="M", help="altitude, m")
    p.add_argument("--xi", type=unit_interval, required=True, help="the span ratio xi in [0, 1]")
    p.add_argument("--json", action="store_true", help="print JSON")


def _parser() -> argparse.ArgumentParser:
    ap = OneLineParser(prog="sitl-plant", description=__doc__.replace("``", ""))
    add_version(ap)
    add_traceback_flag(ap)
    ap.add_argument(
        "--airframe", type=Path, default=None, help=f"airframe TOML (default: the shipped {DEFAULT_AIRFRAME})"
    )
    ap.add_argument("-v", "--verbose", action="store_true", help="log debug detail")
    sub = ap.add_subparsers(
        dest="command",
        required=True,
        metavar="COMMAND",
        help="trim, linearize, run or wind-check (sitl-plant COMMAND --help for its flags)",
    )

    t = sub.add_parser("trim", help="level-flight trim for a target")
    _target_args(t)
    lz = sub.add_parser("linearize", help="Jacobians A, B, B_xi at the level-flight trim")
    _target_args(lz)

    r = sub.add_parser("run", help="run the plant behind its MAVLink sim link")
    r.add_argument(
        "--sim",
        default="udpin:127.0.0.1:14560",
        type=mavlink_url(("udpin",)),
        metavar="URL",
        help="sim-link endpoint (default udpin:127.0.0.1:14560; port 0 = any free port)",
    )
    r.add_argument(
        "--peer",
        default=None,
        metavar="HOST:PORT",
        help="serve only the autopilot at this address (default: the first that commands the plant)",
    )
    r.add_argument(
        "--speedup",
        type=positive_float,
        default=None,
        metavar="S",
        help="real time at this factor (default: lockstep, one step per command)",
    )
    r.add_argument(
        "--airframe",
        type=Path,
        default=argparse.SUPPRESS,
        help="airframe TOML, also accepted after run (the one before it otherwise)",
    )
    r.add_argument("--seed", type=non_negative_int, default=0, help="noise seed (default 0)")
    r.add_argument("--config", type=Path, default=None, help="plant settings TOML overriding the defaults")
    r.add_argument(
        "--xi-fixed", type=unit_interval, default=None, metavar="XI", help="hold the span at XI, ignoring span commands"
    )
    r.add_argument(
        "--span-rate",
        type=positive_float,
        default=None,
        metavar="PER_S",
        help="span rate limit, 1/s (default from settings: 0.25)",
    )
    r.add_argument("--step", type=positive_float, default=None, metavar="S", help="physics step, s (default 0.01)")
    r.add_argument(
        "--spin-us",
        type=non_negative_int,
        default=DEFAULT_BUDGET_US,
        metavar="US",
        help=f"lockstep: poll for the next command this long before sleeping (default {DEFAULT_BUDGET_US}; 0: sleep "
        "at once, for many SITLs on few cores)",
    )
    r.add_argument(
        "--wind",
        default=None,
        metavar="NAME|FILE.toml",
        help=f"fly through this wind: a shipped name ({', '.join(shipped_winds())}) or a wind TOML "
        "file (default: still air, the paper's model)",
    )
    for flag, unit, field in (
        ("--airspeed", "m/s", "airspeed_m_s"),
        ("--alpha", "rad", "alpha_rad"),
        ("--theta", "rad", "theta_rad"),
        ("--q", "rad/s", "q_rad_s"),
        ("--altitude", "m", "alt_m"),
        ("--xi0", "-", "span"),
    ):
        r.add_argument(
            flag,
            dest=f"init_{field}",
            type=finite_float,
            default=None,
            help=f"initial {field} ({unit}); default: the paper's x_n(0)",
        )
    r.add_argument(
        "--log",
        type=Path,
        default=None,
        metavar="PATH",
        help="truth log, .csv (written 100 rows at a time: a crash loses at most the last 99) or .npz (at exit)",
    )
    r.add_argument(
        "--max-steps", type=positive_int, default=None, metavar="N", help="exit after this many physics steps"
    )
    r.add_argument(
        "--stats-json",
        type=Path,
        default=None,
        help="write link statistics (and the wind's Dryden sigma and L as flown) here at exit",
    )

    w = sub.add_parser(
        "wind-check",
        help="measure the Dryden gusts' variance and correlation time over a long run against the model's sigma and L",
    )
    w.add_argument("--altitude", type=finite_float, default=5000.0, metavar="M", help="altitude, m (default 5000)")
    w.add_argument(
        "--airspeed", type=positive_float, default=40.0, metavar="M_S", help="air-relative speed, m/s (default 40)"
    )
    w.add_argument("--severity", choices=tuple(SEVERITIES), default="moderate", help="turbulence (default moderate)")
    w.add_argument("--step", type=positive_float, default=0.01, metavar="S", help="physics step, s (default 0.01)")
    w.add_argument(
        "--runs", type=positive_int, default=256, metavar="N", help="independent stationary runs per seed (default 256)"
    )
    w.add_argument("--steps", type=positive_int, default=32768, metavar="N", help="steps per run (default 32768)")
    w.add_argument("--seeds", type=positive_int, default=1, metavar="N", help="repeat with seeds 1..N (default 1)")
    w.add_argument("--json", type=Path, default=None, metavar="FILE", help="also write the results here")
    return ap


def _wind_check(args) -> int:
    from . import windcheck

    check_output_files(("--json", args.json))
    if not 0.0 <= args.altitude < 11000.0:
        raise MorphError(f"--altitude must be in [0, 11000) m, got {args.altitude:g}")
    p = dryden_parameters(args.altitude, args.severity)
    lags = max(windcheck.lag_steps(p, args.airspeed, args.step))
    if lags >= args.steps:
        raise MorphError(f"--steps {args.steps} is too short for lags up to 2.5 L/V ({lags} steps)")
    print(
        f"Dryden {args.severity} at {args.altitude:g} m, V = {args.airspeed:g} m/s, step {args.step:g} s: "
        f"sigma_u {p.sigma_u_m_s:.4f} m/s, sigma_w {p.sigma_w_m_s:.4f} m/s, L_u {p.L_u_m:.1f} m, L_w {p.L_w_m:.1f} m"
    )
    rows = []
    for seed in range(1, args.seeds + 1):
        c = windcheck.check(p, args.airspeed, seed=seed, dt_s=args.step, runs=args.runs, steps=args.steps)
        rows.append({k: v for k, v in c.items() if not k.startswith("rho_")})
        if seed == 1:
            print(
                f"{args.runs} runs x {args.steps} steps = {c['duration_s'] / 3600:.1f} h per seed; "
                f"T_u = L_u/V = {c['T_u_s']:.2f} s, T_w = L_w/V = {c['T_w_s']:.2f} s; standard errors of the "
                f"variances {100 * c['var_u_standard_error']:.2f} % (u), {100 * c['var_w_standard_error']:.2f} % (w)"
            )
            print(
                f"{'seed':>4} {'var_u/sigma_u^2':>16} {'var_w/sigma_w^2':>16} {'T_u fit/model':>14} "
                f"{'T_w fit/model':>14}"
            )
        print(
            f"{seed:4d} {c['var_u_ratio']:16.4f} {c['var_w_ratio']:16.4f} {c['T_u_ratio']:14.4f} "
            f"{c['T_w_ratio']:14.4f}",
            flush=True,
        )
    keys = ("var_u_ratio", "var_w_ratio", "T_u_ratio", "T_w_ratio")
    spread = {
        k: {"mean": float(np.mean([r[k] for r in rows])), "std": float(np.std([r[k] for r in rows]))} for k in keys
    }
    if len(rows) > 1:
        print(f"{'mean':>4} " + " ".join(f"{spread[k]['mean']:{w}.4f}" for k, w in zip(keys, (16, 16, 14, 14))))
        print(f"{'std':>4} " + " ".join(f"{spread[k]['std']:{w}.4f}" for k, w in zip(keys, (16, 16, 14, 14))))
    if args.json:
        args.json.write_text(
            json.dumps(
                {
                    "severity": args.severity,
                    "alt_m": args.altitude,
                    "airspeed_m_s": args.airspeed,
                    "step_s": args.step,
                    "model": p.as_dict(),
                    "seeds": rows,
                    "over_seeds": spread,
                },
                indent=2,
            )
        )
    return 0


def _print_result(doc: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(doc))
        return
    trim = doc.get("trim", doc)
    for key, value in trim.items():
        print(f"{key:>13}: {value:.6g}")
    for name in ("A", "B", "B_xi"):
        if name in doc:
            cols = doc["inputs"] if name == "B" else (["xi"] if name == "B_xi" else doc["state"])
            print(f"\n{name} (rows {', '.join(doc['state'])}; columns {', '.join(cols)})")
            for row in doc[name]:
                print("  " + " ".join(f"{v:12.4e}" for v in row))


def _settings_from_args(args):
    s = load_settings(args.config)
    init = {f: getattr(args, f"init_{f}") for f in vars(s.initial)}
    initial = InitialState(**{k: (v if v is not None else getattr(s.initial, k)) for k, v in init.items()})
    changes = {"initial": initial, "seed": args.seed, "xi_fixed": args.xi_fixed}
    if args.step is not None:
        changes["step_s"] = args.step
    if args.span_rate is not None:
        changes["actuators"] = replace(s.actuators, span_rate_limit_per_s=args.span_rate)
    return s.with_changes(**changes)


def _peer(text: str | None) -> tuple[str, int] | None:
    if text is None:
        return None
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) <= 65535:
        raise MorphError(f"--peer must look like HOST:PORT, got {text!r}")
    try:
        return socket.gethostbyname(host), int(port)  # datagrams come from an address, not a name
    except OSError as exc:
        raise MorphError(f"--peer {text}: {exc}") from None


def _run(args, airframe) -> int:
    check_output_files(("--log", args.log), ("--stats-json", args.stats_json))  # found now, not at the end
    settings = _settings_from_args(args)
    plant = Plant(airframe, settings, wind=load_wind(args.wind) if args.wind is not None else None)
    recorder = TruthRecorder(args.log, wind=plant.wind is not None) if args.log else None
    server = SimLinkServer(
        plant, args.sim, speedup=args.speedup, recorder=recorder, peer=_peer(args.peer), spin_s=args.spin_us * 1e-6
    )
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: server.stop())
    wind = f", wind {plant.wind.name}" if plant.wind is not None else ""
    print(
        f"sitl-plant: listening on {server.endpoint} ({server.mode}, step {settings.step_s * 1e3:g} ms, "
        f"seed {settings.seed}{wind})",
        flush=True,
    )
    wall0 = time.monotonic()
    code = 0
    try:
        server.serve(max_steps=args.max_steps)
    except PlantDiverged as exc:
        print(f"sitl-plant: {exc}", file=sys.stderr)
        code = EXIT_DIVERGED
    finally:
        server.close()
    wall = time.monotonic() - wall0
    summary = {
        "steps": plant.steps,
        "sim_time_s": plant.time_us / 1e6,
        "wall_time_s": wall,
        "faults": plant.faults.as_dict(),
        "link": server.stats.as_dict(),
        "spin": server.spin.stats(),
        "wind": plant.wind_stats(),
    }
    if args.stats_json:
        args.stats_json.parent.mkdir(parents=True, exist_ok=True)
        args.stats_json.write_text(json.dumps(summary, indent=2))
    print(
        f"sitl-plant: stopped after {plant.steps} steps ({plant.time_us / 1e6:.2f} s simulated, "
        f"{wall:.2f} s wall); faults {plant.faults.as_dict()}",
        file=sys.stderr,
        flush=True,
    )
    return code


def _command(args) -> int:
    try:
        airframe = load_airframe(args.airframe or data_path(DEFAULT_AIRFRAME))
        if args.command == "trim":
            _print_result(trim_level(airframe, args.airspeed, args.altitude, args.xi).as_dict(), args.json)
        elif args.command == "wind-check":
            return _wind_check(args)
        elif args.command == "linearize":
            _print_result(linearize(airframe, args.airspeed, args.altitude, args.xi).as_dict(), args.json)
        else:
            return _run(args, airframe)
    except ValueError as exc:  # e.g. a truth-log path with the wrong suffix
        raise MorphError(str(exc)) from None
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO, format="%(name)s: %(levelname)s: %(message)s"
    )
    return run_guarded("sitl-plant", _command, args, show_traceback=args.traceback)


if __name__ == "__main__":
    sys.exit(main())
