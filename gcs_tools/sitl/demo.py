"""The demos behind ``make demo``: a scripted mission in SITL, and the open-loop plant."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as M

from morph_core.airframe import load_airframe
from morph_core.mission_item import MissionItem
from morph_core.wire_units import deg_to_e7
from sitl_plant import DEFAULT_AIRFRAME, data_path
from sitl_plant.recorder import load_truth_log

from ..api import Sitl
from ..client.fly import mission_targets
from ..client.missionfile import save_mission
from ..client.tlog import load_tlog_series
from ..plots import plot_flight
from .launch import PlantProcess
from .openloop import fly_open_loop, script_for_target
from .simclient import SimClient

REL = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT


def demo_mission(home_lat_deg=47.397742, home_lon_deg=8.545594, home_alt_m=4990.0) -> list[MissionItem]:
    """From the paper's x_n(0): to 40 m/s and +10 m (its target), hold, then +5 m/s and +50 m."""
    items = [
        MissionItem(
            0,
            M.MAV_FRAME_GLOBAL_INT,
            M.MAV_CMD_NAV_WAYPOINT,
            x=deg_to_e7(home_lat_deg),
            y=deg_to_e7(home_lon_deg),
            z=home_alt_m,
        ),
        MissionItem(1, M.MAV_FRAME_MISSION, M.MAV_CMD_DO_CHANGE_SPEED, param1=0, param2=40.0, param3=-1),
        MissionItem(2, REL, M.MAV_CMD_NAV_WAYPOINT, z=10.0),
        MissionItem(3, M.MAV_FRAME_MISSION, M.MAV_CMD_NAV_LOITER_TIME, param1=20.0),
        MissionItem(4, M.MAV_FRAME_MISSION, M.MAV_CMD_DO_CHANGE_SPEED, param1=0, param2=45.0, param3=-1),
        MissionItem(5, REL, M.MAV_CMD_NAV_WAYPOINT, z=60.0),
        MissionItem(6, M.MAV_FRAME_MISSION, M.MAV_CMD_NAV_LOITER_TIME, param1=20.0),
    ]
    return items


def run_demo(out: Path) -> int:
    """The paper's scenario for every controller (table and plots), then a mission with the default one."""
    from autopilot.params import CONTROLLERS, SPECS

    from ..bench import paper as bench_paper

    out.mkdir(parents=True, exist_ok=True)
    default = CONTROLLERS[int(next(s for s in SPECS if s.name == "CTRL_TYPE").default)]
    print(
        "demo: the paper's scenario (x_n(0) = [35 m/s, 0.1968, 0.1729, 0, 4990 m] to 40 m/s, 5000 m, 60 s) "
        "for every controller, through the full MAVLink SITL in lockstep",
        flush=True,
    )
    paper = bench_paper.run("mavlink", "none", plots=out, log=lambda s: print(f"demo: {s}", flush=True))
    (out / "paper.json").write_text(json.dumps(paper, indent=2))
    print()
    print(bench_paper.markdown(paper))
    code = _fly_demo_mission(out, default)
    print(f"demo: wrote {', '.join(paper['plots'])} (every controller on one set of axes), {out / 'paper.json'}")
    return code


def _fly_demo_mission(out: Path, controller: str) -> int:
    truth_path, tlog_path = out / "mission_truth.csv", out / "mission.tlog"
    tlog_path.unlink(missing_ok=True)
    mission = demo_mission()
    save_mission(mission, out / "demo_mission.waypoints")
    print(f"demo: a mission with the default controller {controller}, from the paper's x_n(0)", flush=True)
    with Sitl(
        controller=controller, ground_stations=True, truth_log=truth_path, autopilot_args=["--tlog", str(tlog_path)]
    ) as sitl:
        print(f"demo: plant {sitl.plant.endpoint}; autopilot also on udpout 14550/14540 for QGC/MAVProxy", flush=True)
        summary = sitl.fly_mission(mission, timeout_s=300.0, log=lambda s: print(f"demo: {s}", flush=True))
    f = summary.final
    truth = load_truth_log(truth_path)
    # each figure on its own clock: the truth log's, and the vehicle's for what the ground station heard
    # (the same here, on a SITL that had not flown: fly's flight time counts from the first arming)
    end_s = float(truth["time_s"][-1])
    truth_marks = [(r["truth_time_s"], f"item {r['seq']}") for r in summary.reached if r["truth_time_s"] is not None]
    seen_marks = [(r["flight_time_s"], f"item {r['seq']}") for r in summary.reached]
    png1 = plot_flight(
        truth,
        out / "mission_truth.png",
        f"mission with {controller} (plant truth)",
        marks=truth_marks,
        targets=mission_targets(mission, summary.reached, mission[0].z, end_s=end_s),
    )
    png2 = plot_flight(
        load_tlog_series(tlog_path),
        out / "mission_tlog.png",
        f"mission with {controller} (as the ground station saw it)",
        marks=seen_marks,
        targets=mission_targets(mission, summary.reached, mission[0].z, end_s=end_s, clock="flight_time_s"),
    )
    (out / "mission_summary.json").write_text(json.dumps(summary.as_dict(), indent=2))
    print()
    print("| item | command | reached at: flight time (s) | truth time (s) |")
    print("| --- | --- | --- | --- |")
    for r in summary.reached:
        truth_t = f"{r['truth_time_s']:.1f}" if r["truth_time_s"] is not None else "-"
        print(f"| {r['seq']} | {r['command']} | {r['flight_time_s']:.1f} | {truth_t} |")
    print()
    print(
        f"final: airspeed {f['airspeed_m_s']:.2f} m/s (target {f['airspeed_target_m_s']:g}, "
        f"error {f['airspeed_error_m_s']:+.2f}), altitude {f['alt_m']:.1f} m "
        f"(target {f['alt_target_m']:g}, error {f['alt_error_m']:+.2f})"
    )
    print(f"demo: {len(truth['time_s']) - 1} physics steps; wrote {png1}, {png2}, {truth_path}, {tlog_path}")
    if summary.missing:
        print(
            f"demo: items not reached: {summary.missing}" + (f" ({summary.failure})" if summary.failure else ""),
            file=sys.stderr,
        )
        return 1
    return 0


def run_openloop(out: Path, duration_s: float) -> int:
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / "openloop_truth.csv"
    airframe = load_airframe(data_path(DEFAULT_AIRFRAME))
    script = script_for_target(airframe, 40.0, 5000.0, 0.2)
    print(
        f"open-loop flight, {duration_s:g} s in lockstep: trim inputs for V = 40 m/s, h = 5000 m, "
        f"xi = 0.2 (elevator {script.elevator_rad:.4f} rad, throttle {script.throttle_pct:.2f} %), "
        "elevator doublet at 10 s, +10 % throttle 20-30 s, span to 0.6 at 35-50 s"
    )
    with PlantProcess("--log", str(log_path)) as plant:
        with SimClient.from_endpoint(plant.endpoint) as client:
            flight = fly_open_loop(client, script, duration_s)
        code, _ = plant.stop()
    if code != 0:
        print(f"morph-gcs: plant exited with code {code}", file=sys.stderr)
        return 1
    truth = load_truth_log(log_path)
    png = plot_flight(truth, out / "openloop.png", "open-loop response from the paper's x_n(0)")
    print(f"{'t (s)':>6} {'V (m/s)':>8} {'alpha':>7} {'theta':>7} {'q':>7} {'h (m)':>8} {'xi':>5}")
    for state, _cmd in flight[:: max(1, (len(flight) - 1) // 12)]:
        print(
            f"{state.time_us / 1e6:6.1f} {state.airspeed_m_s:8.2f} {state.alpha_rad:7.4f} "
            f"{state.theta_rad:7.4f} {state.q_rad_s:7.4f} {state.alt_m:8.1f} {state.actuators.xi:5.2f}"
        )
    print(f"wrote {log_path} ({len(truth['time_s'])} rows) and {png}")
    print("no controller flies here: the drift away from 40 m/s / 5000 m is the aircraft's own response")
    return 0
