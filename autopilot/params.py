"""The vehicle's parameters: a typed table, range checks, and atomic persistence.

Parameter names follow MAVLink's 16-character limit. Values are SI; the unit
of each is in its spec (and in docs/reference/parameters.md, generated from the specs).
"""

from __future__ import annotations

import json
import logging
import math
import struct
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from morph_core.atomic import remove_stale_temps, write_atomic
from morph_core.errors import MorphError

log = logging.getLogger("autopilot.params")

REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
INT32 = mavlink.MAV_PARAM_TYPE_INT32


class ParamError(MorphError):
    """A parameter set was refused (unknown name, wrong type, out of range)."""


@dataclass(frozen=True)
class ParamSpec:
    name: str
    default: float
    minimum: float
    maximum: float
    unit: str
    description: str
    type: int = REAL32

    def __post_init__(self) -> None:
        if not 0 < len(self.name) <= 16:
            raise ValueError(f"parameter name {self.name!r} must be 1..16 characters")
        if not self.minimum <= self.default <= self.maximum:
            raise ValueError(f"{self.name}: default outside [{self.minimum}, {self.maximum}]")


CONTROLLERS = (
    "lqr_fixed_span",
    "lqr_span_input",
    "csdre_paper",
    "csdre_manifold",
    "adp",
    "lqr_learned",
    "sdre_coop",
    "mpc",
)
EXTERNAL_CTRL_TYPE = -1  # CTRL_TYPE: the controller named at start (morph-autopilot --controller SPEC)

SPECS = (
    # default: the best of the paper benchmark (docs/controllers-overview.md, "Which controller to pick")
    ParamSpec(
        "CTRL_TYPE",
        CONTROLLERS.index("lqr_span_input"),
        EXTERNAL_CTRL_TYPE,
        len(CONTROLLERS) - 1,
        "enum",
        f"controller: {EXTERNAL_CTRL_TYPE} the one named by --controller at start, "
        + ", ".join(f"{i} {n}" for i, n in enumerate(CONTROLLERS)),
        INT32,
    ),
    ParamSpec("LQR_Q_V", 200.0, 0.0, 1e7, "1/(m/s)^2", "LQR state weight on airspeed"),
    ParamSpec("LQR_Q_ALPHA", 8000.0, 0.0, 1e7, "1/rad^2", "LQR state weight on angle of attack"),
    ParamSpec("LQR_Q_THETA", 8000.0, 0.0, 1e7, "1/rad^2", "LQR state weight on pitch"),
    ParamSpec("LQR_Q_Q", 30000.0, 0.0, 1e7, "1/(rad/s)^2", "LQR state weight on pitch rate"),
    ParamSpec("LQR_Q_H", 200.0, 0.0, 1e7, "1/m^2", "LQR state weight on altitude"),
    ParamSpec("LQR_R_ELEV", 3000.0, 1e-6, 1e7, "1/rad^2", "LQR input weight on elevator"),
    ParamSpec("LQR_R_THR", 0.5, 1e-6, 1e7, "1/%^2", "LQR input weight on throttle"),
    ParamSpec("LQR_XI", 0.2, 0.0, 1.0, "-", "span ratio held by fixed-span controllers"),
    ParamSpec("LQRS_R_SPAN", 250.0, 1e-6, 1e7, "1", "lqr_span_input: input weight on the span ratio"),
    ParamSpec("GAME_Q_V", 20.0, 0.0, 1e7, "1/(m/s)^2", "game: state weight on airspeed (Q_u = Q_a)"),
    ParamSpec("GAME_Q_ALPHA", 2000.0, 0.0, 1e7, "1/rad^2", "game: state weight on angle of attack"),
    ParamSpec("GAME_Q_THETA", 700.0, 0.0, 1e7, "1/rad^2", "game: state weight on pitch"),
    ParamSpec("GAME_Q_Q", 200.0, 0.0, 1e7, "1/(rad/s)^2", "game: state weight on pitch rate"),
    ParamSpec("GAME_Q_H", 2.0, 0.0, 1e7, "1/m^2", "game: state weight on altitude"),
    ParamSpec("GAME_R_ELEV", 1500.0, 1e-6, 1e7, "1/rad^2", "game: flight player's weight on elevator (R_u)"),
    ParamSpec("GAME_R_THR", 0.25, 1e-6, 1e7, "1/%^2", "game: flight player's weight on throttle (R_u)"),
    ParamSpec(
        "GAME_RA_PAPER",
        100.0,
        1e-6,
        1e7,
        "1",
        "csdre_paper: morphing player's weight R_a = value * I (one entry per coefficient of a)",
    ),
    ParamSpec(
        "GAME_SPAN_EST",
        0,
        0,
        1,
        "enum",
        "csdre_paper: span from a by 0 the continuous projection, 1 the paper's classifier",
        INT32,
    ),
    ParamSpec(
        "GAME_RA_MANI",
        125.0,
        1e-6,
        1e7,
        "1",
        "csdre_manifold, sdre_coop: morphing player's (span's) weight per unit of span ratio squared",
    ),
    ParamSpec(
        "GAME_SPAN_STATE",
        1,
        0,
        1,
        "bool",
        "csdre_*, sdre_coop: 1 the span is a state and the morphing input its rate (its travel and rate in "
        "the design); 0 the paper's static span input",
        INT32,
    ),
    ParamSpec(
        "GAME_OWN_THR",
        0.0,
        0.0,
        1e7,
        "1/%^2",
        "two-objective game: the morphing player's own weight on the throttle deviation (0: the shared "
        "objective); sdre_coop adds it to its throttle weight (the team's total)",
    ),
    ParamSpec("GAME_XI_E", 0.2, 0.0, 1.0, "-", "game: span of the trim the game is played about"),
    ParamSpec(
        "TRIM_SRC",
        1,
        0,
        1,
        "enum",
        "trim of the learned-model controllers (csdre_*, adp with ADP_MODEL 1): 0 the airframe file's "
        "(the model's a bent to hold it), 1 the learned model's own",
        INT32,
    ),
    ParamSpec("NASH_EPS", 1e-5, 1e-14, 1e-2, "-", "Nash solver: relative convergence threshold"),
    ParamSpec("NASH_BUDGET", 0.002, 1e-4, 0.05, "s", "Nash solver: time budget per control step (real time only)"),
    ParamSpec(
        "NASH_MAX_ITER",
        20,
        1,
        200,
        "int",
        "Nash solver: iterations per control step (lockstep's only budget: deterministic)",
        INT32,
    ),
    ParamSpec(
        "NASH_PIPELINE",
        1,
        0,
        1,
        "bool",
        "1: solve the game after the command is out, for the next step (gains one sample old)",
        INT32,
    ),
    ParamSpec(
        "ADP_MODEL", 1, 0, 1, "enum", "adp: model for the Bellman errors: 0 airframe file, 1 learned (DAIML)", INT32
    ),
    ParamSpec(
        "ADP_INIT",
        1,
        0,
        1,
        "enum",
        "adp: initial weights: 0 zero, 1 the LQR (CARE) solution of the same weights",
        INT32,
    ),
    ParamSpec("ADP_R_SPAN", 500.0, 1e-6, 1e7, "1", "adp: input weight on the span ratio (Q, R_u: the GAME_ weights)"),
    ParamSpec(
        "ADP_DEGREE", 3, 2, 4, "int", "adp: critic basis, monomials of the scaled error of degree 2 up to this", INT32
    ),
    ParamSpec("ADP_POINTS", 24, 2, 1000, "int", "adp: extrapolation errors per online iteration", INT32),
    ParamSpec("ADP_ITERS", 1, 0, 50, "int", "adp: iterations per online learning step", INT32),
    ParamSpec("ADP_EVERY", 50, 1, 1000, "int", "adp: an online learning step after every this many commands", INT32),
    ParamSpec("ADP_PRE", 400, 0, 100000, "int", "adp: pre-convergence iterations per new target", INT32),
    ParamSpec("ADP_PRE_PTS", 200, 2, 1000, "int", "adp: extrapolation errors per pre-convergence iteration", INT32),
    ParamSpec(
        "ADP_PRE_STEP",
        0,
        0,
        1000,
        "int",
        "adp: 0 pre-converge when the target is set; else this many iterations after each command",
        INT32,
    ),
    ParamSpec("ADP_RADIUS", 0.3, 1e-3, 10.0, "scales", "adp: online sampling radius around the current error"),
    ParamSpec("ADP_RAD_PRE", 1.0, 1e-3, 10.0, "scales", "adp: sampling radius around the trim"),
    ParamSpec("ADP_KC", 1e-6, 0.0, 1.0, "-", "adp: critic gain eta_c (it scales the actor's cross term)"),
    ParamSpec("ADP_KA1", 0.003, 0.0, 1.0, "-", "adp: actor gain towards the critic per iteration"),
    ParamSpec("ADP_KA2", 0.0, 0.0, 1.0, "-", "adp: actor leakage per iteration"),
    ParamSpec("ADP_BETA", 0.003, 0.0, 0.99, "-", "adp: critic forgetting factor per iteration"),
    ParamSpec("ADP_NU", 1e-3, 0.0, 1e3, "-", "adp: normalization of the Bellman-error regressors"),
    ParamSpec("ADP_W_MAX", 1e7, 1.0, 1e12, "-", "adp: norm bound on the critic and actor weights"),
    ParamSpec(
        "ADP_MARGIN", 0.02, 0.0, 10.0, "1/s", "adp: the actor flies only if its linearization's poles are left of -this"
    ),
    ParamSpec("ADP_SEED", 0, 0, 1000000, "int", "adp: seed of the extrapolation samples", INT32),
    ParamSpec(
        "SPAN_RATE_MAX",
        0.25,
        0.001,
        10.0,
        "1/s",
        "span actuator: the most it moves per second, as the designs take it (the plant's default)",
    ),
    ParamSpec("SPAN_LAG", 0.0, 0.0, 10.0, "s", "span actuator: its first-order lag, as the jam monitor takes it"),
    ParamSpec(
        "SPAN_RATE_W",
        20.0,
        1e-6,
        1e7,
        "-",
        "span designs: weight of the span rate, R_rate = SPAN_RATE_W / rate limit^2 (Bryson's rule)",
    ),
    ParamSpec(
        "ACT_STATE",
        0,
        0,
        63,
        "bitmask",
        "set by the vehicle: 1 span pinned by a command, 2 span stuck, 4 span slow, 8 elevator and 16 "
        "throttle not following their commands; write 0 to test the actuators afresh",
        INT32,
    ),
    ParamSpec(
        "ACT_SPAN_HELD",
        -1.0,
        -1.0,
        1.0,
        "-",
        "set by the vehicle: the span the designs hold (pinned or stuck), -1 while it is free",
    ),
    ParamSpec(
        "ACT_SPAN_RATE",
        0.0,
        0.0,
        10.0,
        "1/s",
        "set by the vehicle: the span rate it measured when slower than SPAN_RATE_MAX (0: none)",
    ),
    ParamSpec(
        "ACT_BIAS_TAU",
        5.0,
        0.0,
        120.0,
        "s",
        "actuators: time constant of the estimate of their mean offset from the commands (measured positions), "
        "taken out of the command; 0: off",
    ),
    ParamSpec("AIRSPEED_CRUISE", 40.0, 20.0, 100.0, "m/s", "cruise airspeed (RTL, AUTO default)"),
    ParamSpec("AIRSPEED_MIN", 30.0, 20.0, 100.0, "m/s", "lowest airspeed target accepted"),
    ParamSpec("AIRSPEED_MAX", 70.0, 20.0, 100.0, "m/s", "highest airspeed target accepted"),
    ParamSpec("ALT_MIN", 100.0, 0.0, 10000.0, "m", "lowest altitude target accepted"),
    ParamSpec("ALT_MAX", 9000.0, 0.0, 10000.0, "m", "highest altitude target accepted"),
    ParamSpec("ELEV_LIMIT", 0.7, 0.05, 0.7, "rad", "elevator command limit"),
    ParamSpec("THR_MIN", 0.0, 0.0, 100.0, "%", "throttle command minimum"),
    ParamSpec("THR_MAX", 100.0, 0.0, 100.0, "%", "throttle command maximum"),
    ParamSpec(
        "REF_MODE",
        2,
        0,
        2,
        "enum",
        "reference stage: 0 none (the controller sees the state), 1 error clipping (ERR_MAX_*), "
        "2 the TECS-like moving reference (TECS_*)",
        INT32,
    ),
    ParamSpec("TECS_ACC_MAX", 1.0, 0.05, 10.0, "m/s^2", "reference: most airspeed rate demanded"),
    ParamSpec("TECS_JERK_MAX", 0.5, 0.01, 10.0, "m/s^3", "reference: most change per second of the airspeed rate"),
    ParamSpec("TECS_CLMB_MAX", 5.0, 0.1, 20.0, "m/s", "reference: most climb rate demanded"),
    ParamSpec("TECS_SINK_MAX", 5.0, 0.1, 20.0, "m/s", "reference: most sink rate demanded"),
    ParamSpec("TECS_VERT_ACC", 0.5, 0.01, 10.0, "m/s^2", "reference: most change per second of the climb rate"),
    ParamSpec(
        "TECS_SPDWEIGHT",
        1.0,
        0.0,
        2.0,
        "-",
        "reference: who gets the energy when it is short: 2 airspeed first, 0 altitude first, 1 half each",
    ),
    ParamSpec(
        "TECS_THR_MARGIN",
        0.3,
        0.0,
        0.9,
        "-",
        "reference: share of the throttle headroom above (below) trim the demands leave to the controller",
    ),
    ParamSpec(
        "TECS_INT_TAU",
        30.0,
        0.0,
        1000.0,
        "s",
        "reference: time constant of the airspeed and altitude integrators on a target (0: off)",
    ),
    ParamSpec(
        "TECS_UNDERSPD",
        2.0,
        0.0,
        30.0,
        "m/s",
        "reference shaper's stall protection: below max(AIRSPEED_MIN, airspeed demand - this) with the throttle "
        "beyond the demands' energy budget, or this much lower whatever the throttle, the altitude error below the "
        "demand yields to the airspeed and the throttle opens towards THR_MAX, wholly at this much lower; 0: off",
    ),
    ParamSpec(
        "ERR_MAX_ALT",
        10.0,
        0.0,
        1000.0,
        "m",
        "REF_MODE 1: altitude error seen by the controller is clipped to this (0: off)",
    ),
    ParamSpec(
        "ERR_MAX_SPD",
        3.0,
        0.0,
        100.0,
        "m/s",
        "REF_MODE 1: airspeed error seen by the controller is clipped to this (0: off)",
    ),
    ParamSpec(
        "EXC_ELEV", 0.0, 0.0, 0.2, "rad", "excitation: std of a random elevator offset (0: off), for data campaigns"
    ),
    ParamSpec("EXC_THR", 0.0, 0.0, 30.0, "%", "excitation: std of a random throttle offset (0: off)"),
    ParamSpec("EXC_PERIOD", 0.5, 0.01, 10.0, "s", "excitation: each random offset is held this long (simulated time)"),
    ParamSpec("EXC_SEED", 0, 0, 1000000, "int", "excitation: random seed", INT32),
    ParamSpec("WP_ALT_ACCEPT", 5.0, 0.1, 1000.0, "m", "waypoint altitude acceptance radius"),
    ParamSpec(
        "MIS_RESTART",
        0,
        0,
        1,
        "enum",
        "entering AUTO: 0 resumes the mission where it stopped (a completed one from item 1), 1 always from item 1",
        INT32,
    ),
    ParamSpec(
        "INITIAL_MODE", 12, 0, 15, "mode", "mode at boot (ArduPlane numbers: 0 MANUAL, 12 LOITER, 15 GUIDED)", INT32
    ),
    ParamSpec(
        "FS_GCS_ENABL",
        0,
        0,
        1,
        "enum",
        "GCS failsafe (off by default, as in ArduPlane): 0 off, 1 RTL when a GCS heard before falls silent",
        INT32,
    ),
    ParamSpec("FS_GCS_TIMEOUT", 5.0, 1.0, 120.0, "s", "GCS heartbeat silence before the GCS failsafe"),
    ParamSpec("FS_PLANT_TIMEOUT", 1.0, 0.1, 30.0, "s", "sim-link silence before the plant failsafe"),
    ParamSpec("ARMING_CHECK", 1, 0, 1, "bool", "run the pre-arm checks", INT32),
    ParamSpec(
        "MDL_MARGIN",
        0.1,
        0.0,
        10.0,
        "-",
        "a model update may be at most this much (relative) less accurate on the current "
        "model's validation set and on recent flight data",
    ),
    ParamSpec(
        "MDL_MIN_SAMPLES",
        1000,
        100,
        6000,
        "int",
        "recent flight samples needed to judge a model update in flight",
        INT32,
    ),
    # mpc (docs/mpc.md): J's weights are the GAME_ ones; these are its horizon, budgets and constraints
    ParamSpec("MPC_HORIZON", 20, 1, 200, "int", "mpc: prediction horizon in stages of MPC_DT", INT32),
    ParamSpec(
        "MPC_DT",
        0.1,
        0.01,
        1.0,
        "s",
        "mpc: stage length and control period, rounded to whole 10 ms physics steps (command held between)",
    ),
    ParamSpec(
        "MPC_MAX_ITER",
        500,
        1,
        10000,
        "int",
        "mpc: OSQP iterations per solve (lockstep's only budget: deterministic)",
        INT32,
    ),
    ParamSpec("MPC_BUDGET", 0.004, 1e-4, 0.5, "s", "mpc: wall-clock budget per solve (real time only)"),
    ParamSpec(
        "MPC_EPS", 3e-3, 1e-8, 1e-1, "-", "mpc: OSQP absolute and relative tolerance (in its units, docs/mpc.md)"
    ),
    ParamSpec("MPC_R_SPAN", 250.0, 1e-6, 1e7, "1", "mpc: input weight on the span ratio (J does not charge it)"),
    ParamSpec("MPC_ELEV_RATE", 1.0, 1e-3, 100.0, "rad/s", "mpc: elevator rate limit (hard constraint)"),
    ParamSpec("MPC_THR_RATE", 50.0, 1e-2, 10000.0, "%/s", "mpc: throttle rate limit (hard constraint)"),
    ParamSpec(
        "MPC_SPAN_RATE",
        0.25,
        1e-3,
        100.0,
        "1/s",
        "mpc: span rate limit (hard constraint; the plant's default actuator rate)",
    ),
    ParamSpec("MPC_ALPHA_MAX", 0.3, 0.0, 0.35, "rad", "mpc: soft ceiling on the angle of attack"),
    ParamSpec(
        "MPC_SOFT_W",
        1e4,
        0.0,
        1e9,
        "1/s",
        "mpc: weight of a soft-constraint violation (per m/s of airspeed, per 0.01 rad of alpha)",
    ),
)


def encode_value(spec: ParamSpec, value: float, bytewise: bool) -> float:
    """The float that goes in PARAM_VALUE.param_value for this parameter."""
    if spec.type == REAL32:
        return float(value)
    if bytewise:  # PX4 style: the int32's bytes reinterpreted as a float
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(int(value))  # ArduPilot style: a C cast


def decode_value(spec: ParamSpec, wire: float, wire_type: int, bytewise: bool) -> float:
    """The value a PARAM_SET carries for this parameter (int params accept either encoding's REAL32)."""
    if spec.type == REAL32 or wire_type == REAL32 or not bytewise:
        return float(wire)
    return float(struct.unpack("<i", struct.pack("<f", wire))[0])


class ParamStore:
    """Values by name, in a fixed index order, persisted to a JSON file on every change."""

    def __init__(self, path: str | Path | None, specs: tuple[ParamSpec, ...] = SPECS, writer=None):
        self.writer = writer  # a BackgroundWriter: persist off the caller's thread
        self.specs = specs
        self.by_name = {s.name: s for s in specs}
        self.index = {s.name: i for i, s in enumerate(specs)}
        self.values = {s.name: float(s.default) for s in specs}
        self.path = Path(path) if path is not None else None
        self._listeners: list[Callable[[str, float], None]] = []
        if self.path is not None:
            remove_stale_temps(self.path)  # left by a writer killed mid-write
        if self.path is not None and self.path.exists():
            self._load()

    def __len__(self) -> int:
        return len(self.specs)

    def _load(self) -> None:
        assert self.path is not None  # loaded only from a file
        try:
            stored = json.loads(self.path.read_text())
        except (OSError, ValueError) as exc:
            log.warning("parameter file %s unreadable (%s): using defaults", self.path, exc)
            return
        for name, value in stored.items() if isinstance(stored, dict) else ():
            try:
                self.check(name, value)
            except ParamError as exc:
                log.warning("ignoring stored parameter: %s", exc)
                continue
            self.values[name] = float(value)

    def on_change(self, fn: Callable[[str, float], None]) -> None:
        self._listeners.append(fn)

    def get(self, name: str) -> float:
        return self.values[name]

    def check(self, name: str, value) -> float:
        spec = self.by_name.get(name)
        if spec is None:
            raise ParamError(f"unknown parameter {name!r}")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ParamError(f"{name}: value must be a finite number, got {value!r}")
        if spec.type == INT32 and value != int(value):
            raise ParamError(f"{name} is an integer parameter, got {value}")
        if not spec.minimum <= value <= spec.maximum:
            raise ParamError(f"{name} = {value:g} is outside [{spec.minimum:g}, {spec.maximum:g}] {spec.unit}")
        return float(value)

    def set(self, name: str, value) -> float:
        """Set, persist and notify; raises ParamError leaving everything unchanged."""
        value = self.check(name, value)
        if value == self.values[name]:
            return value
        old = self.values[name]
        self.values[name] = value
        try:
            self.save()
        except OSError as exc:
            self.values[name] = old
            raise ParamError(f"cannot persist {name}: {exc}") from None
        for fn in self._listeners:
            fn(name, value)
        return value

    def save(self) -> None:
        if self.path is None:
            return
        changed = {n: v for n, v in self.values.items() if v != self.by_name[n].default}
        data = (json.dumps(changed, indent=1, sort_keys=True) + "\n").encode()
        if self.writer is not None:
            self.writer.submit(self.path, data)
        else:
            write_atomic(self.path, data)
