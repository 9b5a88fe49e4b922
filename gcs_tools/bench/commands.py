"""``morph-gcs bench``: benchmarks written as JSON and Markdown."""
from __future__ import annotations

import json
from pathlib import Path


def _bench(args) -> int:
    from . import autopilot as bench_autopilot
    from . import bus as bench_bus
    from . import signing as bench_signing
    from . import learning as bench_learning
    from . import paper as bench_paper
    from . import plant as bench_plant
    from . import reliability as bench_reliability
    results = {}
    if args.which in ("plant", "all"):
        results["plant"] = bench_plant.run(args.steps)
    if args.which in ("autopilot", "all"):
        results["autopilot"] = bench_autopilot.run(args.seconds)
    if args.which in ("learning", "all"):
        results["learning"] = bench_learning.run(args.iterations)
    if args.which in ("reliability", "all"):
        results["reliability"] = bench_reliability.run(args.datagrams)
    if args.which in ("bus", "all"):
        results["bus"] = bench_bus.run(args.batches)
    if args.which in ("signing", "all"):
        results["signing"] = bench_signing.run()
    if args.which in ("paper", "all"):
        results["paper"] = bench_paper.run(args.through, args.noise, plots=args.plots)
        if args.which == "all" and args.noise == "none":     # make bench: both noise settings
            results["paper_noise"] = bench_paper.run(args.through, "paper")
    if args.which == "paper":
        results = results["paper"]                            # the documented shape, at the top level
        md = bench_paper.markdown(results)
    else:
        parts = (("plant", bench_plant), ("autopilot", bench_autopilot), ("learning", bench_learning),
                 ("reliability", bench_reliability), ("bus", bench_bus), ("signing", bench_signing),
                 ("paper", bench_paper),
                 ("paper_noise", bench_paper))
        md = "\n".join(m.markdown(results[k]) for k, m in parts if k in results)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2))
    if args.markdown:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(md)
    print(md)
    return 0


def add_commands(sub) -> None:
    b = sub.add_parser("bench", help="benchmarks, written as JSON and Markdown")
    b.add_argument("which", choices=["plant", "autopilot", "learning", "reliability", "bus", "signing", "paper",
                                            "all"],
                   help="which benchmark (all: every one, as make bench runs them)")
    b.add_argument("--json", type=Path, default=None)
    b.add_argument("--markdown", type=Path, default=None)
    b.add_argument("--steps", type=int, default=20000, help="plant: steps per measurement")
    b.add_argument("--seconds", type=float, default=60.0, help="autopilot: simulated seconds of flight")
    b.add_argument("--iterations", type=int, default=6000, help="learning: DAIML meta-iterations")
    b.add_argument("--datagrams", type=int, default=100_000,
                   help="reliability: hostile datagrams per link (default 100000)")
    b.add_argument("--batches", type=int, default=300,
                   help="bus: flight batches per setup (default 300; and a third as many model/current queries)")
    b.add_argument("--through", choices=["mavlink", "inprocess"], default="mavlink",
                   help="paper: full SITL over MAVLink (default) or the controllers in process")
    b.add_argument("--noise", choices=["none", "paper"], default="none",
                   help="paper: plant actuator noise (paper = sitl_plant/data/noise_paper.toml)")
    b.add_argument("--plots", type=Path, default=None, help="paper: write controls.png and states.png here")
    b.set_defaults(func=_bench)
