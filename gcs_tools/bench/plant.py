"""Benchmark of the plant: its own work per step, and lockstep steps/s over UDP.

Both paths in one run: ``compiled`` (the numba physics step, the precompiled sim-link codec,
the identity HEARTBEAT only on the steps that need it) and ``numpy`` (``MORPH_COMPILED=0``:
what the plant did before). Ratios come from one run on one machine; the absolute numbers
move with load.
"""

from __future__ import annotations

import json
import os
import platform
import tempfile
import time
from pathlib import Path

from morph_core.airframe import load_airframe
from morph_core.simlink import (
    ActuatorCommand,
    decode_command,
    encode_command,
    encode_state,
    new_mavlink,
    parse_sim_datagram,
)
from morph_core.trim import trim_level
from sitl_plant import DEFAULT_AIRFRAME, data_path
from sitl_plant.plant import Plant
from sitl_plant.settings import load_settings

from ..sitl.launch import PlantProcess
from ..sitl.simclient import SimClient

GOAL_PLANT_STEPS_PER_S = 5000


def _per_call_us(fn, n: int) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return 1e6 * (time.perf_counter() - t0) / n


def in_process(n_steps: int) -> dict:
    """Plant step, sensor sample, and the MAVLink encode/decode the plant does per step (this
    process's path: see :func:`run`)."""
    af = load_airframe(data_path(DEFAULT_AIRFRAME))
    trim = trim_level(af, 40.0, 5000.0, 0.2)
    plant = Plant(af, load_settings())
    cmd = ActuatorCommand(trim.elevator_rad, trim.throttle_pct, 0.2)
    plant.set_demand(cmd)
    mav = new_mavlink(1, 25)
    client_mav = new_mavlink(1, 1)
    frame = encode_command(client_mav, 0, cmd, armed=True, lockstep=True)
    sample = plant.sample()
    step_bytes = b"".join(encode_state(mav, sample))
    parser = new_mavlink(1, 25)

    def decode_cmd():
        for m in parse_sim_datagram(parser, frame):
            plant.set_demand(decode_command(m).command)

    physics = _per_call_us(plant.step, n_steps)
    sensors = _per_call_us(plant.sample, n_steps // 4)
    encode = _per_call_us(lambda: encode_state(mav, sample), n_steps // 4)
    decode = _per_call_us(decode_cmd, n_steps // 4)
    client_parser = new_mavlink(1, 1)
    client = _per_call_us(
        lambda: (
            parse_sim_datagram(client_parser, step_bytes),
            encode_command(client_mav, 0, cmd, armed=True, lockstep=True),
        ),
        n_steps // 4,
    )
    own = physics + sensors + encode + decode
    return {
        "physics_us": physics,
        "sensors_us": sensors,
        "encode_state_us": encode,
        "decode_command_us": decode,
        "plant_own_work_us": own,
        "plant_own_steps_per_s": 1e6 / own,
        "minimal_client_codec_us": client,
    }


def over_udp(n_steps: int) -> dict:
    """A minimal pymavlink client driving a plant process in lockstep."""
    with tempfile.TemporaryDirectory() as tmp:
        stats_path = Path(tmp) / "stats.json"
        with PlantProcess("--stats-json", str(stats_path)) as plant:
            with SimClient.from_endpoint(plant.endpoint) as c:
                c.hello()
                cmd = ActuatorCommand(-0.289, 42.62, 0.2)
                for _ in range(200):  # warm-up
                    c.step(cmd)
                t0 = time.perf_counter()
                for _ in range(n_steps):
                    c.step(cmd)
                wall = time.perf_counter() - t0
            plant.stop()
        link = json.loads(stats_path.read_text())["link"]
    total = n_steps + 200
    per_step = 1e6 * wall / n_steps
    busy = link["busy_us_per_step"]
    return {
        "steps": n_steps,
        "wall_s": wall,
        "lockstep_steps_per_s": n_steps / wall,
        "sim_seconds_per_wall_second": n_steps * 0.01 / wall,
        "round_trip_us": per_step,
        "plant_busy_us": busy,
        "plant_busy_breakdown_us": {k: 1e6 * link[f"{k}_s"] / total for k in ("parse", "physics", "encode", "send")},
        "outside_plant_us": per_step - busy,
    }


def run(n_steps: int = 20000) -> dict:
    """Both paths; the top-level ``in_process`` and ``udp_lockstep`` are the compiled path's."""
    from .autopilot import PATHS, _path

    by_path = {}
    for name in PATHS:
        with _path(name):
            by_path[name] = {"in_process": in_process(n_steps), "udp_lockstep": over_udp(n_steps)}
    return {
        "benchmark": "plant",
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "platform": platform.platform(),
            "load_average": list(os.getloadavg()),
        },
        "goal_plant_steps_per_s": GOAL_PLANT_STEPS_PER_S,
        "in_process": by_path["compiled"]["in_process"],
        "udp_lockstep": by_path["compiled"]["udp_lockstep"],
        "paths": by_path,
    }


def markdown(r: dict) -> str:
    paths = r.get("paths") or {"compiled": {"in_process": r["in_process"], "udp_lockstep": r["udp_lockstep"]}}
    head = f"Plant benchmark, {r['date']}, {r['machine']['cpus']} CPUs, Python {r['machine']['python']}"
    return "\n".join(
        _table(f"{head}, {name} path", p["in_process"], p["udp_lockstep"], r["goal_plant_steps_per_s"])
        for name, p in paths.items()
    )


def _table(title: str, ip: dict, udp: dict, goal: int) -> str:
    b = udp["plant_busy_breakdown_us"]
    rows = [
        (
            "plant's own work per step (in process)",
            f"{ip['plant_own_work_us']:.1f} us",
            f"{ip['plant_own_steps_per_s']:.0f} steps/s (goal >= {goal})",
        ),
        ("  physics (actuators + RK4)", f"{ip['physics_us']:.1f} us", ""),
        ("  sensor sample", f"{ip['sensors_us']:.1f} us", ""),
        ("  encode step messages", f"{ip['encode_state_us']:.1f} us", ""),
        ("  decode command", f"{ip['decode_command_us']:.1f} us", ""),
        (
            "lockstep over UDP, round trip",
            f"{udp['round_trip_us']:.1f} us",
            f"{udp['lockstep_steps_per_s']:.0f} steps/s = {udp['sim_seconds_per_wall_second']:.1f}x real time",
        ),
        (
            "  plant busy (measured in the plant)",
            f"{udp['plant_busy_us']:.1f} us",
            f"parse {b['parse']:.1f}, physics {b['physics']:.1f}, encode {b['encode']:.1f}, send {b['send']:.1f}",
        ),
        (
            "  outside the plant",
            f"{udp['outside_plant_us']:.1f} us",
            f"client codec {ip['minimal_client_codec_us']:.1f} us; the rest is UDP syscalls and wake-ups",
        ),
    ]
    lines = [title, "", "| measure | time | rate / detail |", "| --- | --- | --- |"]
    lines += [f"| {a} | {b_} | {c} |" for a, b_, c in rows]
    return "\n".join(lines) + "\n"
