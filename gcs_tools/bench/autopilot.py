"""Benchmark of the control path: in process (plant + controller, no sockets) and the whole SITL in lockstep.

Every number is measured beside the old path in the same run: ``compiled`` is the default
(numba kernels, the precompiled sim-link codec, the identity HEARTBEAT only where needed),
``numpy`` is the same code with ``MORPH_COMPILED=0`` (numpy kernels, pymavlink's codec, the
identity on every step), which is what the product did before the fast path.

In process, the lean loop of :func:`lean_flight` per step: the controller's ``command`` on
the plant's sensed state (truth plus sensor noise, as ``Plant.sample()`` reports it, without
building a SimState), its ``refresh`` (what the vehicle runs once the command is out: the
game's pipelined solve, the ADP's learning), the vehicle's saturation (its default limits),
``set_demand`` and ``step`` of the plant. Real-time factors are simulated seconds per wall
second, and per CPU second of the process (less sensitive to other load on the machine).
The controller's set-up (trims, gains, the ADP's pre-convergence) is outside the timing.
"""

from __future__ import annotations

import os
import platform
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

from morph_core import kernels
from morph_core.environment import environment

from .paper import DT_S, TARGET, fly_mavlink, noise_file, row_setup

GOAL_REALTIME_FACTOR = 20.0
IN_PROCESS_ROWS = ("lqr_fixed_span", "lqr_span_input", "lqr_learned", "adp", "csdre_manifold")
IN_PROCESS_GOALS = {
    "lqr_fixed_span": 1000.0,
    "lqr_span_input": 1000.0,
    "lqr_learned": 1000.0,
    "adp": 1000.0,
    "csdre_manifold": 300.0,
}
LOCKSTEP_RUNS = (("lqr_fixed_span", "none", 80.0), ("csdre_manifold", "paper", 50.0))
# the plant's own work per step, as its link statistics time it (the truth log's rows after the state is out)
PLANT_PARTS = ("parse", "physics", "encode", "send", "log")
PATHS = ("numpy", "compiled")
# lockstep also flies the compiled path with both processes sleeping at once in their waits
# (--spin-us 0), beside the default that polls first (morph_core.spinwait); the numpy path sleeps, as before
SLEEPING = "compiled, sleeping"
LOCKSTEP_PATHS = (("numpy", 0), (SLEEPING, 0), ("compiled", None))


@contextmanager
def _path(name: str):
    """Objects built and processes started inside take the given path (MORPH_COMPILED)."""
    with environment({kernels.ENV_VAR: "1" if name == "compiled" else "0"}), kernels.forced(name == "compiled"):
        yield


def _parts(row: str, noise: str, seed: int):
    from autopilot import DEFAULT_AIRFRAME as AUTOPILOT_AIRFRAME
    from autopilot import data_path as autopilot_data
    from autopilot.learning.defaults import default_bundle_path
    from autopilot.learning.model import LearnedModel
    from autopilot.params import CONTROLLERS, ParamStore
    from autopilot.trim_cache import TrimCache
    from autopilot.vehicle import build_controller
    from morph_core.airframe import load_airframe
    from sitl_plant import DEFAULT_AIRFRAME as PLANT_AIRFRAME
    from sitl_plant import data_path as plant_data
    from sitl_plant.plant import Plant
    from sitl_plant.settings import load_settings

    plant = Plant(load_airframe(plant_data(PLANT_AIRFRAME)), load_settings(noise_file(noise)).with_changes(seed=seed))
    controller, extra = row_setup(row)
    with tempfile.TemporaryDirectory() as tmp:
        params = ParamStore(Path(tmp) / "params.json")
        params.set("CTRL_TYPE", CONTROLLERS.index(controller))
        for item in extra:
            name, value = item.split("=")
            params.set(name, float(value))
        ctl = build_controller(
            params,
            TrimCache(load_airframe(autopilot_data(AUTOPILOT_AIRFRAME))),
            LearnedModel.from_file(default_bundle_path()),
        )
        limits = (params.get("ELEV_LIMIT"), params.get("THR_MIN"), params.get("THR_MAX"))
    ctl.set_target(TARGET)
    return plant, ctl, limits


def lean_flight(row: str, noise: str = "none", seconds: float = 60.0, seed: int = 0) -> dict:
    """The in-process lean loop (module docstring) for ``seconds``; timings and the final state."""
    import math

    from morph_core.simlink import actuator_command

    plant, ctl, (elev, thr_min, thr_max) = _parts(row, noise, seed)
    refresh, command, step, set_demand = ctl.refresh, ctl.command, plant.step, plant.set_demand
    steps = int(round(seconds / plant.settings.step_s))
    isfinite = math.isfinite
    wall0, cpu0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        x = plant.sensed_state()
        c = command(x)
        refresh()
        # the vehicle's saturate(): non-finite channels to their safe values, then the limits
        e = c.elevator_rad if isfinite(c.elevator_rad) else 0.0
        t = c.throttle_pct if isfinite(c.throttle_pct) else thr_min
        s = c.xi if isfinite(c.xi) else 0.2
        set_demand(actuator_command(min(elev, max(-elev, e)), min(thr_max, max(thr_min, t)), min(1.0, max(0.0, s))))
        step()
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    sim = steps * plant.settings.step_s
    return {
        "row": row,
        "noise": noise,
        "seconds": sim,
        "steps": steps,
        "wall_s": wall,
        "cpu_s": cpu,
        "realtime_factor": sim / wall,
        "realtime_factor_cpu": sim / cpu,
        "us_per_step": 1e6 * wall / steps,
        "final_state": list(plant.state),
    }


def in_process(seconds: float = 60.0, rows=IN_PROCESS_ROWS) -> list[dict]:
    """Every row on both paths, one after the other, after one short warm flight per path (the
    kernels are loaded from their cache on first use; that load is the start-up, not the flight)."""
    out = []
    for name in PATHS:
        with _path(name):
            for row in rows:
                lean_flight(row, seconds=1.0)
    for row in rows:
        for name in PATHS:
            with _path(name):
                r = lean_flight(row, seconds=seconds)
            out.append({"path": name, **r, "goal_realtime_factor": IN_PROCESS_GOALS.get(row)})
    return out


def plant_step_rate(steps: int = 20000) -> list[dict]:
    """The plant's physics step alone (noise on), per path."""
    from morph_core.simlink import ActuatorCommand

    out = []
    for name in PATHS:
        with _path(name):
            plant, _, _ = _parts("lqr_fixed_span", "paper", 0)
        plant.set_demand(ActuatorCommand(-0.289, 42.62, 0.2))
        for _ in range(100):
            plant.step()
        wall0, cpu0 = time.perf_counter(), time.process_time()
        for _ in range(steps):
            plant.step()
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
        sim = steps * plant.settings.step_s
        out.append(
            {
                "path": name,
                "steps": steps,
                "us_per_step": 1e6 * wall / steps,
                "realtime_factor": sim / wall,
                "realtime_factor_cpu": sim / cpu,
                "goal_realtime_factor": 5000.0,
            }
        )
    return out


def lockstep(seconds: float = 60.0, runs=LOCKSTEP_RUNS) -> list[dict]:
    """The whole SITL in lockstep (plant and autopilot processes, MAVLink), per path; with the
    plant's own per-step breakdown and the autopilot's state-in to command-out latency."""
    out = []
    for row, noise, goal in runs:
        for name, spin_us in LOCKSTEP_PATHS:
            with _path("numpy" if name == "numpy" else "compiled"):
                r = fly_mavlink(row, noise, seconds, spin_us=spin_us)
            lat = r["latency_us"]
            link = (r.get("plant_stats") or {}).get("link") or {}
            steps = max(link.get("steps_sent", 0), 1)
            end_to_end = 1e6 * r["wall_s"] / max(lat.get("steps", 1), 1)
            # the loop's pace: the plant's wall per step between its first and last sampled step, without
            # the flight's start (arming, the first step's trims) and the plant's exit (end to end has them)
            loop = (link.get("cpu") or {}).get("wall_us_per_step") or end_to_end
            plant_us = {k: 1e6 * link[f"{k}_s"] / steps for k in PLANT_PARTS if f"{k}_s" in link}
            out.append(
                {
                    "path": name,
                    "row": row,
                    "noise": noise,
                    "seconds": seconds,
                    "wall_s": r["wall_s"],
                    "realtime_factor": 1e6 * DT_S / loop,
                    "realtime_factor_end_to_end": r["realtime_factor"],
                    "goal_realtime_factor": goal,
                    "round_trip_us": loop,
                    "end_to_end_us_per_step": end_to_end,
                    "plant_us": plant_us,
                    "autopilot_state_to_command_us": {"median": lat.get("median_us"), "p99": lat.get("p99_us")},
                    "cpu_us_per_step": {
                        "plant": (link.get("cpu") or {}).get("us_per_step"),
                        "autopilot": (r.get("loop_cpu") or {}).get("us_per_step"),
                    },
                    "identity_states": link.get("identity_states"),
                    "spin": {"plant": (r.get("plant_stats") or {}).get("spin"), "autopilot": r.get("spin")},
                    "steps": lat.get("steps"),
                }
            )
    return out


def run(sim_seconds: float = 60.0, controller: str = "lqr_fixed_span") -> dict:
    """In process (every row, both paths) and in lockstep (the goal rows, both paths)."""
    flight = lockstep(sim_seconds)
    ours = (
        next(r for r in flight if r["path"] == "compiled" and r["row"] == controller)
        if any(r["row"] == controller for r in flight)
        else flight[-1]
    )
    return {
        "benchmark": "autopilot",
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "platform": platform.platform(),
            "load_average": list(os.getloadavg()),
            "blas_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
        },
        "controller": ours["row"],
        "sim_seconds": sim_seconds,
        "wall_seconds": ours["wall_s"],
        "realtime_factor": ours["realtime_factor"],
        "realtime_factor_end_to_end": ours["realtime_factor_end_to_end"],
        "goal_realtime_factor": GOAL_REALTIME_FACTOR,
        "latency_us": ours["autopilot_state_to_command_us"],
        "plant_step": plant_step_rate(),
        "in_process": in_process(sim_seconds),
        "lockstep": flight,
    }


def _ratio(rows, key, row, field="realtime_factor"):
    by = {r["path"]: r[field] for r in rows if r.get(key) == row}
    return by.get("compiled", float("nan")) / by.get("numpy", float("nan")) if by.get("numpy") else float("nan")


def markdown(r: dict) -> str:
    m = r["machine"]
    lines = [
        f"Control-path benchmark, {r['date']}, {m['cpus']} CPUs, Python {m['python']}, load average "
        f"{m['load_average'][0]:.1f} (ratios are from one run; wall-clock factors move with the load, CPU-time "
        f"ones less)",
        "",
        "| what | path | x real time (wall) | x real time (CPU) | us per step | goal | compiled / numpy |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    ps = r["plant_step"]
    for p in ps:
        lines.append(
            f"| plant step | {p['path']} | {p['realtime_factor']:.0f} | {p['realtime_factor_cpu']:.0f} "
            f"| {p['us_per_step']:.1f} | {p['goal_realtime_factor']:.0f} | "
            f"{ps[1]['realtime_factor'] / ps[0]['realtime_factor']:.1f} |"
        )
    for p in r["in_process"]:
        ratio = _ratio(r["in_process"], "row", p["row"])
        lines.append(
            f"| {p['row']}, in process | {p['path']} | {p['realtime_factor']:.0f} | "
            f"{p['realtime_factor_cpu']:.0f} | {p['us_per_step']:.1f} | {p['goal_realtime_factor']:.0f} | "
            f"{ratio:.1f} |"
        )
    for p in r["lockstep"]:
        ratio = _ratio([q for q in r["lockstep"] if q["noise"] == p["noise"] and q["path"] in PATHS], "row", p["row"])
        lines.append(
            f"| {p['row']}, lockstep MAVLink, noise {p['noise']} | {p['path']} | "
            f"{p['realtime_factor']:.1f} | - | {p['round_trip_us']:.0f} | {p['goal_realtime_factor']:.0f} | "
            f"{ratio:.1f} |"
        )
    lines += [
        "",
        "Lockstep round trip per step (us, wall; the loop's pace, the plant's wall per step between its first "
        "and last sampled step, which is what the lockstep rows' x real time above is): the plant's own work "
        "(measured in the plant; its truth-log row is written after the state is sent), the autopilot's state "
        "in to command out (median), and the rest (UDP, wake-ups, the autopilot's work after the command: the "
        "pipelined solve, logging, housekeeping). CPU per step: each process's loop thread between its first "
        "and last sampled step (less sensitive to other load than wall time). End to end: simulated seconds "
        "per wall second from the first command to the ground station (GUIDED, the targets, arming) to the "
        "plant's exit, its fixed costs (the first step's trims, the plant's exit) in a short flight's count.",
        "",
        "| run | path | round trip | plant parse | plant physics | plant encode | plant send | plant log "
        "| autopilot state->command | rest | plant CPU | autopilot CPU | steps with the identity "
        "| x real time, end to end |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for p in r["lockstep"]:
        pu = p["plant_us"]
        a = p["autopilot_state_to_command_us"]["median"] or 0.0
        rest = p["round_trip_us"] - sum(v for k, v in pu.items() if k != "log") - a
        cpu = p.get("cpu_us_per_step") or {}
        lines.append(
            f"| {p['row']}, noise {p['noise']} | {p['path']} | {p['round_trip_us']:.0f} | "
            + " | ".join(f"{pu.get(k, float('nan')):.1f}" for k in PLANT_PARTS)
            + f" | {a:.1f} | {rest:.0f} | {_us(cpu.get('plant'))} | {_us(cpu.get('autopilot'))} "
            f"| {p['identity_states']} of {p['steps']} | {_us(p.get('realtime_factor_end_to_end'))} |"
        )
    asleep = {(q["row"], q["noise"]): q["realtime_factor"] for q in r["lockstep"] if q["path"] == SLEEPING}
    polling = [
        f"{p['row']} {p['realtime_factor'] / asleep[p['row'], p['noise']]:.2f}x"
        for p in r["lockstep"]
        if p["path"] == "compiled" and (p["row"], p["noise"]) in asleep
    ]
    if polling:
        said = ", ".join(polling)
        lines += ["", f"Polling before sleeping (the default) against sleeping at once, compiled: {said}."]
    return "\n".join(lines) + "\n"


def _us(value) -> str:
    """One decimal, or a dash where a run has no such figure."""
    return "-" if value is None else f"{value:.1f}"
