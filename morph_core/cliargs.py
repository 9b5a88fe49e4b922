"""What every command line of the product shares: one-line errors, ``--version``, checked values.

A user who types a wrong value gets one line naming the flag and what it
takes, and exit code 2 (argparse's usage error code); a failure while the
command runs gets one line and a non-zero exit, never a traceback
(:func:`run_guarded`). The value checkers are argparse ``type=`` functions.
"""

from __future__ import annotations

import argparse
import math
import re
import sys
import traceback
from importlib import metadata

from .errors import MorphError
from .extras import DISTRIBUTION, missing_extra, needs_text

EXIT_USAGE = 2
EXIT_FAILED = 1


class OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line: ``prog: error: ... (see prog --help)``."""

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def version_text(prog: str) -> str:
    try:
        version = metadata.version(DISTRIBUTION)
    except metadata.PackageNotFoundError:  # run from a source tree that was never installed
        version = "unknown (not installed)"
    return f"{prog} {version}"


def add_version(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--version",
        action="version",
        version=version_text(parser.prog),
        help="print the program's version (from the installed package) and exit",
    )


def add_traceback_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--traceback",
        action="store_true",
        help="on an unexpected error print the Python traceback too (for bug reports)",
    )


def run_guarded(prog: str, fn, args, *, show_traceback: bool = False, what: str | None = None) -> int:
    """``fn(args)``, with every error turned into one line on stderr and a non-zero exit code.

    MorphError (the product's own, with a message a user can act on) exits 2,
    or its class's ``exit_code`` (a vehicle's refusal: 1); a file or socket
    error exits 2 with the OS's reason; an optional extra that is not installed
    (torch, matplotlib) exits 2 saying that ``what`` (default ``prog``) needs it
    and how to install it; anything else is a bug and exits 1 with one line (and
    the traceback with ``--traceback``).
    """
    try:
        return fn(args)
    except MorphError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return getattr(exc, "exit_code", EXIT_USAGE)
    except OSError as exc:
        print(f"{prog}: error: {describe_os_error(exc)}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130
    except Exception as exc:  # the last net: a bug, still one line; or an extra not installed
        extra = missing_extra(exc) if isinstance(exc, ImportError) else None
        if extra is not None:
            print(f"{prog}: error: {needs_text(what or prog, extra)}", file=sys.stderr)
            return EXIT_USAGE
        if show_traceback:
            traceback.print_exc()
        print(
            f"{prog}: error: unexpected {type(exc).__name__}: {exc} (rerun with --traceback for details)",
            file=sys.stderr,
        )
        return EXIT_FAILED


def describe_os_error(exc: OSError) -> str:
    what = exc.strerror or str(exc)
    name = exc.filename if exc.filename is not None else None
    return f"{name}: {what}" if name else what


# ---------------------------------------------------------------- value checkers


def _number(text: str) -> float:
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def _integer(text: str) -> int:
    try:
        return int(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None


def _checked(convert, accept, requirement: str, name: str):
    """An argparse type: ``convert`` the text, then refuse values ``accept`` says no to."""

    def check(text: str):
        value = convert(text)
        if not accept(value):
            raise argparse.ArgumentTypeError(f"{requirement}, got {text}")
        return value

    check.__name__ = name
    return check


finite_float = _checked(_number, lambda v: True, "", "finite_float")
positive_float = _checked(_number, lambda v: v > 0, "must be greater than 0", "positive_float")
non_negative_float = _checked(_number, lambda v: v >= 0, "must be 0 or more", "non_negative_float")
positive_int = _checked(_integer, lambda v: v > 0, "must be an integer of 1 or more", "positive_int")
non_negative_int = _checked(_integer, lambda v: v >= 0, "must be an integer of 0 or more", "non_negative_int")
unit_interval = _checked(_number, lambda v: 0.0 <= v <= 1.0, "must be within 0 .. 1", "unit_interval")
system_id = _checked(_integer, lambda v: 1 <= v <= 255, "a MAVLink system id is an integer 1..255", "system_id")


port_number = _checked(_integer, lambda v: 0 <= v <= 65535, "a port is 0..65535", "port_number")


def mavlink_url(schemes: tuple[str, ...]):
    """A checker for ``scheme:HOST:PORT`` with one of ``schemes``; only ``*in`` schemes take port 0."""

    def check(text: str) -> str:
        scheme, _, rest = text.partition(":")
        host, _, port = rest.rpartition(":")
        forms = ", ".join(f"{s}:HOST:PORT" for s in schemes)
        if scheme not in schemes or not host or not port.isdigit():
            raise argparse.ArgumentTypeError(f"{text!r} is not one of {forms}")
        number = int(port)
        low = 0 if scheme.endswith("in") else 1
        if not low <= number <= 65535:
            raise argparse.ArgumentTypeError(f"{text!r}: the port must be {low}..65535")
        return text

    check.__name__ = "URL"
    return check


_ZENOH_HOST_PORT = re.compile(r"^(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.\-]+):(?P<port>\d+)$")
ZENOH_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")


def zenoh_endpoint(text: str) -> str:
    """``tcp/HOST:PORT`` (or udp, tls, quic, ws), checked before zenoh sees it."""
    proto, sep, address = text.partition("/")
    address = address.split("#", 1)[0].split("?", 1)[0]
    match = _ZENOH_HOST_PORT.match(address)
    if not sep or proto not in ZENOH_PROTOCOLS or not match:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a zenoh endpoint like tcp/127.0.0.1:7447 (protocol one of {', '.join(ZENOH_PROTOCOLS)})"
        )
    if int(match.group("port")) > 65535:
        raise argparse.ArgumentTypeError(f"{text!r}: the port must be 0..65535")
    return text


zenoh_endpoint.__name__ = "ENDPOINT"


def check_output_files(*flag_paths) -> None:
    """(flag, path) pairs of files a command writes when it ends: refuse a directory now, create parents."""
    for flag, path in flag_paths:
        if path is None:
            continue
        if path.is_dir():
            raise MorphError(f"{flag} {path} is a directory; give a file name")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise MorphError(f"{flag} {path}: cannot create {path.parent}: {exc.strerror or exc}") from None
