"""The one metric extractor: every figure of a flight, from its truth-log columns (docs/metrics.md).

Used by :func:`gcs_tools.scenarios.fly` (so by campaigns), ``morph-gcs bench paper`` and the Python
API. Input: the truth log's columns (row 0 the initial state, row k the state after physics step k
with the actuator positions and the demand of that step), the scenario (targets, limits), and the
trim of each target in the plant's own airframe at the scenario's xi_e. Output: one flat dict of
scalars.

J is the paper's, over rows 1..N with the step as dt:

    J = 1/2 sum_k ( ||x_k - x_e(t_k)||^2_Qu + ||u_k - u_e(t_k)||^2_Ru ) dt,
    Qu = diag(20, 2000, 700, 200, 2), Ru = diag(1500, 0.25)   (the game's weights),

u the actual actuator positions (noise included), x_e, u_e the trim of the target active at t_k.
J does not charge the span; ``J_total`` adds

    J_span_dev  = 1/2 SPAN_DEV_WEIGHT  sum_k (xi_k - xi_e)^2 dt,
    J_span_rate = 1/2 SPAN_RATE_WEIGHT sum_k ((xi_k - xi_(k-1)) / dt)^2 dt,

on the span's position as the actuator moved it (additive actuator noise excluded: white noise at
the physics rate would swamp the rate term; the position is rebuilt from the logged span demand by
the plant's actuator model, :func:`span_position`, and equals the logged span exactly without noise).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from autopilot.controllers.csdre import GAME_Q, GAME_R
from morph_core.trim import ALPHA_LIMIT_RAD, TrimPoint

from .scenario import Scenario, vehicle_limit

STATE_COLUMNS = ("V_m_s", "alpha_rad", "theta_rad", "q_rad_s", "alt_m")
SETTLE_V_M_S, SETTLE_H_M = 0.5, 1.0  # the settle band (the paper benchmark's)
# The model has no stall: its lift is linear in alpha ("normal attack angle"), meaningful up to the trim
# solver's limit. The stall margin is that limit minus the largest alpha flown.
ALPHA_STALL_RAD = ALPHA_LIMIT_RAD
SPAN_DEV_WEIGHT = 250.0  # per span ratio^2: lqr_span_input's tuned span weight (LQRS_R_SPAN)
SPAN_RATE_WEIGHT = 1000.0  # s^2 per span ratio^2: a full travel at the default 0.25 /s costs 125
AIRSPEED_FLOOR_MARGIN_M_S = 1.0  # below AIRSPEED_MIN by more than this is a failure (an undershoot within it is not)
ALT_MARGIN_M = 20.0  # outside ALT_MIN..ALT_MAX by more than this is a failure
FINAL_WINDOW_S = 10.0  # the end of a flight, over which the final mean errors are taken
_ON_LIMIT_REL = 1e-6  # a command within this (relative) of a limit is on it (the wire is float32)


@dataclass(frozen=True)
class FlightEvents:
    """What the flight itself noticed, beyond the truth log.

    ``failure``: "" or a reason with its kind first: "no trim: ..." (the vehicle refused a target),
    "no controller: ...", "diverged: ..." (the plant left its model's domain: ground, V <= 0, non-finite),
    "control step failed: ..." (the vehicle's step raised and held trim outputs). ``flown_s``: the
    simulated time flown (None: all of it)."""

    failure: str = ""
    flown_s: float | None = None


def span_position(xi_cmd: np.ndarray, scenario: Scenario) -> np.ndarray:
    """The span actuator's position ξ after each step (row 0 the initial ξ), from the ξ demanded at each
    step, ``xi_cmd`` (rows 1..N): first-order lag (span_lag_s), then the rate limit, as the plant moves it."""
    p = scenario.plant
    n = len(xi_cmd)
    if p.xi_fixed is not None:
        return np.full(n, p.xi_fixed)
    a, dt = p.actuators, p.step_s
    gain = 1.0 - math.exp(-dt / a.span_lag_s) if a.span_lag_s > 0.0 else 1.0
    max_move = a.span_rate_limit_per_s * dt
    out = np.empty(n)
    pos = out[0] = p.initial.span
    for k, demand in enumerate(xi_cmd[1:].tolist(), start=1):
        target = pos + (demand - pos) * gain if gain != 1.0 else demand
        pos = pos + min(max_move, max(-max_move, target - pos))
        out[k] = pos
    return out


def _settle(t: np.ndarray, outside: np.ndarray, t0: float) -> float:
    """Seconds after t0 from which the state stays in the band to the end of ``t`` (NaN: it does not)."""
    if not len(t) or outside[-1]:
        return math.nan
    out = np.flatnonzero(outside)
    return 0.0 if not len(out) else float(t[out[-1] + 1] - t0)


def extract(
    cols: dict[str, np.ndarray],
    scenario: Scenario,
    trims: list[TrimPoint],
    events: FlightEvents = FlightEvents(),
    controller_stats: dict | None = None,
) -> dict:
    """Every metric of one flight as a flat dict of scalars (module docstring; docs/metrics.md)."""
    p = scenario.plant
    dt = p.step_s
    t = np.asarray(cols["time_s"], dtype=float)
    n = len(t)
    x = np.column_stack([np.asarray(cols[c], dtype=float) for c in STATE_COLUMNS])
    u = np.column_stack([cols["elevator_rad"], cols["throttle_pct"]]).astype(float)
    times = np.array([s.time_s for s in scenario.targets])
    active = np.clip(np.searchsorted(times, t + 1e-9, side="right") - 1, 0, len(times) - 1)
    x_e = np.array([tr.state for tr in trims])[active]
    u_e = np.array([tr.inputs for tr in trims])[active]
    ref = np.array([(s.airspeed_m_s, s.alt_m) for s in scenario.targets])[active]
    dx, du = x - x_e, u - u_e
    du[~np.isfinite(du)] = 0.0  # row 0: no actuator position before the first command
    per_step = 0.5 * ((dx**2) @ np.array(GAME_Q) + (du**2) @ np.array(GAME_R))
    rows = slice(1, n)
    J = float(per_step[rows].sum() * dt)

    xi = span_position(np.asarray(cols["cmd_span"], dtype=float), scenario)
    span_dev = float(((xi[rows] - scenario.xi_e) ** 2).sum() * dt)
    span_rate = float((np.diff(xi) ** 2).sum() / dt)
    J_span_dev, J_span_rate = 0.5 * SPAN_DEV_WEIGHT * span_dev, 0.5 * SPAN_RATE_WEIGHT * span_rate

    e_v, e_h = x[:, 0] - ref[:, 0], x[:, 4] - ref[:, 1]
    outside = (np.abs(e_v) > SETTLE_V_M_S) | (np.abs(e_h) > SETTLE_H_M) | ~np.isfinite(e_v + e_h)
    last = t >= times[-1] - 1e-9
    end = last & (t >= t[-1] - FINAL_WINDOW_S - 1e-9)  # the final window, within the last target
    settle = _settle(t[last], outside[last], times[-1])
    seg_settle = []
    for k, t0 in enumerate(times):
        seg = (t >= t0 - 1e-9) & (t < (times[k + 1] if k + 1 < len(times) else math.inf) - 1e-9)
        seg_settle.append(_settle(t[seg], outside[seg], t0))

    v_params = dict(scenario.vehicle_params)
    lim_e = min(vehicle_limit(v_params, "ELEV_LIMIT"), p.actuators.elevator_limit_rad)
    thr_lo = max(vehicle_limit(v_params, "THR_MIN"), p.actuators.throttle_min_pct)
    thr_hi = min(vehicle_limit(v_params, "THR_MAX"), p.actuators.throttle_max_pct)
    ce, ct = (np.asarray(cols[c], dtype=float)[rows] for c in ("cmd_elevator_rad", "cmd_throttle_pct"))
    moves = np.abs(np.diff(xi))
    on_rate = (
        (moves >= p.actuators.span_rate_limit_per_s * dt * (1.0 - 1e-9))
        if p.xi_fixed is None
        else np.zeros(n - 1, dtype=bool)
    )

    m: dict[str, float | str] = {  # numbers, and the failure's reason
        "J": J,
        "J_total": J + J_span_dev + J_span_rate,
        "J_span_dev": J_span_dev,
        "J_span_rate": J_span_rate,
        "span_dev_int_s": span_dev,
        "span_rate_int_1_s": span_rate,
        "rms_airspeed_error_m_s": float(np.sqrt(np.mean(e_v[rows] ** 2))) if n > 1 else math.nan,
        "max_airspeed_error_m_s": float(np.max(np.abs(e_v))),
        "rms_alt_error_m": float(np.sqrt(np.mean(e_h[rows] ** 2))) if n > 1 else math.nan,
        "max_alt_error_m": float(np.max(np.abs(e_h))),
        "final_airspeed_error_m_s": float(e_v[-1]),
        "final_alt_error_m": float(e_h[-1]),
        "final_mean_airspeed_error_m_s": float(np.mean(e_v[end])) if end.any() else math.nan,
        "final_mean_alt_error_m": float(np.mean(e_h[end])) if end.any() else math.nan,
        "settle_time_s": settle,
        "settle_time_max_s": max(seg_settle) if not any(map(math.isnan, seg_settle)) else math.nan,
        "time_elevator_limit_s": float(np.count_nonzero(np.abs(ce) >= lim_e * (1 - _ON_LIMIT_REL)) * dt),
        "time_throttle_low_s": float(np.count_nonzero(ct <= thr_lo + _ON_LIMIT_REL * 100.0) * dt),
        "time_throttle_high_s": float(np.count_nonzero(ct >= thr_hi - _ON_LIMIT_REL * 100.0) * dt),
        "time_span_at_0_s": float(np.count_nonzero(xi[rows] <= 1e-9) * dt),
        "time_span_at_1_s": float(np.count_nonzero(xi[rows] >= 1.0 - 1e-9) * dt),
        "time_span_rate_limit_s": float(np.count_nonzero(on_rate) * dt),
        "effort_elevator_rad2_s": float((du[rows, 0] ** 2).sum() * dt),
        "effort_throttle_pct2_s": float((du[rows, 1] ** 2).sum() * dt),
        "tv_elevator_rad": float(np.abs(np.diff(ce)).sum()),
        "tv_throttle_pct": float(np.abs(np.diff(ct)).sum()),
        "tv_span": float(moves.sum()),
        "stall_margin_rad": float(ALPHA_STALL_RAD - np.max(x[:, 1])),
        "min_airspeed_m_s": float(np.min(x[:, 0])),
        "max_airspeed_m_s": float(np.max(x[:, 0])),
        "min_alt_m": float(np.min(x[:, 4])),
        "max_alt_m": float(np.max(x[:, 4])),
        "final_span": float(xi[-1]),
        "flown_s": float(t[-1] - t[0]) if n else 0.0,
        "fallbacks": int((controller_stats or {}).get("fallbacks", 0) or 0),
    }
    m["failure_reason"] = _failure(m, x, events, scenario, v_params)
    m["failed"] = bool(m["failure_reason"])
    return m


def turbulent(scenario: Scenario) -> bool:
    """Whether the scenario flies in Dryden turbulence: no aircraft stays in the settle band there, so not
    settling is no failure in it (stall, limits and divergence still are)."""
    from .wind import wind_settings

    w = wind_settings(scenario.wind, scenario.name)
    return w is not None and w.turbulence is not None


def noisy(scenario: Scenario) -> bool:
    """Whether the plant adds actuator or sensor noise."""
    return any(v > 0 for v in vars(scenario.plant.noise).values())


def _failure(m: dict, x: np.ndarray, events: FlightEvents, scenario: Scenario, v_params: dict) -> str:
    """The first reason this flight failed, "" if it did not (order: docs/metrics.md)."""
    if events.failure:
        return events.failure
    if not np.isfinite(x).all():
        return "diverged: non-finite state"
    if m["stall_margin_rad"] < 0.0:
        return (
            f"stall: alpha reached {ALPHA_STALL_RAD - m['stall_margin_rad']:.3f} rad, beyond the model's "
            f"{ALPHA_STALL_RAD:g} rad"
        )
    v_lo, v_hi = vehicle_limit(v_params, "AIRSPEED_MIN"), vehicle_limit(v_params, "AIRSPEED_MAX")
    h_lo, h_hi = vehicle_limit(v_params, "ALT_MIN"), vehicle_limit(v_params, "ALT_MAX")
    if m["min_airspeed_m_s"] < v_lo - AIRSPEED_FLOOR_MARGIN_M_S:
        return (
            f"limits: airspeed fell to {m['min_airspeed_m_s']:.1f} m/s, more than "
            f"{AIRSPEED_FLOOR_MARGIN_M_S:g} m/s below AIRSPEED_MIN ({v_lo:g} m/s)"
        )
    if m["max_airspeed_m_s"] > v_hi + AIRSPEED_FLOOR_MARGIN_M_S:
        return f"limits: airspeed rose to {m['max_airspeed_m_s']:.1f} m/s, above AIRSPEED_MAX ({v_hi:g} m/s)"
    if m["min_alt_m"] < h_lo - ALT_MARGIN_M or m["max_alt_m"] > h_hi + ALT_MARGIN_M:
        return (
            f"limits: altitude {m['min_alt_m']:.0f}..{m['max_alt_m']:.0f} m left ALT_MIN..ALT_MAX "
            f"({h_lo:g}..{h_hi:g} m)"
        )
    if events.flown_s is not None and events.flown_s < scenario.duration_s - 1e-9:
        return f"stopped at {events.flown_s:.2f} s of {scenario.duration_s:g} s"
    if turbulent(scenario):
        return ""
    if noisy(scenario):  # white noise keeps the state jittering: judge the equilibrium by its mean
        v, h = m["final_mean_airspeed_error_m_s"], m["final_mean_alt_error_m"]
        if abs(v) > SETTLE_V_M_S or abs(h) > SETTLE_H_M:
            return (
                f"not settled: the last {FINAL_WINDOW_S:g} s average {v:+.2f} m/s, {h:+.2f} m from the last "
                f"target (band {SETTLE_V_M_S:g} m/s, {SETTLE_H_M:g} m)"
            )
        return ""
    if not math.isnan(m["settle_time_s"]):
        return ""
    return (
        f"not settled: ends {m['final_airspeed_error_m_s']:+.2f} m/s, {m['final_alt_error_m']:+.2f} m from the "
        f"last target (band {SETTLE_V_M_S:g} m/s, {SETTLE_H_M:g} m)"
    )


METRIC_KEYS = (
    "J",
    "J_total",
    "J_span_dev",
    "J_span_rate",
    "span_dev_int_s",
    "span_rate_int_1_s",
    "rms_airspeed_error_m_s",
    "max_airspeed_error_m_s",
    "rms_alt_error_m",
    "max_alt_error_m",
    "final_airspeed_error_m_s",
    "final_alt_error_m",
    "final_mean_airspeed_error_m_s",
    "final_mean_alt_error_m",
    "settle_time_s",
    "settle_time_max_s",
    "time_elevator_limit_s",
    "time_throttle_low_s",
    "time_throttle_high_s",
    "time_span_at_0_s",
    "time_span_at_1_s",
    "time_span_rate_limit_s",
    "effort_elevator_rad2_s",
    "effort_throttle_pct2_s",
    "tv_elevator_rad",
    "tv_throttle_pct",
    "tv_span",
    "stall_margin_rad",
    "min_airspeed_m_s",
    "max_airspeed_m_s",
    "min_alt_m",
    "max_alt_m",
    "final_span",
    "flown_s",
    "fallbacks",
    "failure_reason",
    "failed",
)


def empty_metrics(reason: str) -> dict:
    """The metrics of a flight that could not start (every number NaN, nothing flown), failed for ``reason``."""
    m: dict[str, float | str] = dict.fromkeys(METRIC_KEYS, math.nan)
    m.update(flown_s=0.0, fallbacks=0, failure_reason=reason, failed=True)
    return m
