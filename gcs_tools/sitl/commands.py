"""``morph-gcs`` SITL commands: sitl (start everything), demo, openloop."""
from __future__ import annotations

import signal
import sys
import time
from pathlib import Path


def _sitl(args) -> int:
    from .stack import SitlStack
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


def _demo(args) -> int:
    from .demo import run_demo
    return run_demo(Path(args.out))


def _openloop(args) -> int:
    from .demo import run_openloop
    return run_openloop(Path(args.out), args.duration)


def add_commands(sub) -> None:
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
    s.set_defaults(func=_sitl, own_signals=True)
    d = sub.add_parser("demo", help="the paper's scenario for every controller, then a mission with the default one")
    d.add_argument("--out", default="out/demo")
    d.set_defaults(func=_demo)
    o = sub.add_parser("openloop", help="fly the plant open loop through the sim link and plot it")
    o.add_argument("--out", default="out/openloop")
    o.add_argument("--duration", type=float, default=60.0, help="simulated seconds (default 60)")
    o.set_defaults(func=_openloop)
