"""Benchmark of the learning stage: a campaign of about 30 000 samples, DAIML training time, and the
model's scores on held-out flights at the trained spans and on fresh flights at spans training never saw."""
from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

from autopilot.learning.daiml import DaimlConfig

from ..learning.collect import collect
from ..learning.train import report_markdown, train

GOAL_TRAINING_S = 180.0
GOAL_TRAINED_NRMSE = 0.02      # adapted, held out, V' alpha' q', trained spans (data: 6 spans x 5 min)
GOAL_UNSEEN_NRMSE = 0.03       # the same at unseen spans
GOAL_SPAN_ERROR = 0.02         # |xi_hat - xi| at unseen spans
GOAL_SPAN_EFFECT = 0.10        # relative error per nonzero entry of B_xi at the paper's trim
TARGET_SAMPLES = 30000
KEPT_FRACTION = 0.5     # samples near excitation steps are dropped: about half of the steps remain
UNSEEN_SPANS = (0.1, 0.3, 0.5, 0.7, 0.9)
UNSEEN_MINUTES = 1.0


def run(iterations: int | None = None) -> dict:
    minutes = TARGET_SAMPLES / 6 / KEPT_FRACTION * 0.01 / 60.0
    with tempfile.TemporaryDirectory() as tmp:
        data, unseen, bundle = Path(tmp) / "data", Path(tmp) / "unseen", Path(tmp) / "m.morph"
        t0 = time.monotonic()
        meta = collect(data, minutes_per_span=minutes, seed=0, log=lambda s: None)
        collect_s = time.monotonic() - t0
        collect(unseen, spans=UNSEEN_SPANS, minutes_per_span=UNSEEN_MINUTES, seed=1, log=lambda s: None)
        samples = sum(e["samples"] for e in meta["spans"].values())
        t0 = time.monotonic()
        config = DaimlConfig() if iterations is None else DaimlConfig(iterations=iterations)
        report = train(data, bundle, config, log=lambda s: None, test_dir=unseen)
        train_s = time.monotonic() - t0
    return {"benchmark": "learning", "date": time.strftime("%Y-%m-%d %H:%M:%S"), "cpus": os.cpu_count(),
            "samples": samples, "minutes_per_span": minutes, "collect_wall_s": collect_s,
            "train_wall_s": train_s, "daiml_and_classifier_s": report["training_seconds"],
            "reference_s": report["reference_seconds"], "phase_seconds": report["phase_seconds"],
            "iterations": config.iterations, "polish_iterations": config.polish_iterations,
            "goal_training_s": GOAL_TRAINING_S, "goals": goals(report), "report": report}


def goals(report: dict) -> dict:
    """Each goal of the learning stage: the measured value, the bound, and whether it is met."""
    held, unseen = report["held_out"]["summary"], report.get("unseen_spans", {}).get("summary")
    rel = [abs(v) for v in report["span_effect"]["relative_error"] if v is not None]
    wrong_sign = any(l * t < 0 for l, t in zip(report["span_effect"]["learned"], report["span_effect"]["airframe"])
                     if abs(t) > 1e-9)
    out = {"training_s": (report["training_seconds"], GOAL_TRAINING_S),
           "trained_adapted_nrmse_max": (held["adapted"]["max"], GOAL_TRAINED_NRMSE),
           "span_effect_relative_error_max": (max(rel) if rel and not wrong_sign else float("inf"), GOAL_SPAN_EFFECT)}
    if unseen:
        out["unseen_adapted_nrmse_max"] = (unseen["adapted"]["max"], GOAL_UNSEEN_NRMSE)
        out["unseen_span_error_max"] = (unseen["span_error_max"]["projection"], GOAL_SPAN_ERROR)
    return {k: {"value": v, "goal": g, "met": bool(v <= g)} for k, (v, g) in out.items()}


def markdown(r: dict) -> str:
    lines = [f"Learning benchmark, {r['date']}, {r['cpus']} CPUs, one torch thread", "",
             "| measure | value |", "| --- | --- |",
             f"| campaign (6 spans x {r['minutes_per_span']:.2f} min simulated) | {r['samples']} samples "
             f"in {r['collect_wall_s']:.1f} s wall |",
             f"| DAIML ({r['iterations']} meta-iterations, {r['polish_iterations']} L-BFGS steps) + classifier | "
             f"{r['daiml_and_classifier_s']:.1f} s (goal < {r['goal_training_s']:g} s): "
             + ", ".join(f"{k.replace('_', ' ')} {v:.1f} s" for k, v in r["phase_seconds"].items()) + " |",
             f"| reference network f(x, xi) | {r['reference_s'] or 0:.1f} s |",
             f"| train command, wall (with scoring and the bundle) | {r['train_wall_s']:.1f} s |", "",
             "| goal | measured | bound | met |", "| --- | --- | --- | --- |"]
    lines += [f"| {k} | {g['value']:.4g} | {g['goal']:g} | {'yes' if g['met'] else 'no'} |"
              for k, g in r["goals"].items()]
    lines += ["", f"This campaign is a third of the data budget the accuracy goals assume (6 spans x 5 min); "
                  f"unseen spans: {', '.join(f'{x:g}' for x in UNSEEN_SPANS)}, {UNSEEN_MINUTES:g} min each, seed 1.",
              "", "Scores of that model:", "", report_markdown(r["report"])]
    return "\n".join(lines)
