"""Benchmark of the learning stage: a campaign of about 30 000 samples, then DAIML training time."""
from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

from autopilot.learning.daiml import DaimlConfig

from ..learning.collect import collect
from ..learning.train import report_markdown, train

GOAL_TRAINING_S = 180.0
TARGET_SAMPLES = 30000
KEPT_FRACTION = 0.5     # samples near excitation steps are dropped: about half of the steps remain


def run(iterations: int = 6000) -> dict:
    minutes = TARGET_SAMPLES / 6 / KEPT_FRACTION * 0.01 / 60.0
    with tempfile.TemporaryDirectory() as tmp:
        data, bundle = Path(tmp) / "data", Path(tmp) / "m.morph"
        t0 = time.monotonic()
        meta = collect(data, minutes_per_span=minutes, seed=0, log=lambda s: None)
        collect_s = time.monotonic() - t0
        samples = sum(e["samples"] for e in meta["spans"].values())
        t0 = time.monotonic()
        report = train(data, bundle, DaimlConfig(iterations=iterations), log=lambda s: None)
        train_s = time.monotonic() - t0
    return {"benchmark": "learning", "date": time.strftime("%Y-%m-%d %H:%M:%S"), "cpus": os.cpu_count(),
            "samples": samples, "minutes_per_span": minutes, "collect_wall_s": collect_s,
            "train_wall_s": train_s, "daiml_and_classifier_s": report["training_seconds"],
            "iterations": iterations, "ms_per_iteration": 1000 * report["training_seconds"] / iterations,
            "goal_training_s": GOAL_TRAINING_S, "report": report}


def markdown(r: dict) -> str:
    lines = [f"Learning benchmark, {r['date']}, {r['cpus']} CPUs, one torch thread", "",
             "| measure | value |", "| --- | --- |",
             f"| campaign (6 spans x {r['minutes_per_span']:.2f} min simulated) | {r['samples']} samples "
             f"in {r['collect_wall_s']:.1f} s wall |",
             f"| DAIML ({r['iterations']} iterations) + classifier | {r['daiml_and_classifier_s']:.1f} s "
             f"(goal < {r['goal_training_s']:g} s; {r['ms_per_iteration']:.1f} ms per iteration, all included) |",
             f"| train command, wall (with scoring and the bundle) | {r['train_wall_s']:.1f} s |", "",
             "Held-out error of that model:", "", report_markdown(r["report"])]
    return "\n".join(lines)
