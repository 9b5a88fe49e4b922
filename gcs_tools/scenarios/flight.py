"""One flight of one scenario, in process or through the full MAVLink SITL, and its metrics.

Both ways fly the same thing the same way: the vehicle (:class:`autopilot.vehicle.Vehicle`, with its
modes, mission runner, error clipping, saturation and controller) flies the scenario's target
sequence as a mission in AUTO, so every target change happens on the vehicle's simulated clock:

    item 0 home; per target k: DO_CHANGE_SPEED V_k, NAV_WAYPOINT h_k (no position: passed at once,
    and reached at once with WP_ALT_ACCEPT 1000 m), NAV_LOITER_TIME (t_(k+1) - t_k - step/2)

so target k is active from the physics step at t_k on (the hold's half step makes the float32 hold
end on that step, never one later). The vehicle is armed with the force flag in AUTO (the first
target's trim is its first step's, not the state's at arming), as a ground station would.

- ``inprocess``: the plant (:class:`sitl_plant.plant.Plant`) and the vehicle in one loop, no sockets:
  per physics step the vehicle's ``on_step`` (what the autopilot's loop calls for every sim-link
  step), the plant's ``set_demand`` and ``step``, then ``after_command`` (the pipelined solve); the
  truth-log row kept as a tuple, the rows made into one array after the flight.
- ``mavlink``: ``sitl-plant`` and ``morph-autopilot`` in lockstep on free loopback ports
  (:class:`gcs_tools.sitl.stack.SitlStack`), the mission uploaded and the vehicle armed over MAVLink,
  the plant's truth log read back. The vehicle there sees the sim link's quantized sensors (1 cm/s
  airspeed, 1 mm altitude, float32 angles): the one difference from the in-process flight.

Deterministic per (scenario, controller, seed, model): the seed sets the plant's noise stream (and the
turbulence's, derived from it) and the excitation's EXC_SEED; nothing reads the wall clock but timing
statistics, which are not metrics.
"""

from __future__ import annotations

import json
import math
import tempfile
import time
from dataclasses import dataclass
from functools import lru_cache, partial
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as M

from autopilot import DEFAULT_AIRFRAME as AUTOPILOT_AIRFRAME
from autopilot import data_path as autopilot_data
from autopilot.learning.defaults import default_bundle_path
from autopilot.learning.model import LearnedModel
from autopilot.mission import MissionStore
from autopilot.vehicle import AUTO, Vehicle
from morph_core.airframe import Airframe, load_airframe
from morph_core.errors import MorphError, TrimError
from morph_core.mission_item import MissionItem
from morph_core.trim import TrimPoint, trim_level
from sitl_plant.plant import Plant, PlantDiverged
from sitl_plant.recorder import ALL_COLUMNS as TRUTH_COLUMNS
from sitl_plant.recorder import COLUMNS as STILL_AIR_COLUMNS
from sitl_plant.recorder import load_truth_log

from .airframes import load_plant_airframe, plant_airframe
from .controllers import controller_setup, outside_controller, param_flags, param_store, vehicle_params
from .metrics import FlightEvents, empty_metrics, extract
from .scenario import REF_MODE, Scenario, ScenarioError, settings_text
from .wind import plant_wind, wind_file

THROUGH = ("inprocess", "mavlink")
EXC_SEED_MAX = 1_000_000  # the EXC_SEED parameter's range
WP_ALT_ACCEPT_M = 1000.0  # waypoints set the altitude target and are reached at once (module docstring)
READY_TIMEOUT_S = 20.0
_F32 = np.float32
_W = len(STILL_AIR_COLUMNS)  # the truth log's wind columns start here


@dataclass(frozen=True)
class FlightResult:
    """One flown cell. ``metrics`` is deterministic per (scenario, controller, seed, model); the timings
    (``wall_s``, ``step_time_ms``) are not, and are kept out of it."""

    scenario: str
    scenario_class: str
    controller: str
    seed: int
    airframe: str
    through: str
    metrics: dict  # flat: str -> float | int | bool | str
    trajectory: dict[str, np.ndarray] | None  # truth-log columns (trajectory=True)
    stats: dict  # the controller's own counters (fallbacks, solver, ...)
    wall_s: float  # the whole call (MAVLink: with starting the processes)
    # the flight alone: in process its steps; MAVLink from arming to the plant's exit (its files and its
    # interpreter's exit, ~0.1-0.4 s, included: bench autopilot reports the loop's pace without them)
    flight_wall_s: float
    step_time_ms: dict  # median / p99 of the vehicle's control step


def mission_items(scenario: Scenario) -> list[MissionItem]:
    """The scenario's targets as the mission the vehicle flies (module docstring); float32 as on the wire."""
    f32 = lambda v: float(_F32(v))  # noqa: E731 (what MISSION_ITEM_INT carries)
    items = [MissionItem(0, M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_NAV_WAYPOINT, z=f32(scenario.plant.initial.alt_m))]
    targets = scenario.targets
    for k, t in enumerate(targets):
        items.append(
            MissionItem(
                len(items),
                M.MAV_FRAME_MISSION,
                M.MAV_CMD_DO_CHANGE_SPEED,
                param1=0.0,
                param2=f32(t.airspeed_m_s),
                param3=-1.0,
            )
        )
        items.append(MissionItem(len(items), M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_NAV_WAYPOINT, z=f32(t.alt_m)))
        if k + 1 < len(targets):
            hold = targets[k + 1].time_s - t.time_s - 0.5 * scenario.step_s
            items.append(MissionItem(len(items), M.MAV_FRAME_MISSION, M.MAV_CMD_NAV_LOITER_TIME, param1=f32(hold)))
    return items


def scenario_params(scenario: Scenario) -> dict[str, float]:
    """The vehicle parameters a scenario flies with, whatever the controller: its own [vehicle] ones, its
    reference (REF_MODE; "off" also ERR_MAX_ALT = ERR_MAX_SPD = 0) and the mission's timing."""
    own = {"WP_ALT_ACCEPT": WP_ALT_ACCEPT_M, "MIS_RESTART": 0.0, "REF_MODE": float(REF_MODE[scenario.reference])}
    if scenario.reference == "off":
        own.update(ERR_MAX_ALT=0.0, ERR_MAX_SPD=0.0)
    return {**dict(scenario.vehicle_params), **own}


def flight_params(scenario: Scenario, controller: str, seed: int) -> dict[str, float]:
    """Every vehicle parameter of one flight: the controller's, the scenario's, and, when the scenario excites
    the inputs (EXC_ELEV, EXC_THR), the seed as EXC_SEED."""
    own = scenario_params(scenario)
    if own.get("EXC_ELEV", 0.0) > 0 or own.get("EXC_THR", 0.0) > 0:
        if seed > EXC_SEED_MAX:
            raise MorphError(
                f"{scenario.name} excites the inputs, and EXC_SEED takes seeds up to {EXC_SEED_MAX}: got seed {seed}"
            )
        own["EXC_SEED"] = float(seed)
    return vehicle_params(controller, own)


def truth_trims(scenario: Scenario, airframe: Airframe) -> list[TrimPoint]:
    """The plant's own trim at each target and the scenario's xi_e: what J is measured about."""
    out = []
    for k, t in enumerate(scenario.targets, start=1):
        try:
            out.append(trim_level(airframe, t.airspeed_m_s, t.alt_m, scenario.xi_e))
        except TrimError as exc:
            raise TrimError(f"the plant has no trim at target {k}: {exc}") from None
    return out


@lru_cache(maxsize=8)
def _model(path: str, mtime_ns: int, size: int) -> LearnedModel:
    return LearnedModel.from_file(path)


def load_model(path: Path | None) -> LearnedModel:
    """The learned bundle at ``path`` (None: the shipped one), read once per file version."""
    path = Path(path) if path is not None else default_bundle_path()
    try:
        st = path.stat()
    except OSError as exc:
        raise MorphError(f"model {path}: {exc.strerror or exc}") from None
    return _model(str(path), st.st_mtime_ns, st.st_size)


@lru_cache(maxsize=1)
def _design_airframe() -> Airframe:
    return load_airframe(autopilot_data(AUTOPILOT_AIRFRAME))


def fly(
    scenario: Scenario,
    controller: str,
    seed: int,
    *,
    through: str = "inprocess",
    model: Path | None = None,
    trajectory: bool = False,
) -> FlightResult:
    """Fly ``scenario`` with ``controller`` (a row or a registry spec, :mod:`.controllers`) and seed ``seed``.

    A flight that fails (no trim, divergence, stall, limits, not settled) returns its metrics with
    ``failed`` True and the reason; bad arguments (unknown controller, a negative seed, a missing model)
    raise MorphError.
    """
    if through not in THROUGH:
        raise MorphError(f"through must be one of {', '.join(THROUGH)}, got {through!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**31:
        raise MorphError(f"seed must be an integer in [0, 2^31), got {seed!r}")
    seed = int(seed)
    scenario = scenario.dispersed(seed)  # the seed's initial state ([dispersion]; seed 0: nominal)
    controller_setup(controller)  # an unknown name fails before any work
    params = flight_params(scenario, controller, seed)
    external = outside_controller(controller)
    if model is not None:
        load_model(model)  # a missing or bad bundle fails here, in one line, both ways
    truth = load_plant_airframe(scenario.airframe)
    t0 = time.perf_counter()
    result = partial(
        FlightResult,
        scenario=scenario.name,
        scenario_class=scenario.scenario_class,
        controller=controller,
        seed=seed,
        airframe=scenario.airframe,
        through=through,
    )
    try:
        trims = truth_trims(scenario, truth)
    except TrimError as exc:
        return result(
            metrics=empty_metrics(f"no trim: {exc}"),
            trajectory=None,
            stats={},
            wall_s=time.perf_counter() - t0,
            flight_wall_s=0.0,
            step_time_ms={},
        )
    fn = _fly_inprocess if through == "inprocess" else _fly_mavlink
    cols, events, stats, step_ms, flight_wall = fn(scenario, params, external, seed, model, truth)
    metrics = extract(cols, scenario, trims, events, stats)
    return result(
        metrics=metrics,
        trajectory=cols if trajectory else None,
        stats=stats,
        wall_s=time.perf_counter() - t0,
        flight_wall_s=flight_wall,
        step_time_ms=step_ms,
    )


# --------------------------------------------------------------------------- in process

REFUSED = "target refused"  # what the vehicle says when it cannot trim a mission target


def _refused(events) -> str:
    """The first refusal among the vehicle's queued STATUSTEXTs (what a ground station would read)."""
    return next((t for t in events.texts() if REFUSED in t), "") if events else ""


def _fly_inprocess(scenario: Scenario, params: dict, external, seed: int, model: Path | None, truth: Airframe):
    settings = scenario.plant.with_changes(seed=seed)
    plant = Plant(truth, settings, **plant_wind(scenario))
    clock = [0.0]
    missions = MissionStore(None)
    missions.replace(mission_items(scenario))
    vehicle = Vehicle(
        _design_airframe(),
        param_store(params),
        missions,
        clock=lambda: clock[0],
        model=load_model(model),
        external=external,
    )
    n = scenario.steps
    windy = plant.wind_sample is not None
    w = plant.wind_sample
    # the truth-log rows as tuples (one per step, made into the array at the end); the wind columns
    # zero in still air (as the log reader gives)
    rows = [(0.0, *plant.state, plant.track_m, *(math.nan,) * (_W - 7), *(_wind(w) if windy else _CALM))]
    if vehicle.controller is None:
        return _columns(np.array(rows)), FlightEvents(f"no controller: {vehicle.slot.error}", 0.0), {}, {}, 0.0
    step_s = [0.0] * n
    s = plant.sample()
    vehicle.on_step(s, 0.0)  # disarmed: the estimator has the state (the plant's hello)
    ok = vehicle.set_mode(AUTO)
    if ok.ok:
        ok = vehicle.arm(force=True)
    if not ok.ok:
        raise ScenarioError(f"{scenario.name}: the vehicle refused AUTO: {ok.reason}")
    control_error = diverged = refused = ""
    k = 0
    perf = time.perf_counter
    # bound once: the parts the loop calls never change during a flight
    on_step, after_command, events = vehicle.on_step, vehicle.after_command, vehicle.events
    set_demand, plant_step, sample, record, append = (
        plant.set_demand,
        plant.step,
        plant.sample,
        plant.truth,
        rows.append,
    )
    t_flight = perf()
    try:
        for k in range(1, n + 1):
            t_in = perf()
            try:  # as the autopilot's loop: a failed step holds trim outputs
                cmd = on_step(s, clock[0])
            except Exception as exc:  # the loop's own policy, counted below
                control_error = control_error or f"{type(exc).__name__}: {exc}"
                cmd = vehicle.safe_command()
            assert cmd is not None  # armed above, and in process no GCS can disarm it
            set_demand(cmd)
            after_command()
            step_s[k - 1] = perf() - t_in
            plant_step()
            t_us, state, track, a, d, w = record()
            clock[0] = t = t_us / 1e6
            append(
                (
                    t,
                    *state,
                    track,
                    a.elevator_rad,
                    a.throttle_pct,
                    a.xi,
                    d.elevator_rad,
                    d.throttle_pct,
                    d.xi,
                    *(_wind(w) if windy else _CALM),
                )
            )
            s = sample()
            if events:
                refused = _refused(events)
                if refused:  # a target it cannot trim: the rest would fly no scenario
                    break
    except PlantDiverged as exc:
        diverged = str(exc)
        k -= 1
    flight_wall = perf() - t_flight
    cols = _columns(np.array(rows[: k + 1]))
    failure = (
        f"no trim: the vehicle refused a target ({refused})"
        if refused
        else f"diverged: {diverged}"
        if diverged
        else f"control step failed: {control_error}"
        if control_error
        else ""
    )
    ms = np.array(step_s[:k]) * 1e3
    step_ms = (
        {
            "median": float(np.median(ms)),
            "p99": float(np.percentile(ms, 99)),
            "what": "the vehicle's control step (on_step + after_command), in process",
        }
        if k
        else {}
    )
    return cols, FlightEvents(failure, cols["time_s"][-1]), vehicle.controller.stats(), step_ms, flight_wall


_CALM = (0.0, 0.0, 0.0, 0.0)


def _wind(w) -> tuple[float, float, float, float]:
    return (w.x_m_s, w.z_m_s, w.gust_u_m_s, w.gust_w_m_s)


def _columns(rows: np.ndarray) -> dict[str, np.ndarray]:
    return {c: rows[:, i].copy() for i, c in enumerate(TRUTH_COLUMNS)}


# --------------------------------------------------------------------------- through MAVLink


def _fly_mavlink(scenario: Scenario, params: dict, external, seed: int, model: Path | None, truth: Airframe):
    from ..client.gcs_client import GcsClient
    from ..sitl.stack import SitlStack

    with tempfile.TemporaryDirectory(prefix="morph-scenario-") as tmp_name:
        tmp = Path(tmp_name)
        truth_path, stats_path, config = tmp / "truth.csv", tmp / "autopilot.json", tmp / "plant.toml"
        config.write_text(settings_text(scenario.plant))
        plant_args = [
            "--config",
            str(config),
            "--airframe",
            str(plant_airframe(scenario.airframe)),
            "--log",
            str(truth_path),
            "--max-steps",
            str(scenario.steps),
        ]
        if scenario.xi_fixed is not None:
            plant_args += ["--xi-fixed", repr(scenario.xi_fixed)]
        wind = wind_file(scenario, tmp)
        if wind is not None:
            plant_args += ["--wind", str(wind)]  # a name, or a path (absolute: the plant runs elsewhere)
        autopilot_args = ["--stats-json", str(stats_path), "--no-zenoh", *param_flags(params)]
        if external is not None:  # an outside controller: CTRL_TYPE -1 flies it
            autopilot_args += ["--controller", external.spec]
        if model is not None:
            autopilot_args += ["--model", str(model)]
        refused = ""
        with (
            GcsClient("udpin:127.0.0.1:0") as g,
            SitlStack(
                sim_port=0,
                default_gcs=False,
                gcs=[f"udpout:127.0.0.1:{g.local_port}"],
                seed=seed,
                state_dir=tmp / "state",
                plant_args=plant_args,
                autopilot_args=autopilot_args,
            ) as stack,
        ):
            g.wait_ready(READY_TIMEOUT_S)
            g.mission_upload(mission_items(scenario))
            g.set_mode("AUTO")
            g.arm(force=True)
            t_flight = time.monotonic()
            deadline = time.monotonic() + max(120.0, 20.0 * scenario.duration_s)
            while stack.plant.alive():  # the plant exits after --max-steps (or when it diverges)
                g.recv(None, 0.05)
                refused = next((t for t in g.statustexts if REFUSED in t), "")
                if refused:  # as in process: the rest would fly no scenario
                    break
                if stack.autopilot is not None and not stack.autopilot.alive():
                    raise MorphError(f"{scenario.name}: the autopilot exited during the flight")
                if time.monotonic() > deadline:
                    raise MorphError(f"{scenario.name}: the MAVLink flight did not finish in time")
            flight_wall = time.monotonic() - t_flight
            stack.autopilot.stop()
            stack.plant.stop()
            code = stack.plant.proc.returncode
        stats = json.loads(stats_path.read_text())
        cols = load_truth_log(truth_path)
    t_end = float(cols["time_s"][-1])
    failure = (
        f"no trim: the vehicle refused a target ({refused})"
        if refused
        else f"diverged: the plant stopped at t = {t_end:.2f} s (exit {code}: the aircraft left the model's domain)"
        if code != 0
        else ""
    )
    faults = stats.get("faults", {})
    if not failure and any("control step" in k for k in faults):
        failure = f"control step failed: {next(k for k in faults if 'control step' in k)}"
    lat = stats.get("latency", {})
    step_ms = {
        "median": lat.get("median_us", math.nan) / 1e3,
        "p99": lat.get("p99_us", math.nan) / 1e3,
        "what": "sim-link state in to command out, in the autopilot",
    }
    return cols, FlightEvents(failure, t_end), stats.get("controller") or {}, step_ms, flight_wall
