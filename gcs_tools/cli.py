"""``morph-gcs``: the command-line ground station and SITL tools."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from morph_core.airframe import load_airframe
from morph_core.errors import MorphError
from sitl_plant import DEFAULT_AIRFRAME, data_path


def _demo(args) -> int:
    from sitl_plant.recorder import load_truth_log

    from .launch import PlantProcess
    from .openloop import fly_open_loop, script_for_target
    from .plots import plot_flight
    from .simclient import SimClient

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / "openloop_truth.csv"
    airframe = load_airframe(data_path(DEFAULT_AIRFRAME))
    script = script_for_target(airframe, 40.0, 5000.0, 0.2)
    print(f"open-loop flight, {args.duration:g} s in lockstep: trim inputs for V = 40 m/s, h = 5000 m, "
          f"xi = 0.2 (elevator {script.elevator_rad:.4f} rad, throttle {script.throttle_pct:.2f} %), "
          "elevator doublet at 10 s, +10 % throttle 20-30 s, span to 0.6 at 35-50 s")
    with PlantProcess("--log", str(log_path)) as plant:
        print(f"plant: {plant.endpoint}")
        with SimClient.from_endpoint(plant.endpoint) as client:
            flight = fly_open_loop(client, script, args.duration)
        code, _ = plant.stop()
    if code != 0:
        print(f"morph-gcs: plant exited with code {code}", file=sys.stderr)
        return 1
    truth = load_truth_log(log_path)
    png = plot_flight(truth, out / "openloop.png", "open-loop response from the paper's x_n(0)")
    print(f"{'t (s)':>6} {'V (m/s)':>8} {'alpha':>7} {'theta':>7} {'q':>7} {'h (m)':>8} {'xi':>5}")
    for state, _cmd in flight[:: max(1, (len(flight) - 1) // 12)]:
        print(f"{state.time_us / 1e6:6.1f} {state.airspeed_m_s:8.2f} {state.alpha_rad:7.4f} "
              f"{state.theta_rad:7.4f} {state.q_rad_s:7.4f} {state.alt_m:8.1f} {state.actuators.span_ratio:5.2f}")
    print(f"wrote {log_path} ({len(truth['time_s'])} rows) and {png}")
    print("no controller flies here: the drift away from 40 m/s / 5000 m is the aircraft's own response")
    return 0


def _bench(args) -> int:
    if args.which == "plant":
        from . import bench_plant
        result = bench_plant.run(args.steps)
        bench_plant.write(result, args.json, args.markdown)
        print(bench_plant.markdown(result))
    return 0


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="morph-gcs", description=__doc__)
    sub = ap.add_subparsers(dest="command", required=True)
    d = sub.add_parser("demo", help="fly the plant open loop through the sim link and plot it")
    d.add_argument("--out", default="out/demo", help="output directory (default out/demo)")
    d.add_argument("--duration", type=float, default=60.0, help="simulated seconds (default 60)")
    b = sub.add_parser("bench", help="benchmarks, written as JSON and Markdown")
    b.add_argument("which", choices=["plant"], help="what to benchmark")
    b.add_argument("--json", type=Path, default=None, help="write the results as JSON here")
    b.add_argument("--markdown", type=Path, default=None, help="write a Markdown table here")
    b.add_argument("--steps", type=int, default=20000, help="steps per measurement (default 20000)")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        return {"demo": _demo, "bench": _bench}[args.command](args)
    except MorphError as exc:
        print(f"morph-gcs: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
