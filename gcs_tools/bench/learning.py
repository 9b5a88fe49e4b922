"""Benchmark of the learning stage, against the goals.

A campaign of the paper's data budget (6 spans x 5 min, the shipped model's: same seed, so the
same model) and fresh flights at spans training never saw (5 x 2 min, seed 1); the model's
scores on both; and the training time on 30 000 samples of that campaign (the time goal's size;
DAIML's cost is set by its batch sizes, so the full campaign trains in about the same time).
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np

from autopilot.learning.daiml import DaimlConfig, train_daiml
from autopilot.learning.dataset import load_dataset
from autopilot.learning.evaluate import hold_out, spread

from ..learning.collect import DEFAULT_SPANS, collect
from ..learning.train import report_markdown, train

GOAL_TRAINING_S = 180.0
GOAL_TRAINED_NRMSE = 0.02  # adapted, held out, V' alpha' q', trained spans (data: 6 spans x 5 min)
GOAL_UNSEEN_NRMSE = 0.03  # the same at unseen spans
GOAL_SPAN_ERROR = 0.02  # |xi_hat - xi| at unseen spans
GOAL_SPAN_EFFECT = 0.10  # relative error per nonzero entry of B_xi at the paper's trim
TIMED_SAMPLES = 30000
MINUTES_PER_SPAN = 5.0
UNSEEN_SPANS = (0.1, 0.3, 0.5, 0.7, 0.9)
UNSEEN_MINUTES = 2.0


def timed_training(data: Path, config: DaimlConfig, samples: int | None = None) -> dict:
    """DAIML + classifier on ``samples`` (default TIMED_SAMPLES) of the campaign's training part,
    spread evenly over each span."""
    samples = TIMED_SAMPLES if samples is None else samples
    parts = [hold_out(d)[0] for d in load_dataset(data)]
    per_span = samples // len(parts)
    subsets = [
        {
            k: (v[spread(len(d["t"]), per_span)] if isinstance(v, np.ndarray) and len(v) == len(d["t"]) else v)
            for k, v in d.items()
        }
        for d in parts
    ]
    result = train_daiml(subsets, config)
    return {
        "samples": int(sum(len(d["t"]) for d in subsets)),
        "seconds": result.seconds,
        "phase_seconds": result.phase_seconds,
    }


def run(iterations: int | None = None) -> dict:
    config = DaimlConfig() if iterations is None else DaimlConfig(iterations=iterations)
    with tempfile.TemporaryDirectory() as tmp:
        data, unseen, bundle = Path(tmp) / "data", Path(tmp) / "unseen", Path(tmp) / "m.morph"
        t0 = time.monotonic()
        meta = collect(data, DEFAULT_SPANS, minutes_per_span=MINUTES_PER_SPAN, seed=0, log=lambda s: None)
        collect_s = time.monotonic() - t0
        collect(unseen, spans=UNSEEN_SPANS, minutes_per_span=UNSEEN_MINUTES, seed=1, log=lambda s: None)
        samples = sum(e["samples"] for e in meta["spans"].values())
        t0 = time.monotonic()
        report = train(data, bundle, config, log=lambda s: None, test_dir=unseen)
        train_s = time.monotonic() - t0
        timed = timed_training(data, config)
    return {
        "benchmark": "learning",
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "cpus": os.cpu_count(),
        "samples": samples,
        "minutes_per_span": MINUTES_PER_SPAN,
        "collect_wall_s": collect_s,
        "train_wall_s": train_s,
        "daiml_and_classifier_s": report["training_seconds"],
        "reference_s": report["reference_seconds"],
        "phase_seconds": report["phase_seconds"],
        "timed": timed,
        "iterations": config.iterations,
        "polish_iterations": config.polish_iterations,
        "goal_training_s": GOAL_TRAINING_S,
        "goals": goals(report, timed),
        "report": report,
    }


def goals(report: dict, timed: dict) -> dict:
    """Each goal of the learning stage: the measured value, the bound, and whether it is met."""
    held, unseen = report["held_out"]["summary"], report.get("unseen_spans", {}).get("summary")
    rel = [abs(v) for v in report["span_effect"]["relative_error"] if v is not None]
    wrong_sign = any(
        l * t < 0 for l, t in zip(report["span_effect"]["learned"], report["span_effect"]["airframe"]) if abs(t) > 1e-9
    )
    out = {
        "training_s_on_30000_samples": (timed["seconds"], GOAL_TRAINING_S),
        "trained_adapted_nrmse_max": (held["adapted"]["max"], GOAL_TRAINED_NRMSE),
        "span_effect_relative_error_max": (max(rel) if rel and not wrong_sign else float("inf"), GOAL_SPAN_EFFECT),
    }
    if unseen:
        out["unseen_adapted_nrmse_max"] = (unseen["adapted"]["max"], GOAL_UNSEEN_NRMSE)
        out["unseen_span_error_max"] = (unseen["span_error_max"]["projection"], GOAL_SPAN_ERROR)
    return {k: {"value": v, "goal": g, "met": bool(v <= g)} for k, (v, g) in out.items()}


def markdown(r: dict) -> str:
    lines = [
        f"Learning benchmark, {r['date']}, {r['cpus']} CPUs, one torch thread",
        "",
        "| measure | value |",
        "| --- | --- |",
        f"| campaign (6 spans x {r['minutes_per_span']:g} min simulated) | {r['samples']} samples "
        f"in {r['collect_wall_s']:.1f} s wall |",
        f"| DAIML ({r['iterations']} meta-iterations, {r['polish_iterations']} L-BFGS steps) + classifier, "
        f"{r['timed']['samples']} samples | {r['timed']['seconds']:.1f} s (goal < {r['goal_training_s']:g} s): "
        + ", ".join(f"{k.replace('_', ' ')} {v:.1f} s" for k, v in r["timed"]["phase_seconds"].items())
        + " |",
        f"| the same on the whole campaign's training part | {r['daiml_and_classifier_s']:.1f} s: "
        + ", ".join(f"{k.replace('_', ' ')} {v:.1f} s" for k, v in r["phase_seconds"].items())
        + " |",
        f"| reference network f(x, xi) | {r['reference_s'] or 0:.1f} s |",
        f"| train command, wall (with scoring and the bundle) | {r['train_wall_s']:.1f} s |",
        "",
        "| goal | measured | bound | met |",
        "| --- | --- | --- | --- |",
    ]
    lines += [
        f"| {k} | {g['value']:.4g} | {g['goal']:g} | {'yes' if g['met'] else 'no'} |" for k, g in r["goals"].items()
    ]
    lines += [
        "",
        f"Unseen spans: {', '.join(f'{x:g}' for x in UNSEEN_SPANS)}, {UNSEEN_MINUTES:g} min each, "
        "seed 1. The timings move with the machine's load: compare rows of one run.",
        "",
        "Scores of that model:",
        "",
        report_markdown(r["report"]),
    ]
    return "\n".join(lines)
