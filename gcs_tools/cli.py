"""``morph-gcs``: the command-line ground station and SITL tools."""
from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path

from autopilot.learning.bundle import read_key
from morph_core.errors import MorphError

DEFAULT_CONNECT = "udpin:127.0.0.1:14540"


def _client(args):
    from .gcs_client import GcsClient
    g = GcsClient(args.connect, timeout_s=args.timeout)
    g.wait_heartbeat(args.timeout)
    return g


# --- sitl -------------------------------------------------------------------------
def _sitl(args) -> int:
    from .sitl import SitlStack
    stop = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.append(1))
    zenoh_args = ["--zenoh-listen", args.zenoh_listen]
    router = [a for endpoint in args.zenoh_connect for a in ("--zenoh-connect", endpoint)]
    with SitlStack(sim_port=args.sim_port, speedup=args.speedup, seed=args.seed, gcs=args.gcs,
                   default_gcs=not args.no_default_gcs, controller=args.controller,
                   state_dir=args.state_dir, autopilot_args=zenoh_args + router, learner=not args.no_learner,
                   learner_args=router,
                   quiet=False) as stack:
        print(f"sitl: plant {stack.plant.endpoint} "
              f"({'lockstep' if args.speedup is None else f'real time x{args.speedup:g}'})")
        for url, listening in stack.autopilot.gcs_links:
            print(f"sitl: GCS link {url}" + (f" (listening on {listening})" if listening else ""))
        print(f"sitl: zenoh {' '.join(stack.autopilot.zenoh_locators)}; learner "
              + ("running" if stack.learner else "off"))
        print(f"sitl: parameters and mission in {stack.state_dir}; Ctrl-C stops all", flush=True)
        while not stop:
            why = stack.dead()
            if why:
                print(f"sitl: {why}; stopping the rest", file=sys.stderr)
                return 1
            time.sleep(0.2)
    print("sitl: stopped")
    return 0


# --- vehicle commands ---------------------------------------------------------
def _status(args) -> int:
    from morph_core.gcs_wire import MODE_NAMES, pwm_to_span
    with _client(args) as g:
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
    with _client(args) as g:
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
    with _client(args) as g:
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
    with _client(args) as g:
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
    with _client(args) as g:
        g.arm(force=args.force)
    print("armed")
    return 0


def _disarm(args) -> int:
    with _client(args) as g:
        g.disarm(force=args.force)
    print("disarmed")
    return 0


def _mode(args) -> int:
    with _client(args) as g:
        g.set_mode(args.name)
    print(f"mode {args.name.upper()}")
    return 0


def _fly(args) -> int:
    from .fly import fly_mission
    from .missionfile import load_mission
    items = load_mission(args.file)
    with _client(args) as g:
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
    from .plots import plot_flight
    from .tlog import load_flight_columns
    cols = load_flight_columns(args.log)
    out = Path(args.out) if args.out else Path(args.log).with_suffix(".png")
    plot_flight(cols, out, f"flight {Path(args.log).name}")
    print(f"wrote {out}")
    return 0


# --- demo and benchmarks -------------------------------------------------------
def _demo(args) -> int:
    from .demo import run_demo
    return run_demo(Path(args.out))


def _openloop(args) -> int:
    from .demo import run_openloop
    return run_openloop(Path(args.out), args.duration)


def _collect(args) -> int:
    from .collect import collect
    spans = [float(s) for s in args.spans.split(",")]
    meta = collect(Path(args.out), spans, args.minutes_per_span, args.seed)
    total = sum(e["samples"] for e in meta["spans"].values())
    print(f"dataset {args.out}: {total} samples at spans {', '.join(sorted(meta['spans']))}")
    return 0


def _train(args) -> int:
    from autopilot.learning.daiml import DaimlConfig
    from .train import report_markdown, train
    cfg = DaimlConfig(iterations=args.iterations, seed=args.seed, threads=args.threads,
                      classifier_iterations=args.classifier_iterations)
    report = train(Path(args.data), Path(args.out), cfg, read_key(args.key_file),
                   Path(args.report) if args.report else None, compare=args.compare,
                   test_dir=Path(args.test_data) if args.test_data else None)
    print(report_markdown(report))
    print(f"wrote {args.out} (sha256 {report['bundle']['sha256'][:16]}...)"
          + (f" and the report in {args.report}" if args.report else ""))
    return 0


def _evaluate(args) -> int:
    from autopilot.learning.dataset import load_dataset
    from autopilot.learning.evaluate import score
    from autopilot.learning.model import LearnedModel
    from autopilot.learning.defaults import default_bundle_path
    bundle = Path(args.bundle) if args.bundle else default_bundle_path()
    model = LearnedModel.from_file(bundle, read_key(args.key_file))
    result = score(model, load_dataset(args.data))
    result["bundle"] = {"path": str(bundle), "sha256": model.digest}
    if args.json:
        print(json.dumps(result))
    else:
        from .train import COMPONENTS
        print(f"{'xi':>5} " + " ".join(f"{c:>8}" for c in COMPONENTS) + "  samples   (nRMSE)")
        for xi, s in result["spans"].items():
            print(f"{xi:>5} " + " ".join(f"{v:8.3f}" for v in s["nrmse"]) + f"  {s['samples']:>7}")
    return 0


def _bench(args) -> int:
    from . import bench_autopilot, bench_learning, bench_paper, bench_plant
    results = {}
    if args.which in ("plant", "all"):
        results["plant"] = bench_plant.run(args.steps)
    if args.which in ("autopilot", "all"):
        results["autopilot"] = bench_autopilot.run(args.seconds)
    if args.which in ("learning", "all"):
        results["learning"] = bench_learning.run(args.iterations)
    if args.which in ("paper", "all"):
        results["paper"] = bench_paper.run(args.through, args.noise, plots=args.plots)
        if args.which == "all" and args.noise == "none":     # make bench: both noise settings
            results["paper_noise"] = bench_paper.run(args.through, "paper")
    if args.which == "paper":
        results = results["paper"]                            # the documented shape, at the top level
        md = bench_paper.markdown(results)
    else:
        parts = (("plant", bench_plant), ("autopilot", bench_autopilot), ("learning", bench_learning),
                 ("paper", bench_paper), ("paper_noise", bench_paper))
        md = "\n".join(m.markdown(results[k]) for k, m in parts if k in results)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2))
    if args.markdown:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(md)
    print(md)
    return 0


# --- the learning loop on zenoh ------------------------------------------------------
def _model(args) -> int:
    from . import bus_tools
    if args.action == "current":
        info = bus_tools.model_current(args.zenoh, args.sysid, args.out, args.timeout)
        print(json.dumps(info, indent=2) if args.json else
              f"model {info['sha256'][:12]}: spans {', '.join(f'{x:g}' for x in info['spans'])}, "
              f"{info['bytes']} bytes" + (f", saved to {info['saved']}" if info["saved"] else ""))
        return 0
    if args.action == "push":
        if args.bundle is None:
            raise MorphError("model push needs BUNDLE")
        verdict = bus_tools.model_push(args.zenoh, args.sysid, args.bundle, args.timeout)
        print(json.dumps(verdict, indent=2) if args.json else
              f"{'accepted' if verdict['accepted'] else 'rejected'}: {verdict['reason']}")
        return 0 if verdict["accepted"] else 1
    emit = (lambda v: print(json.dumps(v), flush=True)) if args.json else \
        (lambda v: print(f"{v.get('digest', '')[:12] or '?':12}  {'accepted' if v['accepted'] else 'rejected'}: "
                         f"{v['reason']}", flush=True))
    bus_tools.model_status(args.zenoh, args.sysid, args.seconds, emit)
    return 0


def _learner(args) -> int:
    from . import bus_tools
    if args.action == "retrain":
        bus_tools.learner_retrain(args.zenoh, args.sysid, args.iterations, args.timeout)
        print("retrain requested; the new model arrives as a model update (watch: morph-gcs model status)")
        return 0
    status = bus_tools.learner_status(args.zenoh, args.sysid, args.timeout)
    if args.json:
        print(json.dumps(status, indent=2))
    else:
        print(f"learner on model {status['model'][:12]}: {status['batches']} batches, "
              f"{status['adaptations']} adaptations, {status['retrains']} retrains, {status['published']} published")
        print("buffered per span: " + ", ".join(f"{k}: {v}" for k, v in status["buffered"].items()))
        if status.get("training"):
            print(f"training: {status['training']}")
        if status.get("last_error"):
            print(f"last error: {status['last_error']}")
    return 0


def _router(args) -> int:
    from . import bus_tools
    stop = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.append(1))
    bus_tools.run_router(args.listen, lambda: bool(stop))
    return 0


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="morph-gcs", description=__doc__)
    ap.add_argument("--connect", default=DEFAULT_CONNECT,
                    help=f"how to reach the vehicle (default {DEFAULT_CONNECT}, where the autopilot sends by default)")
    ap.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the vehicle (default 10)")
    sub = ap.add_subparsers(dest="command", required=True)

    s = sub.add_parser("sitl", help="start plant, autopilot and learner; Ctrl-C stops all")
    s.add_argument("--speedup", type=float, default=None, help="real time at this factor (default: lockstep)")
    s.add_argument("--gcs", action="append", default=[], metavar="URL", help="extra autopilot GCS link (repeatable)")
    s.add_argument("--no-default-gcs", action="store_true", help="no udpout links to 14550 and 14540")
    s.add_argument("--controller", default=None, help="controller (parameter CTRL_TYPE), e.g. lqr_fixed_span")
    s.add_argument("--seed", type=int, default=0, help="plant noise seed")
    s.add_argument("--sim-port", type=int, default=14560, help="plant sim-link port (default 14560; 0 = free)")
    s.add_argument("--state-dir", type=Path, default=None, help="autopilot parameters/mission (default: a temp dir)")
    s.add_argument("--no-learner", action="store_true", help="do not start morph-learner")
    s.add_argument("--zenoh-listen", default="tcp/127.0.0.1:7447",
                   help="the autopilot's zenoh endpoint (default tcp/127.0.0.1:7447; port 0 = free)")
    s.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                   help="a zenoh router for the autopilot and learner to join (repeatable)")

    st = sub.add_parser("status", help="one look at the vehicle")
    st.add_argument("--json", action="store_true")
    w = sub.add_parser("watch", help="a live line of airspeed, altitude, pitch, span, mode")
    w.add_argument("--rate", type=float, default=1.0, help="lines per second")
    w.add_argument("--count", type=int, default=None, help="stop after this many lines")
    p = sub.add_parser("params", help="parameters: list | get NAME... | set NAME VALUE")
    p.add_argument("action", choices=["list", "get", "set"])
    p.add_argument("names", nargs="*")
    m = sub.add_parser("mission", help="mission upload|download FILE (QGC WPL 110 or .plan) | clear")
    m.add_argument("action", choices=["upload", "download", "clear"])
    m.add_argument("file", nargs="?", default=None)
    for name, fn_help in (("arm", "arm (pre-arm checks answer with a reason)"), ("disarm", "disarm")):
        a = sub.add_parser(name, help=fn_help)
        a.add_argument("--force", action="store_true", help="skip checks / disarm in flight (param2 21196)")
    md = sub.add_parser("mode", help="set the mode: MANUAL, AUTO, RTL, LOITER, GUIDED")
    md.add_argument("name")
    f = sub.add_parser("fly", help="upload a mission, arm, AUTO, wait to the end, summarize")
    f.add_argument("file")
    f.add_argument("--flight-timeout", type=float, default=600.0, help="wall seconds to wait (default 600)")
    f.add_argument("--json", default=None, help="write the summary as JSON here")
    pl = sub.add_parser("plot", help="PNG of states, controls and span from a .tlog or a plant truth log")
    pl.add_argument("log")
    pl.add_argument("--out", default=None, help="PNG path (default: beside the log)")

    d = sub.add_parser("demo", help="the paper's scenario for every controller, then a mission with the default one")
    d.add_argument("--out", default="out/demo")
    o = sub.add_parser("openloop", help="fly the plant open loop through the sim link and plot it")
    o.add_argument("--out", default="out/openloop")
    o.add_argument("--duration", type=float, default=60.0, help="simulated seconds (default 60)")
    c = sub.add_parser("collect", help="fixed-span data flights in SITL, recorded as a dataset")
    c.add_argument("--out", required=True, help="dataset directory (resumable)")
    c.add_argument("--minutes-per-span", type=float, default=5.0)
    c.add_argument("--spans", default="0,0.2,0.4,0.6,0.8,1.0", help="comma-separated spans xi")
    c.add_argument("--seed", type=int, default=0)
    t = sub.add_parser("train", help="DAIML + classifier on a dataset: a model bundle and a report")
    t.add_argument("--data", required=True)
    t.add_argument("--out", required=True, help="bundle file to write")
    t.add_argument("--report", default=None, help="directory for report.json, report.md, fit.png")
    t.add_argument("--iterations", type=int, default=6000)
    t.add_argument("--classifier-iterations", type=int, default=3000)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--threads", type=int, default=1, help="torch threads (default 1: fastest here)")
    t.add_argument("--key-file", default=None, help="sign the bundle with this shared key (HMAC-SHA256)")
    t.add_argument("--compare", action="store_true",
                   help="also train alpha = 0, a plain f(x) and an f(x, xi) network, scored the same way")
    t.add_argument("--test-data", default=None, help="a dataset of spans training never saw, scored in the report")
    e = sub.add_parser("evaluate", help="score a bundle on recorded data (adapt early, score later)")
    e.add_argument("--bundle", default=None, help="bundle file (default: the shipped one)")
    e.add_argument("--data", required=True)
    e.add_argument("--json", action="store_true")
    e.add_argument("--key-file", default=None, help="require a valid HMAC with this key")
    b = sub.add_parser("bench", help="benchmarks, written as JSON and Markdown")
    b.add_argument("which", choices=["plant", "autopilot", "learning", "paper", "all"])
    b.add_argument("--json", type=Path, default=None)
    b.add_argument("--markdown", type=Path, default=None)
    b.add_argument("--steps", type=int, default=20000, help="plant: steps per measurement")
    b.add_argument("--seconds", type=float, default=60.0, help="autopilot: simulated seconds of flight")
    b.add_argument("--iterations", type=int, default=6000, help="learning: DAIML meta-iterations")
    b.add_argument("--through", choices=["mavlink", "inprocess"], default="mavlink",
                   help="paper: full SITL over MAVLink (default) or the controllers in process")
    b.add_argument("--noise", choices=["none", "paper"], default="none",
                   help="paper: plant actuator noise (paper = sitl_plant/data/noise_paper.toml)")
    b.add_argument("--plots", type=Path, default=None, help="paper: write controls.png and states.png here")
    zen = argparse.ArgumentParser(add_help=False)
    zen.add_argument("--zenoh", default="tcp/127.0.0.1:7447",
                     help="the autopilot's zenoh endpoint or a router (default tcp/127.0.0.1:7447)")
    zen.add_argument("--sysid", type=int, default=1, help="vehicle system id (default 1)")
    zen.add_argument("--json", action="store_true")
    mo = sub.add_parser("model", parents=[zen], help="the vehicle's learned model over zenoh")
    mo.add_argument("action", choices=["current", "push", "status"],
                    help="current: show/save the flying model; push BUNDLE: offer an update and print the verdict; "
                         "status: print verdicts as they come")
    mo.add_argument("bundle", nargs="?", type=Path, default=None)
    mo.add_argument("--out", type=Path, default=None, help="current: save the bundle here")
    mo.add_argument("--seconds", type=float, default=0.0, help="status: stop after this long (0: Ctrl-C)")
    le = sub.add_parser("learner", parents=[zen], help="ask the learner (status, retrain)")
    le.add_argument("action", choices=["status", "retrain"])
    le.add_argument("--iterations", type=int, default=None, help="retrain: DAIML iterations")
    ro = sub.add_parser("router", help="run a zenoh router (for a learner on another machine)")
    ro.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                    help="endpoint to listen on (repeatable; default tcp/0.0.0.0:7447)")
    return ap


_COMMANDS = {"sitl": _sitl, "status": _status, "watch": _watch, "params": _params, "mission": _mission,
             "arm": _arm, "disarm": _disarm, "mode": _mode, "fly": _fly, "plot": _plot, "demo": _demo,
             "openloop": _openloop, "bench": _bench, "collect": _collect, "train": _train,
             "evaluate": _evaluate, "model": _model, "learner": _learner, "router": _router}


def _terminate(*_):
    raise SystemExit(143)   # unwind, so every launched child is stopped on the way out


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "router" and not args.listen:
        args.listen = ["tcp/0.0.0.0:7447"]
    if args.command not in ("sitl", "router"):
        signal.signal(signal.SIGTERM, _terminate)
    if args.command == "mission" and args.action != "clear" and not args.file:
        print(f"morph-gcs: error: mission {args.action} needs a FILE", file=sys.stderr)
        return 2
    try:
        return _COMMANDS[args.command](args)
    except MorphError as exc:
        print(f"morph-gcs: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
