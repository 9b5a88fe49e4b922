"""``morph-gcs`` ground-station commands: status, watch, params, mission, arm, disarm, mode, fly, plot."""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from morph_core.errors import MorphError


def client(args):
    from autopilot.gcs.signing import read_key_file
    from .gcs_client import GcsClient
    key = read_key_file(args.signing_key) if getattr(args, "signing_key", None) else None
    g = GcsClient(args.connect, timeout_s=args.timeout, signing_key=key)
    g.wait_heartbeat(args.timeout)
    return g


def _status(args) -> int:
    from morph_core.gcs_wire import MODE_NAMES, pwm_to_span
    with client(args) as g:
        hb = g.last["HEARTBEAT"]
        hud = g.recv("VFR_HUD", args.timeout)
        att = g.recv("ATTITUDE", args.timeout)
        servo = g.recv("SERVO_OUTPUT_RAW", args.timeout)
        doc = {"mode": MODE_NAMES.get(hb.custom_mode, str(hb.custom_mode)),
               "armed": bool(hb.base_mode & 128), "system_status": hb.system_status,
               "airspeed_m_s": hud.airspeed if hud else None, "alt_m": hud.alt if hud else None,
               "pitch_rad": att.pitch if att else None, "span": pwm_to_span(servo.servo5_raw) if servo else None}
    if args.json:
        print(json.dumps(doc))
    else:
        for k, v in doc.items():
            print(f"{k:>14}: {v}")
    return 0


def _watch(args) -> int:
    from morph_core.gcs_wire import MODE_NAMES, pwm_to_span
    with client(args) as g:
        n = 0
        next_line = time.monotonic()
        print(f"{'time':>8} {'mode':>7} {'armed':>5} {'V (m/s)':>8} {'h (m)':>9} {'pitch':>7} {'span':>5}")
        while args.count is None or n < args.count:
            g.recv(None, 0.1)
            if time.monotonic() < next_line:
                continue
            next_line += 1.0 / args.rate
            hb, hud, att, servo = (g.last.get(k) for k in ("HEARTBEAT", "VFR_HUD", "ATTITUDE", "SERVO_OUTPUT_RAW"))
            if not (hb and hud and att):
                continue
            span = pwm_to_span(servo.servo5_raw) if servo else float("nan")
            print(f"{time.strftime('%H:%M:%S')} {MODE_NAMES.get(hb.custom_mode, '?'):>7} "
                  f"{'yes' if hb.base_mode & 128 else 'no':>5} {hud.airspeed:8.2f} {hud.alt:9.1f} "
                  f"{att.pitch:7.4f} {span:5.2f}", flush=True)
            n += 1
    return 0


def _params(args) -> int:
    with client(args) as g:
        if args.action == "list":
            for name, pv in g.param_list().items():
                print(f"{name:<16} {pv.value:g}")
        elif args.action == "get":
            for name in args.names:
                print(f"{name:<16} {g.param_get(name).value:g}")
        else:
            if len(args.names) != 2:
                raise MorphError("params set needs NAME VALUE")
            name, value = args.names[0], float(args.names[1])
            got = g.param_set(name, value).value
            print(f"{name:<16} {got:g}")
            if got != value:
                print(f"morph-gcs: the vehicle kept {name} = {got:g} (refused {value:g}: "
                      f"{g.statustexts[-1] if g.statustexts else 'out of range'})", file=sys.stderr)
                return 1
    return 0


def _mission(args) -> int:
    from .missionfile import load_mission, save_mission
    if args.action != "clear" and not args.file:
        raise MorphError(f"mission {args.action} needs a FILE")
    with client(args) as g:
        if args.action == "upload":
            items = load_mission(args.file)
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
    from .fly import fly_mission
    from .missionfile import load_mission
    items = load_mission(args.file)
    with client(args) as g:
        summary = fly_mission(g, items, timeout_s=args.flight_timeout)
    f = summary.final
    print(f"items reached: {len(summary.reached)}; missing: {summary.missing or 'none'}")
    for r in summary.reached:
        print(f"  item {r['seq']:>3} {r['command']:<16} t = {r['sim_time_s']:8.1f} s simulated, "
              f"{r['wall_time_s']:6.1f} s wall")
    print(f"final airspeed {f['airspeed_m_s']:.2f} m/s (target {f['airspeed_target_m_s']}), "
          f"altitude {f['alt_m']:.1f} m (target {f['alt_target_m']})")
    if args.json:
        Path(args.json).write_text(json.dumps(summary.as_dict(), indent=2))
    return 0 if not summary.missing else 1


def _plot(args) -> int:
    from ..plots import plot_flight
    from .tlog import load_flight_columns
    cols = load_flight_columns(args.log)
    out = Path(args.out) if args.out else Path(args.log).with_suffix(".png")
    plot_flight(cols, out, f"flight {Path(args.log).name}")
    print(f"wrote {out}")
    return 0


def add_commands(sub, vehicle) -> None:
    """The ground-station subcommands; ``vehicle`` is the parent parser of the connection flags."""
    st = sub.add_parser("status", parents=[vehicle], help="one look at the vehicle")
    st.add_argument("--json", action="store_true")
    st.set_defaults(func=_status)
    w = sub.add_parser("watch", parents=[vehicle], help="a live line of airspeed, altitude, pitch, span, mode")
    w.add_argument("--rate", type=float, default=1.0, help="lines per second")
    w.add_argument("--count", type=int, default=None, help="stop after this many lines")
    w.set_defaults(func=_watch)
    p = sub.add_parser("params", parents=[vehicle], help="parameters: list | get NAME... | set NAME VALUE")
    p.add_argument("action", choices=["list", "get", "set"])
    p.add_argument("names", nargs="*")
    p.set_defaults(func=_params)
    m = sub.add_parser("mission", parents=[vehicle],
                       help="mission upload|download FILE (QGC WPL 110 or .plan) | clear")
    m.add_argument("action", choices=["upload", "download", "clear"])
    m.add_argument("file", nargs="?", default=None)
    m.set_defaults(func=_mission)
    for name, fn, fn_help in (("arm", _arm, "arm (pre-arm checks answer with a reason)"),
                              ("disarm", _disarm, "disarm")):
        a = sub.add_parser(name, parents=[vehicle], help=fn_help)
        a.add_argument("--force", action="store_true", help="skip checks / disarm in flight (param2 21196)")
        a.set_defaults(func=fn)
    md = sub.add_parser("mode", parents=[vehicle], help="set the mode: MANUAL, AUTO, RTL, LOITER, GUIDED")
    md.add_argument("name")
    md.set_defaults(func=_mode)
    f = sub.add_parser("fly", parents=[vehicle], help="upload a mission, arm, AUTO, wait to the end, summarize")
    f.add_argument("file")
    f.add_argument("--flight-timeout", type=float, default=600.0, help="wall seconds to wait (default 600)")
    f.add_argument("--json", default=None, help="write the summary as JSON here")
    f.set_defaults(func=_fly)
    pl = sub.add_parser("plot", help="PNG of states, controls and span from a .tlog or a plant truth log")
    pl.add_argument("log")
    pl.add_argument("--out", default=None, help="PNG path (default: beside the log)")
    pl.set_defaults(func=_plot)
