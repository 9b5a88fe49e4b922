"""``morph-gcs``: the command-line ground station and SITL tools.

The subcommands live with their section of the package: ground-station
commands in :mod:`gcs_tools.client.commands`, SITL launching in
:mod:`gcs_tools.sitl.commands`, the learning stage and loop in
:mod:`gcs_tools.learning.commands`, benchmarks in :mod:`gcs_tools.bench.commands`.
"""

from __future__ import annotations

import argparse
import signal
import sys

from morph_core.cliargs import (
    OneLineParser,
    add_traceback_flag,
    add_version,
    mavlink_url,
    positive_float,
    run_guarded,
    system_id,
)

from .airframe import commands as airframe_commands
from .bench import commands as bench_commands
from .campaign import commands as campaign_commands
from .client import commands as client_commands
from .client import signing as signing_commands
from .learning import commands as learning_commands
from .scenarios import commands as scenario_commands
from .sitl import commands as sitl_commands

DEFAULT_TIMEOUT_S = 10.0
CONNECT_SCHEMES = ("udpin", "udpout", "tcp")
CONNECT_HELP = (
    f"how to reach the vehicle: udpin:HOST:PORT (listen; port 0 = free), udpout:HOST:PORT (an "
    f"autopilot udpin link) or tcp:HOST:PORT (a tcpin link); default: the vehicle a running "
    f"morph-gcs sitl recorded in its run file, else {client_commands.DEFAULT_CONNECT}"
)
SYSID_HELP = (
    "the vehicle's MAVLink system id, 1..255 (default: the only vehicle of a running morph-gcs sitl, "
    "else the first heard; zenoh commands: else 1)"
)
SIGNING_KEY_HELP = (
    "sign every frame with this MAVLink 2 key file (64 hex digits) and take only frames signed "
    "with it (see morph-gcs signing)"
)
TIMEOUT_HELP = f"seconds to wait for the vehicle or a zenoh peer (default {DEFAULT_TIMEOUT_S:g})"


def _connection_parents() -> tuple[argparse.ArgumentParser, argparse.ArgumentParser]:
    """(zenoh, vehicle): flags accepted before or after the subcommand.

    Given after it, the subparser's value wins; its default is SUPPRESS so that
    a value given before the subcommand is not overwritten by a default.
    """
    zenoh = argparse.ArgumentParser(add_help=False)
    zenoh.add_argument("--timeout", type=positive_float, default=argparse.SUPPRESS, metavar="S", help=TIMEOUT_HELP)
    zenoh.add_argument("--sysid", type=system_id, default=argparse.SUPPRESS, help=SYSID_HELP)
    vehicle = argparse.ArgumentParser(add_help=False, parents=[zenoh])
    vehicle.add_argument(
        "--connect", default=argparse.SUPPRESS, type=mavlink_url(CONNECT_SCHEMES), metavar="URL", help=CONNECT_HELP
    )
    vehicle.add_argument("--signing-key", default=argparse.SUPPRESS, metavar="FILE", help=SIGNING_KEY_HELP)
    return zenoh, vehicle


def _parser() -> argparse.ArgumentParser:
    ap = OneLineParser(prog="morph-gcs", description=__doc__.split("\n\n")[0].replace("``", ""))
    add_version(ap)
    add_traceback_flag(ap)
    ap.add_argument("--connect", default=None, type=mavlink_url(CONNECT_SCHEMES), metavar="URL", help=CONNECT_HELP)
    ap.add_argument("--timeout", type=positive_float, default=DEFAULT_TIMEOUT_S, metavar="S", help=TIMEOUT_HELP)
    ap.add_argument("--sysid", type=system_id, default=None, help=SYSID_HELP)
    ap.add_argument("--signing-key", default=None, metavar="FILE", help=SIGNING_KEY_HELP)
    sub = ap.add_subparsers(
        dest="command", required=True, metavar="COMMAND", help="what to do (morph-gcs COMMAND --help for its own flags)"
    )
    zenoh, vehicle = _connection_parents()
    sitl_commands.add_commands(sub)
    client_commands.add_commands(sub, vehicle)
    signing_commands.add_commands(sub, vehicle)
    learning_commands.add_commands(sub, zenoh)
    airframe_commands.add_commands(sub)
    bench_commands.add_commands(sub)
    campaign_commands.add_commands(sub)
    scenario_commands.add_commands(sub)
    return ap


def _terminate(*_):
    raise SystemExit(143)  # unwind, so every launched child is stopped on the way out


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if not getattr(args, "own_signals", False):
        signal.signal(signal.SIGTERM, _terminate)
    return run_guarded("morph-gcs", args.func, args, show_traceback=args.traceback, what=f"morph-gcs {args.command}")


if __name__ == "__main__":
    sys.exit(main())
