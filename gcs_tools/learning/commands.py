"""``morph-gcs`` learning commands: collect, train, evaluate, and model, learner, router on zenoh."""
from __future__ import annotations

import argparse
import json
import signal
from pathlib import Path

from autopilot.learning.bundle import read_key
from morph_core.errors import MorphError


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
    changes = {"seed": args.seed, "threads": args.threads, "classifier_iterations": args.classifier_iterations}
    if args.iterations is not None:
        changes["iterations"] = args.iterations
    if args.features is not None:
        changes["features"] = args.features
    if args.polish is not None:
        changes["polish_iterations"] = args.polish
    try:
        cfg = DaimlConfig.preset(args.preset, **changes)
    except ValueError as exc:
        raise MorphError(str(exc)) from None
    report = train(Path(args.data), Path(args.out), cfg, read_key(args.key_file),
                   Path(args.report) if args.report else None, compare=args.compare,
                   test_dir=Path(args.test_data) if args.test_data else None, reference=not args.no_reference)
    print(report_markdown(report))
    print(f"wrote {args.out} (sha256 {report['bundle']['sha256'][:16]}...)"
          + (f" and the report in {args.report}" if args.report else ""))
    return 0


def _evaluate(args) -> int:
    import sys
    from autopilot import DEFAULT_AIRFRAME, data_path
    from autopilot.learning.dataset import load_dataset, measurement_notice
    from autopilot.learning.defaults import default_bundle_path
    from autopilot.learning.evaluate import score
    from autopilot.learning.model import LearnedModel
    from morph_core.airframe import load_airframe
    from .train import airframe_truth, span_effect
    bundle = Path(args.bundle) if args.bundle else default_bundle_path()
    model = LearnedModel.from_file(bundle, read_key(args.key_file))
    airframe = load_airframe(Path(args.airframe) if args.airframe else data_path(DEFAULT_AIRFRAME))
    datasets = load_dataset(args.data)
    notice = measurement_notice(datasets)
    if notice:
        print(f"morph-gcs evaluate: note: {notice}", file=sys.stderr)
    result = score(model, datasets, truth=airframe_truth(airframe))
    result["bundle"] = {"path": str(bundle), "sha256": model.digest, "learned_rows": list(model.learned_rows),
                        "features": model.p, "span_map": model.span_map, "legacy_layout": model.legacy_layout}
    result["measurement"] = {f"{d['xi']:g}": d["measurement"] for d in datasets}
    result["span_effect"] = span_effect(model, airframe)
    if args.json:
        print(json.dumps(result))
    else:
        from .train import COMPONENTS, _cases_table
        print(f"bundle {model.digest[:12]}: rows {', '.join(COMPONENTS[i] for i in model.learned_rows)} learned, "
              f"p = {model.p}; {result['protocol']}")
        print(f"{'xi':>5} " + " ".join(f"{c:>8}" for c in COMPONENTS) + "  samples  xi_hat   (nRMSE, adapted)")
        for xi, s in result["spans"].items():
            print(f"{xi:>5} " + " ".join(f"{v:8.4f}" for v in s["nrmse"])
                  + f"  {s['samples']:>7}  {s['span_estimate']['projection']:.4f}")
        print("\n".join(_cases_table(result)))
    return 0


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
    bus_tools.run_router(args.listen or ["tcp/0.0.0.0:7447"], lambda: bool(stop))
    return 0


def add_commands(sub, timeout) -> None:
    """The learning subcommands; ``timeout`` is the parent parser of ``--timeout``."""
    c = sub.add_parser("collect", help="fixed-span data flights in SITL, recorded as a dataset")
    c.add_argument("--out", required=True, help="dataset directory (resumable)")
    c.add_argument("--minutes-per-span", type=float, default=5.0)
    c.add_argument("--spans", default="0,0.2,0.4,0.6,0.8,1.0", help="comma-separated spans xi")
    c.add_argument("--seed", type=int, default=0)
    c.set_defaults(func=_collect)
    t = sub.add_parser("train", help="DAIML + classifier on a dataset: a model bundle and a report")
    t.add_argument("--data", required=True)
    t.add_argument("--out", required=True, help="bundle file to write")
    t.add_argument("--report", default=None, help="directory for report.json, report.md, fit.png")
    t.add_argument("--preset", default="dynamic", choices=["dynamic", "paper"],
                   help="dynamic (default): learn V', alpha', q' with p features, theta' and h' from geometry; "
                        "paper: the paper's network exactly, all five rows with p = 5")
    t.add_argument("--features", type=int, default=None, help="p, the feature width (default: the preset's)")
    t.add_argument("--polish", type=int, default=None, metavar="STEPS",
                   help="full-batch L-BFGS steps after the meta-training (default: the preset's, 200 for dynamic)")
    t.add_argument("--iterations", type=int, default=None,
                   help="meta-iterations (default: the preset's, 3000 for dynamic, 6000 for paper)")
    t.add_argument("--classifier-iterations", type=int, default=3000)
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--threads", type=int, default=1, help="torch threads (default 1: fastest here)")
    t.add_argument("--key-file", default=None, help="sign the bundle with this shared key (HMAC-SHA256)")
    t.add_argument("--compare", action="store_true",
                   help="also train alpha = 0, a plain f(x) and an f(x, xi) network, scored the same way")
    t.add_argument("--test-data", default=None, help="a dataset of spans training never saw, scored in the report")
    t.add_argument("--no-reference", action="store_true",
                   help="skip the reference f(x, xi) network (trained and shipped in the bundle for scoring only)")
    t.set_defaults(func=_train)
    e = sub.add_parser("evaluate", help="score a bundle on recorded data (adapt early, score later)")
    e.add_argument("--bundle", default=None, help="bundle file (default: the shipped one)")
    e.add_argument("--data", required=True)
    e.add_argument("--json", action="store_true", help="every score as JSON (keys: README, 'The learning stage')")
    e.add_argument("--key-file", default=None, help="require a valid HMAC with this key")
    e.add_argument("--airframe", default=None,
                   help="airframe file whose drift is the truth for the measurement floor (default: the autopilot's)")
    e.set_defaults(func=_evaluate)
    zen = argparse.ArgumentParser(add_help=False, parents=[timeout])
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
    mo.set_defaults(func=_model)
    le = sub.add_parser("learner", parents=[zen], help="ask the learner (status, retrain)")
    le.add_argument("action", choices=["status", "retrain"])
    le.add_argument("--iterations", type=int, default=None, help="retrain: DAIML iterations")
    le.set_defaults(func=_learner)
    ro = sub.add_parser("router", help="run a zenoh router (for a learner on another machine)")
    ro.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                    help="endpoint to listen on (repeatable; default tcp/0.0.0.0:7447)")
    ro.set_defaults(func=_router, own_signals=True)
