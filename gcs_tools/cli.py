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

from morph_core.errors import MorphError

from .bench import commands as bench_commands
from .client import commands as client_commands
from .client import signing as signing_commands
from .learning import commands as learning_commands
from .sitl import commands as sitl_commands

DEFAULT_CONNECT = "udpin:127.0.0.1:14540"
DEFAULT_TIMEOUT_S = 10.0


def _connection_parents() -> tuple[argparse.ArgumentParser, argparse.ArgumentParser]:
    """(timeout, vehicle): flags accepted before or after the subcommand.

    Given after it, the subparser's value wins; its default is SUPPRESS so that
    a value given before the subcommand is not overwritten by a default.
    """
    timeout = argparse.ArgumentParser(add_help=False)
    timeout.add_argument("--timeout", type=float, default=argparse.SUPPRESS,
                         help=f"seconds to wait for the vehicle or a zenoh peer (default {DEFAULT_TIMEOUT_S:g})")
    vehicle = argparse.ArgumentParser(add_help=False, parents=[timeout])
    vehicle.add_argument("--connect", default=argparse.SUPPRESS,
                         help=f"how to reach the vehicle (default {DEFAULT_CONNECT}, where the autopilot "
                              "sends by default)")
    vehicle.add_argument("--signing-key", default=argparse.SUPPRESS, metavar="FILE",
                         help="sign every frame with this MAVLink 2 key (64 hex digits) and take only frames "
                              "signed with it")
    return timeout, vehicle


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="morph-gcs", description=__doc__.split("\n\n")[0].replace("``", ""))
    ap.add_argument("--connect", default=DEFAULT_CONNECT,
                    help=f"how to reach the vehicle (default {DEFAULT_CONNECT}, where the autopilot sends by default)")
    ap.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S,
                    help=f"seconds to wait for the vehicle (default {DEFAULT_TIMEOUT_S:g})")
    ap.add_argument("--signing-key", default=None, metavar="FILE",
                    help="sign every frame with this MAVLink 2 key (64 hex digits) and take only frames signed "
                         "with it (see morph-gcs signing)")
    sub = ap.add_subparsers(dest="command", required=True)
    timeout, vehicle = _connection_parents()
    sitl_commands.add_commands(sub)
    client_commands.add_commands(sub, vehicle)
    signing_commands.add_commands(sub, vehicle)
    learning_commands.add_commands(sub, timeout)
    bench_commands.add_commands(sub)
    return ap


def _terminate(*_):
    raise SystemExit(143)   # unwind, so every launched child is stopped on the way out


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if not getattr(args, "own_signals", False):
        signal.signal(signal.SIGTERM, _terminate)
    try:
        return args.func(args)
    except MorphError as exc:
        print(f"morph-gcs: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
