"""Fly a shipped scenario in process (no sockets) with any controller spec, through the vehicle's own pipeline.

    python examples/fly_in_process.py                       # the example controller and lqr_span_input
    python examples/fly_in_process.py --controller examples/pid_controller.py:CascadedPd --seconds 30
    python examples/fly_in_process.py --scenario gust-vertical --controller sdre_coop

Each controller is resolved and built through the registry exactly as ``morph-autopilot --controller`` does,
and flown by :func:`gcs_tools.scenarios.fly`: the truth plant and the vehicle's step pipeline (modes, the
scenario's targets as a timed mission, reference stage, controller, saturation) in one process. The numbers
are the one metric extractor's (docs/metrics.md), the same a campaign and ``bench paper`` report.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import replace
from pathlib import Path

from autopilot.controllers import controller_spec
from gcs_tools.scenarios import fly, load_scenario

HERE = Path(__file__).resolve().parent


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--controller",
        action="append",
        type=controller_spec,
        metavar="SPEC",
        help="a controller spec (repeatable; default: the example controller and lqr_span_input)",
    )
    ap.add_argument("--scenario", default="paper", help="a shipped scenario name or a scenario file (default paper)")
    ap.add_argument("--seconds", type=float, default=None, help="simulated seconds (default: the scenario's)")
    ap.add_argument("--seed", type=int, default=0, help="the flight's seed (plant noise, turbulence; default 0)")
    args = ap.parse_args(argv)
    scenario = load_scenario(args.scenario)
    if args.seconds is not None:
        scenario = replace(scenario, duration_s=args.seconds)
    specs = args.controller or [f"{HERE / 'pid_controller.py'}:CascadedPd", "lqr_span_input"]
    print(f"{scenario.name}, {scenario.duration_s:g} s, seed {args.seed}")
    print("| controller | J | final V error (m/s) | final h error (m) | settle (s) | failed |")
    print("| --- | --- | --- | --- | --- | --- |")
    for spec in specs:
        r = fly(scenario, spec, args.seed)
        m, name = r.metrics, (r.stats or {}).get("controller", spec)
        settle = "never" if math.isnan(m["settle_time_s"]) else f"{m['settle_time_s']:.1f}"
        print(
            f"| {name} | {m['J']:.0f} | {m['final_airspeed_error_m_s']:+.3f} | {m['final_alt_error_m']:+.2f} "
            f"| {settle} | {m['failure_reason'] or 'no'} |",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
