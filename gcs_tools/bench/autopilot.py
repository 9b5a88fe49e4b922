"""Benchmark of the whole SITL loop: control-step latency and lockstep speed with the autopilot."""
from __future__ import annotations

import os
import platform
import time

from .paper import fly_mavlink

GOAL_REALTIME_FACTOR = 20.0


def run(sim_seconds: float = 60.0, controller: str = "lqr_fixed_span") -> dict:
    """Fly GUIDED from the paper's x_n(0) to its target for ``sim_seconds`` in lockstep."""
    r = fly_mavlink(controller, "none", sim_seconds)
    lat = r["latency_us"]
    cols = r["columns"]
    return {
        "benchmark": "autopilot",
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
        "controller": controller,
        "sim_seconds": sim_seconds,
        "wall_seconds": r["wall_s"],
        "realtime_factor": r["realtime_factor"],
        "goal_realtime_factor": GOAL_REALTIME_FACTOR,
        "control_steps": lat["steps"],
        "latency_us": {"median": lat["median_us"], "p99": lat["p99_us"], "max": lat["max_us"]},
        "final": {"airspeed_m_s": float(cols["V_m_s"][-1]), "alt_m": float(cols["alt_m"][-1])},
    }


def markdown(r: dict) -> str:
    lat = r["latency_us"]
    return "\n".join([
        f"Whole-loop benchmark ({r['controller']}), {r['date']}, {r['machine']['cpus']} CPUs",
        "",
        "| measure | value |",
        "| --- | --- |",
        f"| lockstep speed, plant + autopilot | {r['realtime_factor']:.1f}x real time "
        f"({r['sim_seconds']:g} s simulated in {r['wall_seconds']:.2f} s; goal >= {r['goal_realtime_factor']:g}x) |",
        f"| control step, state in to command out: median | {lat['median']:.1f} us |",
        f"| control step: p99 | {lat['p99']:.1f} us |",
        f"| control step: max | {lat['max']:.1f} us |",
        f"| control steps measured | {r['control_steps']} |",
        "",
    ])
