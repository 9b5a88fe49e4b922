"""Why ``csdre_paper`` fails on this aircraft, in numbers (``morph-gcs scenario explain-csdre``).

The paper's game lets the morphing player choose the whole drift coefficient vector a (B_a = Phi(x)):
the game believes it can move V', alpha' and q' independently. The wing moves the drift along one
direction only, d f / d xi (the span), and the controller turns the player's request into a span by
projecting it on that direction. So, with the vehicle's own csdre_paper (default parameters, the
learned model's trim) at the paper's x_n(0) and at the trim:

1. the request: Phi(x_n) delta with delta = -K_a (x_n - x_e), the change of x_n' the morphing player
   asks for, against what the span it is turned into delivers, d f / d xi (xi_cmd - xi_e), and the most
   the span's whole travel could deliver on each row;
2. the flight player's gains K_u, above all the throttle's on the airspeed error, against the LQR of
   the same weights on the same model (the game's own fallback, which flies the flight player alone);
3. the closed loop the game believes in, A - S_u P_u - S_a P_a, against the one that is flown, the
   same A and K_u with the span's real feedback d f / d xi (d xi / d x) in place of the morphing
   player's: their poles and slowest time constants.
"""

from __future__ import annotations

import os
import platform
import time
from pathlib import Path

import numpy as np

from autopilot.controllers import FlightTarget
from autopilot.controllers.nash import GameProblem, solve_nash
from autopilot.trim_cache import TrimCache

from .controllers import param_store, vehicle_params
from .flight import _design_airframe, load_model

X0 = (35.0, 0.1968, 0.1729, 0.0, 4990.0)  # the paper's x_n(0)
TARGET = FlightTarget(40.0, 5000.0)
ROWS = ("V_m_s2", "alpha_rad_s", "theta_rad_s", "q_rad_s2", "h_m_s")  # units of x_n' per state


def _poles(A: np.ndarray) -> dict:
    ev = np.linalg.eigvals(A)
    ev = ev[np.argsort(ev.real)]
    slow = float(ev.real.max())
    return {
        "poles": [[float(e.real), float(e.imag)] for e in ev],
        "slowest_real_1_s": slow,
        "time_constant_s": -1.0 / slow if slow < 0 else float("inf"),
    }


def _at(ctl, model, x_n: np.ndarray) -> dict:
    """The game and the flown loop at the state x_n (module docstring)."""
    x_e = np.array(ctl.trim.state)
    dx = x_n - x_e
    pt = ctl.sdc.at(x_n)
    prob = GameProblem(pt.A, pt.Bu, pt.Ba, ctl.Q, ctl.Q, ctl.R, ctl.Ra)
    sol = solve_nash(prob, None, eps=1e-12, max_iter=1000)
    delta = -sol.Ka @ dx
    xi_e = ctl.trim.xi
    xi_cmd = ctl.sdc.span_command(x_n, delta)
    dfdxi = np.asarray(model.drift_span_derivative(x_n, xi_e), dtype=float)
    # the span command is affine in delta (the projection): its slope, one unit vector at a time
    h = 1e-6
    dxi_ddelta = np.array([(ctl.sdc.span_command(x_n, h * e) - xi_e) / h for e in np.eye(len(delta))])
    k_span = -(dxi_ddelta @ sol.Ka)  # the span's realized feedback d xi / d x
    believed = prob.A - prob.S[0] @ sol.Pu - prob.S[1] @ sol.Pa
    flown = pt.A - pt.Bu @ sol.Ku + np.outer(dfdxi, k_span)
    lqr = ctl.K_lqr
    return {
        "state": [float(v) for v in x_n],
        "nash_converged": bool(sol.converged),
        "nash_iterations": sol.iterations,
        "requested_dx_dt": dict(zip(ROWS, map(float, pt.Ba @ delta))),
        "span_command": float(xi_cmd),
        "delivered_dx_dt": dict(zip(ROWS, map(float, dfdxi * (xi_cmd - xi_e)))),
        "deliverable_range_dx_dt": {
            r: sorted((float(d * (0.0 - xi_e)), float(d * (1.0 - xi_e)))) for r, d in zip(ROWS, dfdxi)
        },
        "throttle_gain_pct_per_m_s": float(sol.Ku[1, 0]),
        "lqr_throttle_gain_pct_per_m_s": float(lqr[1, 0]),
        "elevator_gain_rad_per_rad": float(sol.Ku[0, 2]),
        "lqr_elevator_gain_rad_per_rad": float(lqr[0, 2]),
        "K_u": sol.Ku.tolist(),
        "K_lqr": lqr.tolist(),
        "believed_loop": _poles(believed),
        "flown_loop": _poles(flown),
        "flight_player_alone_loop": _poles(pt.A - pt.Bu @ sol.Ku),
    }


def explain(model: Path | None = None) -> dict:
    """The numbers of the module docstring for the shipped (or the given) model, at x_n(0) and at the trim."""
    from autopilot.vehicle import build_controller  # the vehicle's own construction of it

    m = load_model(model)
    ctl = build_controller(param_store(vehicle_params("csdre_paper", {})), TrimCache(_design_airframe()), m)
    trim = ctl.set_target(TARGET)
    return {
        "what": "csdre_paper at the paper's x_n(0) and at the trim of its target",
        "model": m.digest[:12],
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
        "target": [TARGET.airspeed_m_s, TARGET.alt_m],
        "trim": trim.as_dict(),
        "xi_e": trim.xi,
        "at_x0": _at(ctl, m, np.array(X0)),
        "at_trim": _at(ctl, m, np.array(trim.state)),
    }


def _row(d: dict, key: str) -> str:
    return f"{d[key]['V_m_s2']:+.3g} m/s^2, {d[key]['q_rad_s2']:+.3g} rad/s^2"


def markdown(r: dict) -> str:
    a, t = r["at_x0"], r["at_trim"]
    rng = a["deliverable_range_dx_dt"]
    lines = [
        f"csdre_paper, model {r['model']}, {r['date']}, {r['machine']['cpus']} CPUs:",
        "",
        f"- At x_n(0) the morphing player asks for dV' and dq' = {_row(a, 'requested_dx_dt')}; the span it is "
        f"turned into ({a['span_command']:.3f}) delivers {_row(a, 'delivered_dx_dt')} (its whole travel, 0 to 1, "
        f"could deliver dV' in [{rng['V_m_s2'][0]:+.3g}, {rng['V_m_s2'][1]:+.3g}] m/s^2 and dq' in "
        f"[{rng['q_rad_s2'][0]:+.3g}, {rng['q_rad_s2'][1]:+.3g}] rad/s^2).",
        f"- The flight player, counting on that help, keeps a throttle gain of "
        f"{a['throttle_gain_pct_per_m_s']:.3g} %/(m/s) at x_n(0) ({t['throttle_gain_pct_per_m_s']:.3g} at the trim); "
        f"the LQR of the same weights on the same model has {a['lqr_throttle_gain_pct_per_m_s']:.3g}.",
        f"- The game believes its closed loop has poles with real parts "
        f"{', '.join(f'{p[0]:.2f}' for p in a['believed_loop']['poles'])} 1/s (slowest time constant "
        f"{a['believed_loop']['time_constant_s']:.2f} s); the loop flown with the span's real effect has a "
        f"slowest time constant of {a['flown_loop']['time_constant_s']:.1f} s with the gains of x_n(0) and "
        f"{t['flown_loop']['time_constant_s']:.1f} s with the gains of the trim (the game believes "
        f"{t['believed_loop']['time_constant_s']:.2f} s there).",
        "",
    ]
    return "\n".join(lines)
