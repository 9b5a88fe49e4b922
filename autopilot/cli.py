"""``morph-autopilot``: the vehicle process (sim link to the plant, GCS links to ground stations)."""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
from contextlib import ExitStack, closing
from dataclasses import dataclass
from pathlib import Path

import zenoh

from morph_core.airframe import load_airframe
from morph_core.atomic import BackgroundWriter
from morph_core.cliargs import (
    OneLineParser,
    add_traceback_flag,
    add_version,
    check_output_files,
    describe_os_error,
    mavlink_url,
    non_negative_int,
    run_guarded,
    system_id,
    zenoh_endpoint,
)
from morph_core.errors import MorphError
from morph_core.signing import key_id, read_key_file
from morph_core.spinwait import DEFAULT_BUDGET_US

from . import DEFAULT_AIRFRAME, data_path
from .controllers import resolve as resolve_controller
from .events import VehicleEvents
from .flightlog import FlightLog
from .flyable import ControllerCheck
from .gcs.links import VEHICLE_SYSTEM_ID, TelemetryLog, open_link
from .gcs.signing import SIGNING_FILE, Signing
from .learning.bundle import read_key
from .learning.bus import Keys, add_session_args, check_key_policy, listening_locators, open_session, session_endpoints
from .learning.defaults import default_bundle_path
from .loop import AutopilotLoop
from .mission import MissionStore
from .model_link import ModelLink, ModelValidator, load_initial_model, load_revision_floor
from .params import EXTERNAL_CTRL_TYPE, ParamStore
from .vehicle import Vehicle

DEFAULT_GCS = ("udpout:127.0.0.1:14550", "udpout:127.0.0.1:14540")
DEFAULT_ZENOH_LISTEN = "tcp/127.0.0.1:7447"
MODEL_FILE = "model.morph"  # in --state-dir: the last accepted model


def _parser() -> argparse.ArgumentParser:
    ap = OneLineParser(prog="morph-autopilot", description=__doc__.replace("``", ""))
    add_version(ap)
    ap.add_argument(
        "--sim",
        default="udpout:127.0.0.1:14560",
        type=mavlink_url(("udpout",)),
        metavar="URL",
        help="the plant's sim link, udpout:HOST:PORT (default udpout:127.0.0.1:14560)",
    )
    ap.add_argument(
        "--gcs",
        action="append",
        default=[],
        metavar="URL",
        type=mavlink_url(("udpout", "udpin", "tcpin")),
        help="extra GCS link (repeatable): udpout:HOST:PORT, udpin:HOST:PORT (port 0 = free), tcpin:HOST:PORT",
    )
    ap.add_argument(
        "--no-default-gcs", action="store_true", help=f"do not open the default GCS links {', '.join(DEFAULT_GCS)}"
    )
    ap.add_argument(
        "--secure-gcs",
        action="append",
        default=[],
        metavar="URL",
        type=mavlink_url(("udpout", "udpin", "tcpin")),
        help="a GCS link declared secure (loopback only, repeatable): SETUP_SIGNING and unsigned "
        "frames are accepted on it; open it only for setting up",
    )
    ap.add_argument(
        "--signing-key",
        dest="signing_key_file",
        type=Path,
        default=None,
        metavar="FILE",
        help="MAVLink 2 signing key (64 hex digits) to use and persist in --state-dir",
    )
    ap.add_argument(
        "--no-signing",
        action="store_true",
        help="this run neither signs nor checks MAVLink frames, even with a key in --state-dir",
    )
    ap.add_argument(
        "--sysid",
        type=system_id,
        default=VEHICLE_SYSTEM_ID,
        help=f"MAVLink system id of the vehicle, 1..255 (default {VEHICLE_SYSTEM_ID}); "
        "also its zenoh key prefix morph/<sysid>/",
    )
    ap.add_argument(
        "--state-dir",
        type=Path,
        default=Path("autopilot-state"),
        help="where parameters and the mission persist (default ./autopilot-state)",
    )
    ap.add_argument("--airframe", type=Path, default=None, help="the autopilot's own airframe TOML")
    ap.add_argument("--tlog", type=Path, default=None, help="write a MAVLink telemetry log (.tlog) of all GCS traffic")
    ap.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        type=_param_assignment,
        help="set (and persist) a parameter at start, e.g. CTRL_TYPE=0 (repeatable)",
    )
    ap.add_argument(
        "--controller",
        default=None,
        metavar="SPEC",
        help="the controller to fly: a built-in name (sets CTRL_TYPE), an installed morph_sitl.controllers "
        "entry point, module:Class or FILE.py:Class (flown with CTRL_TYPE -1); see "
        "docs/controllers-api.md",
    )
    ap.add_argument(
        "--flight-log",
        type=Path,
        default=None,
        help="log state, actual actuators and commands at every control step (.csv or .npz)",
    )
    ap.add_argument(
        "--model",
        type=Path,
        default=None,
        help="learned model bundle (default: the last accepted one in --state-dir, else the shipped one)",
    )
    ap.add_argument(
        "--model-key-file",
        type=Path,
        default=None,
        help="file with the shared HMAC key: every model (initial and updates), flight batch and "
        "verdict is signed with it; required when zenoh reaches beyond this machine",
    )
    add_session_args(ap, "--model-key-file")
    ap.add_argument(
        "--zenoh-listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        type=zenoh_endpoint,
        help=f"zenoh endpoint to listen on (repeatable; default {DEFAULT_ZENOH_LISTEN}; port 0 = free)",
    )
    ap.add_argument(
        "--zenoh-connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        type=zenoh_endpoint,
        help="zenoh router or peer to join, e.g. tcp/10.0.0.2:7447 (repeatable)",
    )
    ap.add_argument("--no-zenoh", action="store_true", help="no learning loop: no flight data out, no model updates in")
    ap.add_argument(
        "--spin-us",
        type=non_negative_int,
        default=DEFAULT_BUDGET_US,
        metavar="US",
        help=f"lockstep: poll for the plant's next step this long before sleeping (default {DEFAULT_BUDGET_US}; 0: "
        "sleep at once, for many SITLs on few cores)",
    )
    ap.add_argument("--stats-json", type=Path, default=None, help="write loop statistics here at exit")
    ap.add_argument("-v", "--verbose", action="store_true", help="log debug detail")
    add_traceback_flag(ap)
    return ap


def _param_assignment(text: str) -> tuple[str, float]:
    """``NAME=VALUE`` with a finite number; the name is checked against the table when the store opens."""
    name, sep, value = text.partition("=")
    try:
        number = float(value)
    except ValueError:
        number = None
    if not sep or not name.strip() or number is None or number != number or abs(number) == float("inf"):
        raise argparse.ArgumentTypeError(f"needs NAME=VALUE with a finite number, got {text!r}")
    return name.strip(), number


def open_signing(args, writer) -> Signing:
    """The vehicle's signing state from --state-dir, with the command line's key or choice applied."""
    signing = Signing.load(args.state_dir / SIGNING_FILE, writer)
    if args.signing_key_file is not None:
        signing.set_key(read_key_file(args.signing_key_file))
    signing.disabled_on_purpose = args.no_signing
    return signing


def signing_summary(signing: Signing) -> str:
    if signing.key is None:
        return "MAVLink signing off (no key: any frame is accepted)"
    if signing.disabled_on_purpose:
        return f"MAVLink signing OFF on purpose (--no-signing; key {key_id(signing.key)} kept)"
    return f"MAVLink signing on, key {key_id(signing.key)}: unsigned, wrongly signed and replayed frames refused"


def make_validator(airframe, key, params, vehicle=None, external=None) -> ModelValidator:
    """The judge of models: without ``vehicle`` of the start's (--model, the last accepted one, at the paper's
    trim), with it of every update (at the vehicle's own target, MDL_MARGIN and MDL_MIN_SAMPLES as they change)."""
    validator = ModelValidator(
        airframe,
        key,
        margin=params.get("MDL_MARGIN"),
        min_samples=int(params.get("MDL_MIN_SAMPLES")),
        controller_check=ControllerCheck(params, airframe, vehicle, external),
    )
    if vehicle is not None:
        params.on_change(lambda name, value: _model_param(validator, name, value))
    return validator


def open_model_link(
    args,
    stack: ExitStack,
    blob: bytes,
    model,
    key,
    validator,
    writer,
    floor: int,
    events: VehicleEvents,
    vehicle: Vehicle,
) -> ModelLink:
    """The learning loop's link; it and its zenoh session close with ``stack`` (an open session hangs the exit)."""
    listen, connect = session_endpoints(args, (DEFAULT_ZENOH_LISTEN,), ())
    check_key_policy(listen, connect, args.zenoh_config, key, args.allow_unsigned_models, "morph-autopilot")
    session = open_session(
        listen=listen, connect=connect, mode=None if args.zenoh_config else "peer", config_file=args.zenoh_config
    )
    stack.callback(session.close)
    link = ModelLink(
        session,
        Keys(args.sysid),
        blob,
        model,
        validator,
        persist_path=args.state_dir / MODEL_FILE,
        writer=writer,
        revision_floor=floor,
        notify=events.send,
        describe=lambda: {"sysid": args.sysid, "mode": vehicle.mode_name},
    )
    stack.callback(link.close)
    return link


def _model_param(validator: ModelValidator, name: str, value: float) -> None:
    if name == "MDL_MARGIN":
        validator.margin = value
    elif name == "MDL_MIN_SAMPLES":
        validator.min_samples = int(value)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO, format="%(name)s: %(levelname)s: %(message)s"
    )
    return run_guarded("morph-autopilot", _run, args, show_traceback=args.traceback)


def _run(args) -> int:
    with ExitStack() as stack:
        # Parameters, mission and model are persisted off the control thread: a fsync never delays a step.
        writer = BackgroundWriter(
            on_error=lambda path, exc: logging.getLogger("autopilot").error("could not persist %s: %s", path, exc)
        )
        stack.callback(writer.close)  # the last to close: it persists what the others leave
        try:
            started = _start(args, stack, writer)
        except (MorphError, OSError, ValueError, zenoh.ZError) as exc:
            print(
                f"morph-autopilot: error: {describe_os_error(exc) if isinstance(exc, OSError) else exc}",
                file=sys.stderr,
            )
            return 2
        loop, vehicle, model_link = started.loop, started.vehicle, started.model_link
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: loop.stop())
        _announce(args, started)
        try:
            loop.run()
        finally:
            stats = {
                **loop.stats(),
                "controller": vehicle.controller.stats() if vehicle.controller else None,
                "model": model_link.stats() if model_link else {"model": vehicle.model.digest},
            }
    if args.stats_json:
        args.stats_json.write_text(json.dumps(stats, indent=2))
    print(f"morph-autopilot: stopped; {loop.steps} control steps", file=sys.stderr)
    return 0


@dataclass(frozen=True)
class _Started:
    loop: AutopilotLoop
    vehicle: Vehicle
    model_link: ModelLink | None
    links: list
    signing: Signing
    key: bytes | None
    origin: str


def _start(args, stack: ExitStack, writer: BackgroundWriter) -> _Started:
    """Every part of the process, each built from the ones before it and closed by ``stack`` in reverse."""
    check_output_files(("--stats-json", args.stats_json), ("--flight-log", args.flight_log), ("--tlog", args.tlog))
    external = None
    if args.controller is not None:  # resolved before anything opens: a bad spec is one line
        reg = resolve_controller(args.controller)
        external = reg if reg.ctrl_type is None else None
    airframe = load_airframe(args.airframe or data_path(DEFAULT_AIRFRAME))
    args.state_dir.mkdir(parents=True, exist_ok=True)
    params = ParamStore(args.state_dir / "params.json", writer=writer)
    missions = MissionStore(args.state_dir / "mission.json", writer=writer)
    for name, value in args.param:
        params.set(name, value)
    if args.controller is not None:
        params.set("CTRL_TYPE", EXTERNAL_CTRL_TYPE if external is not None else reg.ctrl_type)
    tlog = None
    if args.tlog:
        args.tlog.parent.mkdir(parents=True, exist_ok=True)
        tlog = stack.enter_context(closing(TelemetryLog(args.tlog.open("ab"))))
    urls = ([] if args.no_default_gcs else list(DEFAULT_GCS)) + args.gcs
    if not urls and not args.secure_gcs:
        raise MorphError("no GCS link: give --gcs URL or drop --no-default-gcs")
    signing = open_signing(args, writer)
    links = []
    for i, url in enumerate(urls + args.secure_gcs):
        links.append(
            stack.enter_context(
                closing(open_link(url, tlog, args.sysid, signing=signing, link_id=i, secure=i >= len(urls)))
            )
        )
    key = read_key(args.model_key_file)
    # Nothing older than any model accepted here before is ever taken again, --model neither.
    floor = load_revision_floor(args.state_dir / MODEL_FILE)
    blob, model, origin = load_initial_model(
        args.model,
        args.state_dir / MODEL_FILE,
        default_bundle_path(),
        key,
        make_validator(airframe, key, params, external=external),
        floor,
    )
    events = VehicleEvents()
    vehicle = Vehicle(airframe, params, missions, model=model, events=events, external=external)
    if args.controller is not None and vehicle.controller is None:
        raise MorphError(f"--controller {args.controller}: {vehicle.slot.error}")
    flight_log = stack.enter_context(closing(FlightLog(args.flight_log))) if args.flight_log else None
    model_link = None
    if not args.no_zenoh:
        # Updates are judged at the vehicle's own target.
        validator = make_validator(airframe, key, params, vehicle, external)
        model_link = open_model_link(args, stack, blob, model, key, validator, writer, floor, events, vehicle)
    loop = AutopilotLoop(
        vehicle,
        links,
        args.sim,
        flight_log,
        model_link,
        system_id=args.sysid,
        signing=signing,
        spin_s=args.spin_us * 1e-6,
    )
    stack.callback(loop.close)
    return _Started(loop, vehicle, model_link, links, signing, key, origin)


def _announce(args, s: _Started) -> None:
    for link in s.links:
        bound = link.listening()
        print(
            f"morph-autopilot: {'secure ' if link.secure else ''}GCS link {link.url}"
            + (f" (listening on {bound})" if bound else ""),
            flush=True,
        )
    print(f"morph-autopilot: {signing_summary(s.signing)}", flush=True)
    print(
        f"morph-autopilot: model {s.vehicle.model.digest[:12]} ({s.origin})"
        + (
            ""
            if s.key is not None or s.model_link is None
            else "; model updates are not authenticated (no --model-key-file)"
        ),
        flush=True,
    )
    if s.model_link is not None:
        print(
            f"morph-autopilot: zenoh listening on {' '.join(listening_locators(s.model_link.session)) or 'nothing'}"
            + (f", connecting to {' '.join(args.zenoh_connect)}" if args.zenoh_connect else ""),
            flush=True,
        )
    c = s.vehicle.controller
    print(
        f"morph-autopilot: sim link {args.sim}; {len(s.vehicle.params)} parameters; "
        f"controller {c.name if c else 'none'}; ready",
        flush=True,
    )


if __name__ == "__main__":
    sys.exit(main())
