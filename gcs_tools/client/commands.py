"""``morph-gcs`` ground-station commands: status, watch, params, mission, arm, disarm, mode, fly, plot.

Exit codes, the same for every command here: 0 done; 1 the vehicle was
reached and refused (a COMMAND_ACK, MISSION_ACK or parameter echo that says
no), did not answer, or was lost, or a flight did not complete; 2 bad input
(a flag, value or file) or no vehicle to talk to (nothing answers at the
address); 130 interrupted (Ctrl-C).
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

from morph_core import runfile
from morph_core.cliargs import positive_float, positive_int
from morph_core.errors import MorphError

DEFAULT_CONNECT = "udpin:127.0.0.1:14540"
STALE_AFTER_S = 2.0  # a telemetry value older than this (wall) is not shown as current
CLOCK_STILL_S = 3.0  # armed, the vehicle's clock standing still this long (wall): the plant is not stepping
EXIT_INTERRUPTED = 130


def vehicle_url(connect: str | None, sysid: int | None, say=None) -> str:
    """``--connect`` if given, else the running SITL's link to the vehicle (``--sysid``), else the default.

    A vehicle found through a run file is named (``say`` gets one line): the run directory is shared by
    every SITL of this user, so a command must not reach another one's vehicle unannounced. A
    ``--sysid`` no running SITL has is an error naming the ones that run."""
    if connect:
        return connect
    hit = runfile.find_vehicle(sysid)
    if hit is not None and hit[1].get("client"):
        run, v = hit
        if say is not None:
            say(
                f"vehicle {v['sysid']} of the morph-gcs sitl started {run.get('started', '?')} by pid {run['pid']} "
                f"(run file {run['path']}); --connect URL reaches another"
            )
        return v["client"]
    if sysid is not None:
        running = sorted({v["sysid"] for run in runfile.live_runs() for v in run["vehicles"]})
        if running:
            raise MorphError(
                f"no running morph-gcs sitl has vehicle {sysid} (running: "
                f"{', '.join(map(str, running))}); give --connect URL for one started another way"
            )
    return DEFAULT_CONNECT


def _announce(line: str) -> None:
    print(f"morph-gcs: {line}", file=sys.stderr)


def client(args):
    from morph_core.signing import read_key_file

    from .gcs_client import LOST_AFTER_S, GcsClient

    key = read_key_file(args.signing_key) if getattr(args, "signing_key", None) else None
    g = GcsClient(
        vehicle_url(args.connect, args.sysid, _announce),
        target_system=args.sysid,
        timeout_s=args.timeout,
        signing_key=key,
        lost_after_s=LOST_AFTER_S,
    )
    try:
        g.wait_heartbeat(args.timeout)
    except BaseException:
        g.close()
        raise
    return g


def _fresh(g, kind: str, timeout_s: float):
    """The next ``kind`` within ``timeout_s`` (streams run at 4 Hz and more); a TelemetryStale when none comes."""
    from .gcs_client import TelemetryStale

    msg = g.recv(kind, timeout_s)
    if msg is None:
        raise TelemetryStale(
            f"telemetry stale: no {kind} from system {g.ts} within {timeout_s:g} s (wall), though "
            "its heartbeats come (its streams may be off on this link: SET_MESSAGE_INTERVAL)"
        )
    return msg


def _status(args) -> int:
    from pymavlink.dialects.v20 import ardupilotmega as M

    from morph_core.gcs_wire import MODE_NAMES, pwm_to_span

    with client(args) as g:
        wait = min(args.timeout, STALE_AFTER_S)
        hud, att, servo = (_fresh(g, kind, wait) for kind in ("VFR_HUD", "ATTITUDE", "SERVO_OUTPUT_RAW"))
        hb = g.last["HEARTBEAT"]  # the newest, heard while those came: the mode beside them, not the one at connect
        state = M.enums["MAV_STATE"].get(hb.system_status)
        doc = {
            "mode": MODE_NAMES.get(hb.custom_mode, str(hb.custom_mode)),
            "armed": bool(hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED),
            "system_status": state.name.replace("MAV_STATE_", "") if state else str(hb.system_status),
            # float32 on the wire: rounded to what the sensors resolve (1 cm/s, 1 cm, 1e-4 rad, 1e-3)
            "airspeed_m_s": round(hud.airspeed, 2),
            "alt_m": round(hud.alt, 2),
            "pitch_rad": round(att.pitch, 4),
            "span": round(pwm_to_span(servo.servo5_raw), 3),
            "vehicle_time_s": att.time_boot_ms / 1000.0,
        }
    if args.json:
        print(json.dumps(doc))
    else:
        for k, v in doc.items():
            print(f"{k:>14}: {v}")
    return 0


def _watch(args) -> int:
    from morph_core.gcs_wire import MODE_NAMES, pwm_to_span

    from .gcs_client import TelemetryStale

    with client(args) as g:
        n = 0
        next_line = time.monotonic()
        t0 = time.monotonic()
        seen: dict[str, float] = {}  # kind -> wall time it last arrived
        clock = (None, t0)  # (vehicle time_boot_ms, wall time it last moved)
        print(
            f"{'wall':>8} {'vehicle s':>10} {'mode':>7} {'armed':>5} {'V (m/s)':>8} {'h (m)':>9} "
            f"{'pitch':>7} {'span':>5}"
        )
        while args.count is None or n < args.count:
            msg = g.recv(None, 0.1)  # raises VehicleLost when it falls silent
            now = time.monotonic()
            if msg is not None:
                seen[msg.get_type()] = now
                if msg.get_type() == "ATTITUDE" and msg.time_boot_ms != clock[0]:
                    clock = (msg.time_boot_ms, now)
            hb, hud, att, servo = (g.last.get(k) for k in ("HEARTBEAT", "VFR_HUD", "ATTITUDE", "SERVO_OUTPUT_RAW"))
            armed = bool(hb and hb.base_mode & 128)
            heard = g.wall_since_heard_s()
            if heard is None or heard > 0.5:
                continue  # quiet: if it stays so, recv says the vehicle is lost, not its streams
            for kind in ("VFR_HUD", "ATTITUDE"):
                age = now - seen.get(kind, t0)
                if age > STALE_AFTER_S:
                    raise TelemetryStale(
                        f"telemetry stale: no {kind} from system {g.ts} for {age:.1f} s (wall), "
                        "though its heartbeats come"
                    )
            if armed and clock[0] is not None and now - clock[1] > CLOCK_STILL_S:
                raise TelemetryStale(
                    f"the vehicle's clock has stood still at {clock[0] / 1000.0:.1f} s for "
                    f"{now - clock[1]:.1f} s (wall) while armed: the plant is not stepping"
                )
            if now < next_line or not (hb and hud and att):
                continue
            next_line += 1.0 / args.rate
            xi = pwm_to_span(servo.servo5_raw) if servo else float("nan")
            print(
                f"{time.strftime('%H:%M:%S')} {att.time_boot_ms / 1000.0:10.1f} "
                f"{MODE_NAMES.get(hb.custom_mode, '?'):>7} {'yes' if armed else 'no':>5} {hud.airspeed:8.2f} "
                f"{hud.alt:9.1f} {att.pitch:7.4f} {xi:5.2f}",
                flush=True,
            )
            n += 1
    return 0


def _params(args) -> int:
    if args.action == "set" and len(args.names) != 2:
        raise MorphError("params set needs NAME VALUE")
    if args.action == "get" and not args.names:
        raise MorphError("params get needs at least one NAME")
    value = _param_value(args.names[1]) if args.action == "set" else None  # checked before connecting
    with client(args) as g:
        if args.action == "list":
            for name, pv in g.param_list().items():
                print(f"{name:<16} {pv.value:g}")
        elif args.action == "get":
            for name in args.names:
                print(f"{name:<16} {g.param_get(name).value:g}")
        else:
            from .gcs_client import GcsRefused

            name = args.names[0]
            texts = len(g.statustexts)
            got = g.param_set(name, value).value
            print(f"{name:<16} {got:g}")
            if got != value:
                said = g.statustexts[-1] if len(g.statustexts) > texts else "out of range"
                raise GcsRefused(f"the vehicle kept {name} = {got:g} (refused {value:g}: {said})")
    return 0


def _param_value(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise MorphError(f"params set: VALUE must be a number, got {text!r}") from None
    if not math.isfinite(value):
        raise MorphError(f"params set: VALUE must be a finite number, got {text!r}")
    return value


def _flyable(items, path, what: str) -> None:
    """An empty file (or one of home alone) is refused: uploading it would clear the vehicle's mission."""
    if len(items) < 2:
        held = "no items" if not items else "only home (item 0)"
        raise MorphError(
            f"{path} holds {held}: nothing to {what}; `morph-gcs mission clear` clears the vehicle's mission"
        )


def _mission(args) -> int:
    from .missionfile import load_mission, save_mission

    if args.action != "clear" and not args.file:
        raise MorphError(f"mission {args.action} needs a FILE")
    items = load_mission(args.file) if args.action == "upload" else None  # a bad file fails before connecting
    if items is not None:
        _flyable(items, args.file, "upload")
    with client(args) as g:
        if args.action == "upload":
            assert items is not None  # loaded above for an upload
            g.mission_upload(items)
            print(f"uploaded {len(items)} items from {args.file}")
        elif args.action == "download":
            items = g.mission_download()
            if not items:
                raise MorphError("the vehicle has no mission to download")
            save_mission(items, args.file)
            print(f"downloaded {len(items)} items to {args.file}")
        else:
            g.mission_clear()
            print("mission cleared")
    return 0


def _arm(args) -> int:
    with client(args) as g:
        g.arm(force=args.force)
    print("armed")
    return 0


def _disarm(args) -> int:
    with client(args) as g:
        g.disarm(force=args.force)
    print("disarmed")
    return 0


def _mode(args) -> int:
    with client(args) as g:
        g.set_mode(args.name)
    print(f"mode {args.name.upper()}")
    return 0


def _fly(args) -> int:
    from .fly import FlightInterrupted, fly_mission
    from .missionfile import load_mission

    items = load_mission(args.file)
    _flyable(items, args.file, "fly")
    with client(args) as g:
        try:
            summary = fly_mission(
                g,
                items,
                timeout_s=args.flight_timeout,
                stall_s=args.stall_timeout,
                item_timeout_s=args.item_timeout,
                log=lambda s: print(s, flush=True),
            )
        except FlightInterrupted as stop:
            print(
                f"morph-gcs: fly: interrupted ({stop.where}); the vehicle flies on, armed in AUTO: "
                "`morph-gcs mode LOITER` holds it, `morph-gcs disarm --force` disarms it",
                file=sys.stderr,
            )
            _write_summary(args.json, stop.summary)
            return EXIT_INTERRUPTED
        except KeyboardInterrupt:
            print(
                "morph-gcs: fly: interrupted before the flight began (the mission may be on the vehicle; "
                "`morph-gcs status` tells whether it is armed)",
                file=sys.stderr,
            )
            return EXIT_INTERRUPTED
    f = summary.final
    print(f"items reached: {len(summary.reached)}; missing: {summary.missing or 'none'}")
    for r in summary.reached:
        truth = f", truth time {r['truth_time_s']:8.1f} s" if r["truth_time_s"] is not None else ""
        print(f"  item {r['seq']:>3} {r['command']:<16} flight time {r['flight_time_s']:8.1f} s{truth}")
    print(
        f"final airspeed {f['airspeed_m_s']:.2f} m/s (target {_num(f['airspeed_target_m_s'], 'm/s')}), "
        f"altitude {f['alt_m']:.1f} m (target {_num(f['alt_target_m'], 'm')})"
    )
    _write_summary(args.json, summary)
    if summary.failure:
        print(f"morph-gcs: fly: {summary.failure}", file=sys.stderr)
    return 0 if not summary.missing and not summary.failure else 1


def _num(value, unit: str) -> str:
    return "none" if value is None else f"{value:.1f} {unit}"


def _write_summary(path, summary) -> None:
    if path:
        Path(path).write_text(json.dumps(summary.as_dict(), indent=2))


def _plot(args) -> int:
    from ..plots import FORMATS, figure_paths, plot_flight
    from .tlog import load_flight_series, load_tlog_marks, marks_from_summary

    log = Path(args.log)
    out = Path(args.out) if args.out else log.with_suffix(".png")
    if out.suffix.lower().lstrip(".") not in FORMATS:
        raise MorphError(f"--out {out}: a figure is .png, .pdf or .svg")
    marks = marks_from_summary(args.summary) if args.summary else None  # a bad summary fails first
    series = load_flight_series(log)
    if marks is None:
        marks = load_tlog_marks(log) if log.suffix.lower() == ".tlog" else []
    plot_flight(series, out, f"flight {log.name}", marks=marks, formats=args.format or ())
    print(f"wrote {', '.join(str(p) for p in figure_paths(out, args.format or ()))}")
    return 0


def plot_formats(text: str) -> tuple[str, ...]:
    """``png,pdf``: the formats a figure is also written in."""
    import argparse

    from ..plots import FORMATS

    formats = tuple(f.strip().lower() for f in text.split(",") if f.strip())
    bad = [f for f in formats if f not in FORMATS]
    if not formats or bad:
        raise argparse.ArgumentTypeError(f"{text!r}: formats are {', '.join(FORMATS)} (comma-separated)")
    return formats


def add_commands(sub, vehicle) -> None:
    """The ground-station subcommands; ``vehicle`` is the parent parser of the connection flags."""
    st = sub.add_parser("status", parents=[vehicle], help="one look at the vehicle")
    st.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    st.set_defaults(func=_status)
    w = sub.add_parser("watch", parents=[vehicle], help="a live line of airspeed, altitude, pitch, span, mode")
    w.add_argument("--rate", type=positive_float, default=1.0, metavar="HZ", help="lines per second (default 1)")
    w.add_argument(
        "--count",
        type=positive_int,
        default=None,
        metavar="N",
        help="stop after this many lines (default: until Ctrl-C)",
    )
    w.set_defaults(func=_watch)
    p = sub.add_parser("params", parents=[vehicle], help="parameters: list | get NAME... | set NAME VALUE")
    p.add_argument(
        "action",
        choices=["list", "get", "set"],
        help="list: every parameter; get: the named ones; set: one NAME to a VALUE",
    )
    p.add_argument(
        "names", nargs="*", metavar="NAME [VALUE]", help="get: parameter names; set: a name and a finite number"
    )
    p.set_defaults(func=_params)
    m = sub.add_parser("mission", parents=[vehicle], help="mission upload|download FILE (QGC WPL 110 or .plan) | clear")
    m.add_argument(
        "action",
        choices=["upload", "download", "clear"],
        help="upload FILE to the vehicle, download it to FILE, or clear the vehicle's mission",
    )
    m.add_argument(
        "file",
        nargs="?",
        default=None,
        metavar="FILE",
        help="mission file: QGC WPL 110 (.waypoints, .txt) or a QGroundControl .plan",
    )
    m.set_defaults(func=_mission)
    for name, fn, fn_help in (
        ("arm", _arm, "arm (pre-arm checks answer with a reason)"),
        ("disarm", _disarm, "disarm"),
    ):
        a = sub.add_parser(name, parents=[vehicle], help=fn_help)
        a.add_argument(
            "--force",
            action="store_true",
            help="arm: skip the pre-arm checks; disarm: disarm in flight (MAVLink param2 21196)",
        )
        a.set_defaults(func=fn)
    md = sub.add_parser("mode", parents=[vehicle], help="set the mode: MANUAL, AUTO, RTL, LOITER, GUIDED")
    md.add_argument("name", metavar="MODE", help="ArduPlane mode name: MANUAL, AUTO, RTL, LOITER or GUIDED")
    md.set_defaults(func=_mode)
    f = sub.add_parser(
        "fly", parents=[vehicle], help="upload a mission, make item 1 current, AUTO, arm, wait to the end, summarize"
    )
    f.add_argument("file", metavar="FILE", help="mission file to fly (QGC WPL 110 or .plan)")
    f.add_argument(
        "--flight-timeout",
        type=positive_float,
        default=600.0,
        metavar="S",
        help="wall seconds to wait for the whole mission at most (default 600)",
    )
    f.add_argument(
        "--stall-timeout",
        type=positive_float,
        default=15.0,
        metavar="S",
        help="give up when the vehicle's clock stands still or it is not flying the mission for this "
        "many wall seconds (default 15; a vehicle silent for 2 s is lost at once)",
    )
    f.add_argument(
        "--item-timeout",
        type=positive_float,
        default=300.0,
        metavar="S",
        help="give up when one item is not reached after this many seconds of flight time (the "
        "vehicle's clock) plus its hold time (default 300)",
    )
    f.add_argument("--json", default=None, metavar="PATH", help="write the summary as JSON here")
    f.set_defaults(func=_fly)
    pl = sub.add_parser("plot", help="figure of states, controls and span from a .tlog or a plant truth log")
    pl.add_argument("log", metavar="LOG", help="a telemetry log (.tlog) or a plant truth log (.csv, .npz)")
    pl.add_argument(
        "--out",
        default=None,
        metavar="FILE",
        help="the figure: .png (300 dpi), .pdf or .svg (vector) by its suffix (default: LOG with .png)",
    )
    pl.add_argument(
        "--format",
        default=None,
        type=plot_formats,
        metavar="FMT[,FMT]",
        help="write these formats too, beside --out: png, pdf, svg (e.g. png,pdf)",
    )
    pl.add_argument(
        "--summary",
        default=None,
        metavar="JSON",
        help="mark the items of this fly --json summary, on the truth log's clock (a .tlog brings its own marks)",
    )
    pl.set_defaults(func=_plot)
