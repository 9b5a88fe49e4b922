"""``morph-gcs`` SITL commands: sitl (start everything, one vehicle or several), demo, openloop."""

from __future__ import annotations

import argparse
import signal
import sys
import time
from pathlib import Path

from autopilot.controllers import controller_spec
from autopilot.params import CONTROLLERS
from morph_core import extras
from morph_core.cliargs import (
    mavlink_url,
    non_negative_int,
    port_number,
    positive_float,
    positive_int,
    system_id,
    zenoh_endpoint,
)
from morph_core.errors import MorphError
from morph_core.spinwait import DEFAULT_BUDGET_US
from sitl_plant.wind import is_wind_file, load_wind, shipped_winds

from .ports import MAX_INSTANCE, SIM_PORT, ZENOH_LISTEN

LOCKSTEP_NOTE = (
    "lockstep: once armed, simulated time runs as fast as plant and autopilot allow (some 10-20x "
    "real time here), so QGroundControl and MAVProxy show the flight fast-forward; --speedup 1 "
    "flies in real time"
)


def _sitl(args) -> int:
    from morph_core import runfile

    from .ports import fleet_ports
    from .stack import Fleet, Security

    stop = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.append(1))
    if args.state_dir is not None and args.state_dir.exists() and not args.state_dir.is_dir():
        raise MorphError(f"--state-dir {args.state_dir} is a file: give a directory (made if missing)")
    vehicles = fleet_ports(
        count=args.count,
        instance=args.instance,
        sim_port=args.sim_port,
        gcs=tuple(args.gcs),
        default_gcs=not args.no_default_gcs,
        zenoh_listen=args.zenoh_listen,
        sysid=getattr(args, "sysid", None),
        secure_gcs=tuple(args.secure_gcs),
    )
    # Keys are read now, so a bad file is one line before any child starts.
    from autopilot.learning.bundle import read_key
    from morph_core.signing import read_key_file

    signing_key = getattr(args, "signing_key", None)
    signing_key = Path(signing_key) if signing_key else None
    if signing_key is not None:
        read_key_file(signing_key)
    read_key(args.model_key_file)
    plant_args = _wind_args(args.wind)
    security = Security(
        signing_key_file=signing_key,
        no_signing=args.no_signing,
        model_key_file=args.model_key_file,
        model=args.model,
        zenoh_config=args.zenoh_config,
        learner_zenoh_config=args.learner_zenoh_config,
        allow_unsigned_models=args.allow_unsigned_models,
    )
    signed = f" --signing-key {signing_key}" if signing_key and not args.no_signing else ""
    mode = "lockstep" if args.speedup is None else f"real time x{args.speedup:g}"
    print(f"sitl: starting {len(vehicles)} vehicle(s), {mode}", flush=True)
    if args.speedup is None:
        print(f"sitl: {LOCKSTEP_NOTE}", flush=True)
    learner = not args.no_learner
    if learner and not extras.installed("learning"):  # the vehicles fly without it; say why it is off
        learner = False
        print(f"sitl: no learner: {extras.needs_text('morph-learner', 'learning')}", flush=True)
    with Fleet(
        vehicles,
        speedup=args.speedup,
        seed=args.seed,
        controller=args.controller,
        state_dir=args.state_dir,
        learner=learner,
        zenoh_connect=args.zenoh_connect,
        router_listen=args.router_listen,
        tlog=args.tlog,
        truth_log=args.truth_log,
        flight_log=args.flight_log,
        plant_args=plant_args,
        quiet=False,
        security=security,
        spin_us=args.spin_us,
    ) as fleet:
        described = fleet.describe()
        run_path = runfile.write_run_file(described, fleet.router.endpoint if fleet.router else None)
        try:
            for v, stack in zip(described, fleet.stacks):
                head = f"sitl: vehicle {v['sysid']} (instance {v['instance']})" if len(described) > 1 else "sitl:"
                print(f"{head} plant {v['sim']}; system id {v['sysid']}", flush=True)
                for url, listening in stack.autopilot.gcs_links:
                    print(f"{head} GCS link {url}" + (f" (listening on {listening})" if listening else ""))
                zenoh = " ".join(v["zenoh"]) or (
                    f"through the router of {args.zenoh_config}" if args.zenoh_config else "off"
                )
                print(
                    f"{head} zenoh {zenoh}; morph-gcs reaches it with --connect "
                    f"{v['client'] or '(no link it can use)'}{signed}"
                )
                for key in ("tlog", "truth_log", "flight_log"):
                    if v[key]:
                        print(f"{head} {key.replace('_', ' ')} {v[key]}")
            if fleet.router is not None:
                print(f"sitl: zenoh router {fleet.router.endpoint} (every autopilot and the learner joined it)")
            print(
                f"sitl: learner {'running' if fleet.learner else 'off'}"
                + (" for the whole fleet" if fleet.learner and len(described) > 1 else "")
            )
            print(
                f"sitl: parameters and mission in {fleet.state_dir}; run file {run_path}; Ctrl-C stops all", flush=True
            )
            while not stop:
                why = fleet.dead()
                if why:
                    print(f"sitl: {why}; stopping the rest", file=sys.stderr)
                    return 1
                time.sleep(0.2)
        finally:
            run_path.unlink(missing_ok=True)
    print("sitl: stopped")
    return 0


def _wind_args(wind: str | None) -> list[str]:
    """``sitl-plant --wind`` for every plant; read now, so a bad wind is one line before any child starts."""
    if wind is None:
        return []
    load_wind(wind)
    return ["--wind", str(Path(wind).resolve()) if is_wind_file(wind) else wind]


def _demo(args) -> int:
    from .demo import run_demo

    return run_demo(Path(args.out))


def _openloop(args) -> int:
    from .demo import run_openloop

    return run_openloop(Path(args.out), args.duration)


def add_commands(sub) -> None:
    s = sub.add_parser("sitl", help="start plant, autopilot and learner (or a fleet of them); Ctrl-C stops all")
    s.add_argument(
        "--speedup", type=positive_float, default=None, metavar="S", help="real time at this factor (default: lockstep)"
    )
    s.add_argument(
        "--gcs",
        action="append",
        default=[],
        metavar="URL",
        type=mavlink_url(("udpout", "udpin", "tcpin")),
        help="extra autopilot GCS link (repeatable; with --instance/--count its port is offset too)",
    )
    s.add_argument("--no-default-gcs", action="store_true", help="no udpout links to 14550 + N and 14540 + N")
    s.add_argument(
        "--controller",
        default=None,
        type=controller_spec,
        metavar="SPEC",
        help=f"controller: a built-in ({', '.join(CONTROLLERS)}: parameter CTRL_TYPE), an installed "
        "morph_sitl.controllers entry point, module:Class or FILE.py:Class (default: the vehicle's)",
    )
    s.add_argument(
        "--seed", type=non_negative_int, default=0, help="plant noise seed (default 0; vehicle k of a fleet: seed + k)"
    )
    s.add_argument(
        "--sim-port",
        type=port_number,
        default=SIM_PORT,
        metavar="PORT",
        help=f"plant sim-link port of instance 0 (default {SIM_PORT}; 0 = a free one per vehicle)",
    )
    s.add_argument(
        "--instance",
        type=non_negative_int,
        default=0,
        metavar="N",
        help=f"instance number 0..{MAX_INSTANCE}: adds N to every port and flies as system id N + 1 "
        "(as ArduPilot's -I; see docs/user-guide.md, 'Processes and links')",
    )
    s.add_argument(
        "--count",
        type=positive_int,
        default=1,
        metavar="N",
        help="start N vehicles, instances --instance .. --instance + N - 1, each with its own plant, "
        "and one learner for all over a zenoh router",
    )
    s.add_argument(
        "--sysid",
        type=system_id,
        default=argparse.SUPPRESS,
        help="system id of the first vehicle (default instance + 1; the next ones count up)",
    )
    s.add_argument(
        "--state-dir",
        type=Path,
        default=None,
        metavar="DIR",
        help="autopilot parameters/mission (default: a temp dir; a fleet: DIR/vehicle<sysid>)",
    )
    s.add_argument(
        "--tlog",
        type=Path,
        default=None,
        metavar="PATH",
        help="telemetry log of every GCS frame (a fleet: one per vehicle, PATH with -<sysid>)",
    )
    s.add_argument(
        "--truth-log",
        type=Path,
        default=None,
        metavar="PATH",
        help="the plant's truth log, .csv or .npz (a fleet: one per vehicle, PATH with -<sysid>)",
    )
    s.add_argument(
        "--flight-log",
        type=Path,
        default=None,
        metavar="PATH",
        help="the autopilot's control-step log, .csv or .npz (a fleet: PATH with -<sysid>)",
    )
    s.add_argument(
        "--wind",
        default=None,
        metavar="NAME|FILE.toml",
        help=f"every plant flies through this wind: a shipped name ({', '.join(shipped_winds())}) "
        "or a wind TOML file (default: still air)",
    )
    s.add_argument(
        "--spin-us",
        type=non_negative_int,
        default=None,
        metavar="US",
        help="lockstep: each process polls for the other's datagram this long before sleeping (default: "
        f"{DEFAULT_BUDGET_US} while every process can have a core, 2 per vehicle; else 0)",
    )
    s.add_argument("--no-learner", action="store_true", help="do not start morph-learner")
    s.add_argument(
        "--zenoh-listen",
        default=ZENOH_LISTEN,
        type=zenoh_endpoint,
        metavar="ENDPOINT",
        help=f"the autopilot's zenoh endpoint for instance 0 (default {ZENOH_LISTEN}, offset by the "
        "instance; port 0 = free)",
    )
    s.add_argument(
        "--zenoh-connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        type=zenoh_endpoint,
        help="a zenoh router for the autopilots and the learner to join (repeatable; a fleet then "
        "starts no router of its own)",
    )
    s.add_argument(
        "--router-listen",
        default="tcp/127.0.0.1:0",
        type=zenoh_endpoint,
        metavar="ENDPOINT",
        help="where a fleet's own zenoh router listens (default tcp/127.0.0.1:0, a free port; "
        "printed and in the run file)",
    )
    s.add_argument(
        "--signing-key",
        default=argparse.SUPPRESS,
        metavar="FILE",
        help="every autopilot signs and checks its MAVLink frames with this key (64 hex digits; "
        "morph-gcs --signing-key FILE then talks to it); also accepted before the subcommand",
    )
    s.add_argument(
        "--secure-gcs",
        action="append",
        default=[],
        metavar="URL",
        type=mavlink_url(("udpout", "udpin", "tcpin")),
        help="a GCS link declared secure (loopback only, repeatable, offset per instance like --gcs): "
        "SETUP_SIGNING and unsigned frames are taken on it, e.g. for MAVProxy's signing setup",
    )
    s.add_argument(
        "--no-signing",
        action="store_true",
        help="the autopilots neither sign nor check frames, even with a key in their --state-dir",
    )
    s.add_argument(
        "--model-key-file",
        type=Path,
        default=None,
        metavar="FILE",
        help="the learning loop's shared HMAC key (autopilot --model-key-file, learner --key-file); "
        "every model must then be signed: give --model a bundle morph-gcs model sign made",
    )
    s.add_argument(
        "--model",
        type=Path,
        default=None,
        metavar="BUNDLE",
        help="the initial model of every autopilot and the learner (default: the shipped one)",
    )
    s.add_argument(
        "--zenoh-config",
        type=Path,
        default=None,
        metavar="FILE",
        help="the autopilots join zenoh with this session config (a secured router's autopilot.json5) "
        "instead of listening; a fleet then starts no router of its own",
    )
    s.add_argument(
        "--learner-zenoh-config",
        type=Path,
        default=None,
        metavar="FILE",
        help="the learner's session config (a secured router's learner.json5; default --zenoh-config)",
    )
    s.add_argument(
        "--allow-unsigned-models",
        action="store_true",
        help="let the autopilots and the learner run without --model-key-file where zenoh leaves this machine",
    )
    s.set_defaults(func=_sitl, own_signals=True)
    d = sub.add_parser("demo", help="the paper's scenario for every controller, then a mission with the default one")
    d.add_argument(
        "--out", default="out/demo", metavar="DIR", help="where tables, plots and logs go (default out/demo)"
    )
    d.set_defaults(func=_demo)
    o = sub.add_parser("openloop", help="fly the plant open loop through the sim link and plot it")
    o.add_argument("--out", default="out/openloop", metavar="DIR", help="output directory (default out/openloop)")
    o.add_argument("--duration", type=positive_float, default=60.0, metavar="S", help="simulated seconds (default 60)")
    o.set_defaults(func=_openloop)
