"""Benchmark of the whole SITL loop: control-step latency and lockstep speed with the autopilot."""
from __future__ import annotations

import json
import os
import platform
import tempfile
import time
from pathlib import Path

from .gcs_client import GcsClient
from .sitl import SitlStack

GOAL_REALTIME_FACTOR = 20.0


def run(sim_seconds: float = 60.0, controller: str = "lqr_fixed_span") -> dict:
    """Fly GUIDED from the paper's x_n(0) to its target for ``sim_seconds`` in lockstep."""
    with tempfile.TemporaryDirectory() as tmp:
        stats_path = Path(tmp) / "autopilot.json"
        with GcsClient("udpin:127.0.0.1:0") as g:
            with SitlStack(sim_port=0, default_gcs=False, gcs=[f"udpout:127.0.0.1:{g.local_port}"],
                           controller=controller, state_dir=Path(tmp) / "state",
                           plant_args=["--max-steps", str(int(round(sim_seconds * 100)))],
                           autopilot_args=["--stats-json", str(stats_path)]) as stack:
                g.wait_ready(10.0)
                g.set_mode("GUIDED")
                g.command(178, 0, 40.0)      # DO_CHANGE_SPEED to the paper's target
                g.command(186, 5000.0)       # DO_CHANGE_ALTITUDE
                t0 = time.monotonic()
                g.arm()
                while stack.plant.alive():   # the plant exits after --max-steps
                    g.recv(None, 0.05)
                wall = time.monotonic() - t0
                stack.autopilot.stop()
                hud = g.last.get("VFR_HUD")
        stats = json.loads(stats_path.read_text())
    lat = stats["latency"]
    return {
        "benchmark": "autopilot",
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
        "controller": controller,
        "sim_seconds": sim_seconds,
        "wall_seconds": wall,
        "realtime_factor": sim_seconds / wall,
        "goal_realtime_factor": GOAL_REALTIME_FACTOR,
        "control_steps": lat["steps"],
        "latency_us": {"median": lat["median_us"], "p99": lat["p99_us"], "max": lat["max_us"]},
        "final": {"airspeed_m_s": hud.airspeed if hud else None, "alt_m": hud.alt if hud else None},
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
