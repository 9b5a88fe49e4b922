"""Fill numba's cache: ``python -m gcs_tools.warm`` (``make venv`` runs it after installing).

Each kernel is compiled for the argument types it is called with, so the warm-up goes through
the objects that call them (a noisy plant, every controller that has a compiled path, the
Nash solver with and without a deadline) rather than calling the kernels with made-up
arguments: the cache then holds exactly the signatures a flight asks for. It imports the
plant and the autopilot only here, at call time.

It prints how long it took and exits 0; with ``MORPH_COMPILED=0`` or without numba it
says so and does nothing. A failure is reported and exits 1 (the flight would still run: the
kernels compile on first use instead).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import cast

from morph_core.kernels import ENV_VAR, enabled, forced, requested


def warm(log=print) -> float:
    """Compile (or load from the cache) every kernel through its callers; returns the seconds it took."""
    t0 = time.perf_counter()
    with forced(True):
        _plant()
        _controllers()
        _solver()
    return time.perf_counter() - t0


def _plant() -> None:
    from morph_core.airframe import load_airframe
    from morph_core.simlink import (
        PLANT_COMPONENT_ID,
        PLANT_SYSTEM_ID,
        ActuatorCommand,
        PlantIdentity,
        StepAssembler,
        encode_identity,
        new_mavlink,
    )
    from sitl_plant import DEFAULT_AIRFRAME, data_path
    from sitl_plant.plant import Plant
    from sitl_plant.settings import load_settings
    from sitl_plant.wind import load_wind

    af = load_airframe(data_path(DEFAULT_AIRFRAME))
    for noise, wind in ((None, None), (data_path("noise_paper.toml"), None), (None, load_wind("moderate"))):
        plant = Plant(af, load_settings(noise), wind=wind)
        plant.set_demand(ActuatorCommand(-0.289, 42.6, 0.2))
        for _ in range(3):
            plant.step()
            plant.sample()
            mav = new_mavlink(PLANT_SYSTEM_ID, PLANT_COMPONENT_ID)
            steps = StepAssembler()  # the state frames' kernels: the plant's encoder, the autopilot's decoder
            steps.feed(encode_identity(mav, PlantIdentity(0, True)))
            steps.feed(plant.state_datagram(mav))
    _actuator_monitor()


def _actuator_monitor() -> None:
    """The vehicle's actuator monitor (its three channels' kernel)."""
    from autopilot.actuators import ActuatorMonitor
    from autopilot.params import ParamStore
    from morph_core.simlink import ActuatorCommand

    monitor = ActuatorMonitor(ParamStore(None), lambda severity, text: None, lambda span: None)
    cmd = ActuatorCommand(-0.289, 42.6, 0.2)
    for k in range(3):
        monitor.observe(0.01 * k, cmd, cmd)


def _controllers() -> None:
    import numpy as np

    from autopilot import DEFAULT_AIRFRAME, data_path
    from autopilot.controllers import FlightTarget
    from autopilot.learning.defaults import default_bundle_path
    from autopilot.learning.model import LearnedModel
    from autopilot.params import CONTROLLERS, ParamStore
    from autopilot.trim_cache import TrimCache
    from autopilot.vehicle import build_controller
    from morph_core.airframe import load_airframe

    trims = TrimCache(load_airframe(data_path(DEFAULT_AIRFRAME)))
    model = LearnedModel.from_file(default_bundle_path())
    x0 = (35.0, 0.1968, 0.1729, 0.0, 4990.0)
    with tempfile.TemporaryDirectory() as tmp:
        for name, extra in [(n, ()) for n in CONTROLLERS] + [("adp", (("ADP_MODEL", 0),))]:  # + the airframe ADP
            params = ParamStore(Path(tmp) / f"{name}{len(extra)}.json")
            params.set("CTRL_TYPE", CONTROLLERS.index(name))
            if name == "adp":
                params.set("ADP_PRE", 2)  # the kernels, not the learning, are being warmed
            for key, value in extra:
                params.set(key, value)
            ctl = build_controller(params, trims, model)
            ctl.set_target(FlightTarget(40.0, 5000.0))
            # an array is a sequence of floats at run time, one more input type the kernels compile for
            for x in (x0, list(x0), cast(Sequence[float], np.array(x0))):
                ctl.command(x)
                ctl.refresh()


def _solver() -> None:
    import numpy as np

    from autopilot.controllers.nash import GameProblem, OnlineNash, solve_nash_compiled

    A = np.array(
        [
            [-0.1, 0.5, 0.0, 0.0, 0.0],
            [-0.2, -1.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0, 0.0],
            [0.1, -3.0, 0.0, -2.0, 0.0],
            [0.1, -40.0, 40.0, 0.0, 0.0],
        ]
    )
    Bu = np.array([[0.0, 0.1], [-0.05, 0.0], [0.0, 0.0], [-8.0, 0.0], [0.0, 0.0]])
    Ba = np.array([[0.5], [0.1], [0.0], [0.3], [0.0]])
    problem = GameProblem(A, Bu, Ba, np.eye(5), np.eye(5), np.eye(2), np.eye(1))
    sol = solve_nash_compiled(problem)
    solve_nash_compiled(problem, (sol.Pu, sol.Pa), deadline=time.perf_counter() + 1.0)
    OnlineNash().solve(problem, time_budget_s=1.0)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m gcs_tools.warm", description="compile the numba kernels into their cache"
    )
    parser.parse_args(argv)
    if not requested():
        print(f"kernels: {ENV_VAR}=0, the numpy path is used: nothing to compile")
        return 0
    if not enabled():
        print("kernels: numba is not available, the numpy path is used: nothing to compile")
        return 0
    try:
        seconds = warm()
    except Exception as exc:  # the flight still runs: kernels compile on first use instead
        print(f"kernels: warm-up failed ({type(exc).__name__}: {exc}); they will compile on first use", file=sys.stderr)
        return 1
    print(f"kernels: compiled or loaded from the cache in {seconds:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
