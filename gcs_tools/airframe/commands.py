"""``morph-gcs airframe perturb``: a seeded or named variant of the airframe, as a TOML file."""

from __future__ import annotations

import json
from pathlib import Path

from autopilot import DEFAULT_AIRFRAME, data_path
from morph_core.airframe import load_airframe
from morph_core.atomic import write_atomic
from morph_core.cliargs import check_output_files, non_negative_float, non_negative_int, positive_float
from morph_core.errors import MorphError, TrimError
from morph_core.perturb import CASES, DEFAULT_MASS_SCALE, DEFAULT_SCALE, airframe_toml, perturb
from morph_core.trim import trim_level

CHECK_TARGET = (40.0, 5000.0, 0.2)  # the paper scenario's target: V m/s, h m, xi


def trim_report(airframe, target=CHECK_TARGET) -> dict:
    """{"trim": {...}} or {"no_trim": reason} at the target."""
    try:
        return {"target": list(target), "trim": trim_level(airframe, *target).as_dict()}
    except TrimError as exc:
        return {"target": list(target), "no_trim": str(exc)}


def _perturb(args) -> int:
    check_output_files(("--out", args.out))
    base = load_airframe(args.base or data_path(DEFAULT_AIRFRAME))
    variant = perturb(base, seed=args.seed, case=args.case, scale=args.scale, mass_scale=args.mass_scale)
    text = airframe_toml(variant)
    load_check = Path(str(args.out) + ".check")
    try:  # what is written must load as it is: check before replacing
        write_atomic(load_check, text.encode("utf-8"))
        load_airframe(load_check)
    finally:
        load_check.unlink(missing_ok=True)
    write_atomic(args.out, text.encode("utf-8"))
    trim = trim_report(variant.airframe, (args.airspeed, args.altitude, args.xi))
    if args.json:
        print(json.dumps({"out": str(args.out), **variant.as_dict(), **trim}, indent=2))
    else:
        where = f"V {args.airspeed:g} m/s, h {args.altitude:g} m, xi {args.xi:g}"
        if "trim" in trim:
            t = trim["trim"]
            check = (
                f"trim at {where}: alpha {t['alpha_rad']:.4f} rad, elevator {t['elevator_rad']:.4f} rad, "
                f"throttle {t['throttle_pct']:.2f} %"
            )
        else:
            check = f"no trim: {trim['no_trim']}"
        print(f"wrote {args.out} ({variant.how}); {check}")
    return 0


def add_commands(sub) -> None:
    a = sub.add_parser("airframe", help="airframe variants: the aircraft as it may really be")
    asub = a.add_subparsers(
        dest="airframe_command",
        required=True,
        metavar="ACTION",
        help="perturb (morph-gcs airframe ACTION --help for its flags)",
    )
    p = asub.add_parser(
        "perturb",
        help="write a seeded (or named) variant of the airframe as a TOML file that sitl-plant --airframe takes",
    )
    p.add_argument(
        "--seed",
        type=non_negative_int,
        default=None,
        help="seed of the random factors (required unless --case is given)",
    )
    p.add_argument(
        "--case",
        choices=list(CASES),
        default=None,
        # argparse %-formats help: the cases' "30 % higher" must reach it as "%%"
        help="a named variant instead of a random one: "
        + "; ".join(f"{k}: {v[2]}".replace("%", "%%") for k, v in CASES.items()),
    )
    p.add_argument("--out", type=Path, required=True, metavar="FILE", help="the variant's airframe TOML")
    p.add_argument(
        "--scale",
        type=non_negative_float,
        default=DEFAULT_SCALE,
        help=f"each coefficient's const and xi terms within 1 +- this (default {DEFAULT_SCALE:g})",
    )
    p.add_argument(
        "--mass-scale",
        type=non_negative_float,
        default=DEFAULT_MASS_SCALE,
        help=f"mass within 1 +- this (default {DEFAULT_MASS_SCALE:g})",
    )
    p.add_argument(
        "--base",
        type=Path,
        default=None,
        metavar="FILE",
        help="the airframe to perturb (default: the autopilot's nominal file)",
    )
    p.add_argument("--airspeed", type=positive_float, default=CHECK_TARGET[0], help="trim check: airspeed, m/s")
    p.add_argument("--altitude", type=non_negative_float, default=CHECK_TARGET[1], help="trim check: altitude, m")
    p.add_argument("--xi", type=non_negative_float, default=CHECK_TARGET[2], help="trim check: the span ratio xi")
    p.add_argument("--json", action="store_true", help="print the factors and the trim check as JSON")
    p.set_defaults(func=_check_seed_or_case)


def _check_seed_or_case(args) -> int:
    if args.seed is None and args.case is None:
        raise MorphError("give --seed N (a random variant) or --case NAME (a named one)")
    return _perturb(args)
