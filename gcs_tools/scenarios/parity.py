"""The same cells flown in process and through the full MAVLink SITL: how far apart their J are.

The only difference between the two flights is what the vehicle reads: through MAVLink its sensors are
the sim link's (1 cm/s airspeed, 1 mm altitude, float32 angles and actuator positions), in process
the plant's floats. ``morph-gcs scenario parity`` writes this table with its date and machine.
"""

from __future__ import annotations

import math
import os
import platform
import time

from .flight import fly

GOAL_PCT = 0.5


def run(scenarios, controllers, seed: int = 0, log=lambda line: None) -> dict:
    """Every (scenario, controller) flown both ways with ``seed``; J, J_total and failure of each."""
    cells = []
    for s in scenarios:
        for c in controllers:
            a = fly(s, c, seed)
            b = fly(s, c, seed, through="mavlink")
            ja, jb = a.metrics["J"], b.metrics["J"]
            diff = 100.0 * (jb - ja) / ja if ja and math.isfinite(ja) and math.isfinite(jb) else math.nan
            cells.append(
                {
                    "scenario": s.name,
                    "class": s.scenario_class,
                    "controller": c,
                    "seed": seed,
                    "J_inprocess": ja,
                    "J_mavlink": jb,
                    "J_diff_pct": diff,
                    "J_total_inprocess": a.metrics["J_total"],
                    "J_total_mavlink": b.metrics["J_total"],
                    "failed_inprocess": a.metrics["failure_reason"],
                    "failed_mavlink": b.metrics["failure_reason"],
                    "wall_inprocess_s": a.wall_s,
                    "wall_mavlink_s": b.wall_s,
                }
            )
            log(f"{s.name} {c}: J {ja:.6g} in process, {jb:.6g} through MAVLink ({diff:+.4f} %)")
    finite = [abs(c["J_diff_pct"]) for c in cells if math.isfinite(c["J_diff_pct"])]
    return {
        "benchmark": "scenario parity",
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "node": platform.machine(),
            "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
        },
        "goal_pct": GOAL_PCT,
        "cells": cells,
        "max_abs_diff_pct": max(finite) if finite else math.nan,
        "within_goal": sum(d <= GOAL_PCT for d in finite),
        "compared": len(finite),
    }


def markdown(r: dict) -> str:
    lines = [
        f"J in process and through MAVLink, {r['date']}, {r['machine']['cpus']} CPUs, seed "
        f"{r['cells'][0]['seed'] if r['cells'] else '-'}: {r['within_goal']} of {r['compared']} cells within "
        f"{r['goal_pct']:g} % (largest difference {r['max_abs_diff_pct']:.4f} %)",
        "",
        "| scenario | controller | J in process | J through MAVLink | difference | failure (in process / MAVLink) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for c in r["cells"]:
        fail = " / ".join(f or "-" for f in (c["failed_inprocess"], c["failed_mavlink"]))
        lines.append(
            f"| {c['scenario']} | {c['controller']} | {c['J_inprocess']:.6g} | {c['J_mavlink']:.6g} "
            f"| {c['J_diff_pct']:+.4f} % | {fail} |"
        )
    return "\n".join(lines) + "\n"
