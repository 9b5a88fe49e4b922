"""``morph-gcs`` learning commands: collect, train, evaluate, and model, learner, router on zenoh."""

from __future__ import annotations

import argparse
import json
import signal
from pathlib import Path

from autopilot.learning.bundle import read_key
from morph_core import runfile
from morph_core.cliargs import (
    non_negative_float,
    non_negative_int,
    port_number,
    positive_float,
    positive_int,
    zenoh_endpoint,
)
from morph_core.errors import MorphError
from morph_core.extras import require_extra

DEFAULT_ZENOH = "tcp/127.0.0.1:7447"
DEFAULT_ROUTER_LISTEN = "tcp/127.0.0.1:7447"


def zenoh_target(args) -> tuple[list[str] | None, int]:
    """(endpoints, sysid) for the zenoh commands: ``--zenoh`` if given; else, with ``--zenoh-config``, None
    (the config's own endpoints); else the running SITL's; else the default.

    Without ``--sysid`` the vehicle is the running SITL's only one, else 1.
    """
    sysid = getattr(args, "sysid", None)
    if args.zenoh:
        return [args.zenoh], sysid or 1
    if getattr(args, "zenoh_config", None) is not None:
        return None, sysid or 1
    hit = runfile.find_vehicle(sysid)
    if hit is None:
        return [DEFAULT_ZENOH], sysid or 1
    run, vehicle = hit
    return ([run["router"]] if run.get("router") else list(vehicle.get("zenoh") or [DEFAULT_ZENOH])), vehicle["sysid"]


def _spans(text: str) -> list[float]:
    try:
        spans = [float(s) for s in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of spans like 0,0.2,0.4") from None
    if not spans or any(not 0.0 <= x <= 1.0 for x in spans):
        raise argparse.ArgumentTypeError(f"every span must be within 0 .. 1, got {text!r}")
    return spans


def _collect(args) -> int:
    from .collect import collect

    spans = args.spans
    from .plan import load_plan

    plan = load_plan(args.plan) if args.plan is not None else None  # a bad file: PlanError, one line
    meta = collect(
        Path(args.out), spans, args.minutes_per_span, args.seed, plant_airframe=args.plant_airframe, plan=plan
    )
    total = sum(e["samples"] for e in meta["spans"].values())
    print(f"dataset {args.out}: {total} samples at spans {', '.join(sorted(meta['spans']))}")
    return 0


def _train(args) -> int:
    require_extra("learning", "morph-gcs train")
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
    report = train(
        Path(args.data),
        Path(args.out),
        cfg,
        read_key(args.key_file),
        Path(args.report) if args.report else None,
        compare=args.compare,
        test_dir=Path(args.test_data) if args.test_data else None,
        reference=not args.no_reference,
    )
    print(report_markdown(report))
    print(
        f"wrote {args.out} (sha256 {report['bundle']['sha256'][:16]}...)"
        + (f" and the report in {args.report}" if args.report else "")
    )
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
    result["bundle"] = {
        "path": str(bundle),
        "sha256": model.digest,
        "learned_rows": list(model.learned_rows),
        "features": model.p,
        "span_map": model.span_map,
        "legacy_layout": model.legacy_layout,
    }
    result["measurement"] = {f"{d['xi']:g}": d["measurement"] for d in datasets}
    result["span_effect"] = span_effect(model, airframe)
    if args.json:
        print(json.dumps(result))
    else:
        from .train import COMPONENTS, _cases_table

        print(
            f"bundle {model.digest[:12]}: rows {', '.join(COMPONENTS[i] for i in model.learned_rows)} learned, "
            f"p = {model.p}; {result['protocol']}"
        )
        print(f"{'xi':>5} " + " ".join(f"{c:>8}" for c in COMPONENTS) + "  samples  xi_hat   (nRMSE, adapted)")
        for xi, s in result["spans"].items():
            print(
                f"{xi:>5} "
                + " ".join(f"{v:8.4f}" for v in s["nrmse"])
                + f"  {s['samples']:>7}  {s['span_estimate']['projection']:.4f}"
            )
        print("\n".join(_cases_table(result)))
    return 0


def _bus(args):
    """(bus, sysid): where ``morph-gcs`` joins zenoh (:func:`zenoh_target`), with the shared key (--key-file)."""
    from .bus_tools import Bus

    endpoints, sysid = zenoh_target(args)
    return Bus(tuple(endpoints) if endpoints is not None else None, args.zenoh_config, read_key(args.key_file)), sysid


def _sign(args) -> int:
    """Re-pack a bundle with the loop's HMAC (and a new revision): an initial model for a vehicle that
    requires the key, such as the shipped one."""
    from autopilot.learning.bundle import BundleError, pack_bundle, read_bundle
    from morph_core.atomic import write_atomic

    if args.bundle is None or args.out is None or args.key_file is None:
        raise MorphError("model sign needs BUNDLE, --out and --key-file")
    try:
        b = read_bundle(args.bundle.read_bytes())
    except OSError as exc:
        raise MorphError(f"cannot read {args.bundle}: {exc.strerror}") from None
    except BundleError as exc:
        raise MorphError(f"{args.bundle}: {exc}") from None
    blob = pack_bundle(b.meta, b.arrays, read_key(args.key_file))
    write_atomic(args.out, blob)
    signed = read_bundle(blob)
    print(f"wrote {args.out}: model {signed.digest[:12]}, revision {signed.revision}, signed")
    return 0


def _model(args) -> int:
    from . import bus_tools

    if args.action == "sign":
        return _sign(args)
    bus, sysid = _bus(args)
    if args.action == "current":
        info = bus_tools.model_current(bus, sysid, args.out, args.timeout)
        print(
            json.dumps(info, indent=2)
            if args.json
            else f"model {info['sha256'][:12]}: spans {', '.join(f'{x:g}' for x in info['spans'])}, "
            f"{info['bytes']} bytes" + (f", saved to {info['saved']}" if info["saved"] else "")
        )
        return 0
    if args.action == "push":
        if args.bundle is None:
            raise MorphError("model push needs BUNDLE")
        verdict = bus_tools.model_push(bus, sysid, args.bundle, args.timeout)
        print(
            json.dumps(verdict, indent=2)
            if args.json
            else f"{'accepted' if verdict['accepted'] else 'rejected'}: {verdict['reason']}"
        )
        return 0 if verdict["accepted"] else 1
    emit = (
        (lambda v: print(json.dumps(v), flush=True))
        if args.json
        else (
            lambda v: print(
                f"{v.get('digest', '')[:12] or '?':12}  {'accepted' if v['accepted'] else 'rejected'}: {v['reason']}",
                flush=True,
            )
        )
    )
    bus_tools.model_status(bus, sysid, args.seconds, emit)
    return 0


def _learner(args) -> int:
    from . import bus_tools

    bus, sysid = _bus(args)
    if args.action == "retrain":
        bus_tools.learner_retrain(bus, sysid, args.iterations, args.timeout)
        print("retrain requested; the new model arrives as a model update (watch: morph-gcs model status)")
        return 0
    status = bus_tools.learner_status(bus, sysid, args.timeout)
    if args.json:
        print(json.dumps(status, indent=2))
    else:
        print(
            f"learner for vehicle {sysid} on model {str(status['model'])[:12]}: {status['batches']} batches, "
            f"{status['adaptations']} adaptations, {status['retrains']} retrains, {status['published']} published"
        )
        buffered = status["buffered"] if isinstance(status["buffered"], dict) else {}
        print("buffered per span: " + ", ".join(f"{k}: {v}" for k, v in buffered.items()))
        if status.get("training"):
            print(f"training: {status['training']}")
        if status.get("last_error"):
            print(f"last error: {status['last_error']}")
    return 0


def _router(args) -> int:
    from . import bus_tools

    if args.generate:
        from .router_config import generate

        missing = [f"--{n}" for n in ("host", "cert", "key", "ca") if getattr(args, n) is None]
        if missing:
            raise MorphError(f"router --generate needs {', '.join(missing)}")
        written = generate(
            Path(args.generate),
            host=args.host,
            cert=Path(args.cert),
            key=Path(args.key),
            ca=Path(args.ca),
            port=args.port,
            listen=(args.listen or [None])[0],
        )
        for name, path in written.items():
            print(f"{name:>12}: {path}")
        print(
            f"run the router:  morph-gcs router --config {written['router']}\n"
            f"then each machine its own file (mode 0600, it holds a password): morph-autopilot --zenoh-config "
            f"autopilot.json5 --model-key-file KEY; morph-learner --zenoh-config learner.json5 --key-file KEY; "
            f"morph-gcs model|learner ... --zenoh-config gcs.json5 --key-file KEY"
        )
        return 0
    stop = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.append(1))
    listen = args.listen or ([] if args.config else [DEFAULT_ROUTER_LISTEN])
    bus_tools.run_router(listen, lambda: bool(stop), Path(args.config) if args.config else None)
    return 0


def add_commands(sub, zenoh_parent) -> None:
    """The learning subcommands; ``zenoh_parent`` is the parent parser of ``--timeout`` and ``--sysid``."""
    c = sub.add_parser("collect", help="fixed-span data flights in SITL, recorded as a dataset")
    c.add_argument("--out", required=True, metavar="DIR", help="dataset directory (resumable)")
    c.add_argument(
        "--minutes-per-span",
        type=positive_float,
        default=None,
        metavar="MIN",
        help="simulated minutes of flight per span (default: the plan's, 3 in the shipped one)",
    )
    c.add_argument(
        "--plan",
        type=Path,
        default=None,
        metavar="FILE",
        help="a campaign plan file: altitude bands, airspeed range, legs, excitation (default: the shipped "
        "gcs_tools/learning/data/campaign.toml; docs/learning.md)",
    )
    c.add_argument(
        "--spans",
        type=_spans,
        default=_spans("0,0.2,0.4,0.6,0.8,1.0"),
        metavar="LIST",
        help="comma-separated spans xi in 0..1 (default 0,0.2,0.4,0.6,0.8,1.0)",
    )
    c.add_argument("--seed", type=int, default=0, help="seed of the targets and the excitation (default 0)")
    c.add_argument(
        "--plant-airframe",
        type=Path,
        default=None,
        metavar="FILE",
        help="the plant flies this airframe file (e.g. from morph-gcs airframe perturb); the autopilot "
        "keeps its own (default: the plant's shipped file)",
    )
    c.set_defaults(func=_collect)
    t = sub.add_parser("train", help="DAIML + classifier on a dataset: a model bundle and a report")
    t.add_argument("--data", required=True, metavar="DIR", help="a dataset written by collect")
    t.add_argument("--out", required=True, metavar="BUNDLE", help="bundle file to write")
    t.add_argument("--report", default=None, metavar="DIR", help="directory for report.json, report.md, fit.png")
    t.add_argument(
        "--preset",
        default="dynamic",
        choices=["dynamic", "paper"],
        help="dynamic (default): learn V', alpha', q' with p features, theta' and h' from geometry; "
        "paper: the paper's network exactly, all five rows with p = 5",
    )
    t.add_argument("--features", type=positive_int, default=None, help="p, the feature width (default: the preset's)")
    t.add_argument(
        "--polish",
        type=non_negative_int,
        default=None,
        metavar="STEPS",
        help="full-batch L-BFGS steps after the meta-training (default: the preset's, 200 for dynamic)",
    )
    t.add_argument(
        "--iterations",
        type=positive_int,
        default=None,
        help="meta-iterations (default: the preset's, 3000 for dynamic, 6000 for paper)",
    )
    t.add_argument(
        "--classifier-iterations", type=non_negative_int, default=3000, help="span classifier iterations (default 3000)"
    )
    t.add_argument("--seed", type=int, default=0, help="torch and batch seed (default 0)")
    t.add_argument("--threads", type=positive_int, default=1, help="torch threads (default 1: fastest here)")
    t.add_argument(
        "--key-file", default=None, metavar="FILE", help="sign the bundle with this shared key (HMAC-SHA256)"
    )
    t.add_argument(
        "--compare",
        action="store_true",
        help="also train alpha = 0, a plain f(x) and an f(x, xi) network, scored the same way",
    )
    t.add_argument(
        "--test-data", default=None, metavar="DIR", help="a dataset of spans training never saw, scored in the report"
    )
    t.add_argument(
        "--no-reference",
        action="store_true",
        help="skip the reference f(x, xi) network (trained and shipped in the bundle for scoring only)",
    )
    t.set_defaults(func=_train)
    e = sub.add_parser("evaluate", help="score a bundle on recorded data (adapt early, score later)")
    e.add_argument("--bundle", default=None, metavar="BUNDLE", help="bundle file (default: the shipped one)")
    e.add_argument("--data", required=True, metavar="DIR", help="a dataset written by collect")
    e.add_argument(
        "--json",
        action="store_true",
        help="every score as JSON (keys: docs/learning-stage.md, 'Collecting data and training')",
    )
    e.add_argument("--key-file", default=None, metavar="FILE", help="require a valid HMAC with this key")
    e.add_argument(
        "--airframe",
        default=None,
        metavar="FILE",
        help="airframe file whose drift is the truth for the measurement floor (default: the autopilot's)",
    )
    e.set_defaults(func=_evaluate)
    zen = argparse.ArgumentParser(add_help=False, parents=[zenoh_parent])
    zen.add_argument(
        "--zenoh",
        default=None,
        type=zenoh_endpoint,
        metavar="ENDPOINT",
        help="the autopilot's zenoh endpoint or a router (default: what a running morph-gcs sitl "
        f"wrote in its run file, else {DEFAULT_ZENOH})",
    )
    zen.add_argument(
        "--zenoh-config",
        default=None,
        type=Path,
        metavar="FILE",
        help="zenoh session config (a secured router: morph-gcs router --generate writes gcs.json5); "
        "without --zenoh its endpoints are used and --sysid defaults to 1",
    )
    zen.add_argument(
        "--key-file",
        default=None,
        type=Path,
        metavar="FILE",
        help="the loop's shared key: take only verdicts signed with it, sign retrain requests; "
        "model sign: the key to sign with",
    )
    zen.add_argument("--json", action="store_true", help="print JSON")
    mo = sub.add_parser("model", parents=[zen], help="the vehicle's learned model over zenoh")
    mo.add_argument(
        "action",
        choices=["current", "push", "status", "sign"],
        help="current: show/save the flying model; push BUNDLE: offer an update and print the verdict; "
        "status: print verdicts as they come; sign BUNDLE --out FILE --key-file KEY: the same "
        "model with the loop's HMAC and a new revision",
    )
    mo.add_argument(
        "bundle",
        nargs="?",
        type=Path,
        default=None,
        metavar="BUNDLE",
        help="push: the model bundle (.morph) to offer; sign: the bundle to sign",
    )
    mo.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="PATH",
        help="current: save the bundle here; sign: write the signed bundle here",
    )
    mo.add_argument(
        "--seconds", type=non_negative_float, default=0.0, metavar="S", help="status: stop after this long (0: Ctrl-C)"
    )
    mo.set_defaults(func=_model)
    le = sub.add_parser("learner", parents=[zen], help="ask the learner (status, retrain)")
    le.add_argument(
        "action",
        choices=["status", "retrain"],
        help="status: what the learner holds for the vehicle; retrain: start a retrain now",
    )
    le.add_argument("--iterations", type=positive_int, default=None, help="retrain: DAIML iterations")
    le.set_defaults(func=_learner)
    ro = sub.add_parser(
        "router", help="run a zenoh router (for a learner on another machine, or a fleet), plain or secured"
    )
    ro.add_argument(
        "--listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        type=zenoh_endpoint,
        help=f"endpoint to listen on (repeatable; default {DEFAULT_ROUTER_LISTEN}, or the config's; "
        "tcp/0.0.0.0:7447 serves every interface, to anyone who reaches it)",
    )
    ro.add_argument(
        "--config",
        default=None,
        type=Path,
        metavar="FILE",
        help="run with this router config (TLS, users, access control: from --generate)",
    )
    ro.add_argument(
        "--generate",
        default=None,
        type=Path,
        metavar="DIR",
        help="write a secured router's config and one client config per role into DIR, then exit",
    )
    ro.add_argument(
        "--host",
        default=None,
        metavar="HOST",
        help="generate: the router's host name or address, as the other machines reach it and its certificate names it",
    )
    ro.add_argument("--port", type=port_number, default=7447, metavar="PORT", help="generate: TLS port (default 7447)")
    ro.add_argument(
        "--cert",
        default=None,
        type=Path,
        metavar="FILE",
        help="generate: the router's certificate (PEM, signed by --ca)",
    )
    ro.add_argument("--key", default=None, type=Path, metavar="FILE", help="generate: the router's private key (PEM)")
    ro.add_argument(
        "--ca",
        default=None,
        type=Path,
        metavar="FILE",
        help="generate: the CA certificate the clients check the router with",
    )
    ro.set_defaults(func=_router, own_signals=True)
