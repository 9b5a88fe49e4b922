"""J of the shaped demands themselves (docs/controllers.md, "Why no controller wins 25 % on the large
manoeuvres"): the shaper run with the state on its own reference (perfect tracking).

Run: .venv/bin/python docs/results/reference_cost.py"""

import numpy as np

from autopilot import DEFAULT_AIRFRAME, data_path
from autopilot.controllers import FlightTarget
from autopilot.controllers.csdre import GAME_Q, GAME_R
from autopilot.params import ParamStore
from autopilot.shaping import TecsShaper
from autopilot.trim_cache import TrimCache
from gcs_tools.scenarios import load_scenario
from morph_core.airframe import load_airframe

af = load_airframe(data_path(DEFAULT_AIRFRAME))
tc = TrimCache(af)
for name in ("speed-step-30-50", "climb-descent-200", "combined-step"):
    s = load_scenario(name)
    p = ParamStore(None)
    [p.set(k, v) for k, v in s.vehicle_params]
    sh = TecsShaper(p.get, af)
    st = s.plant.initial
    x = (
        np.array([st.airspeed_m_s, st.alpha_rad, st.theta_rad, st.q_rad_s, st.alt_m])
        if hasattr(st, "airspeed_m_s")
        else None
    )
    if x is None:
        print(vars(st))
        break
    J = 0.0
    dt = 0.01
    n = int(round(s.duration_s / dt))
    for k in range(1, n + 1):
        t = k * dt
        tg = [g for g in s.targets if g.time_s <= t + 1e-9][-1]
        target = FlightTarget(tg.airspeed_m_s, tg.alt_m)
        trim = tc.get(target.airspeed_m_s, target.alt_m, s.xi_e).trim
        sh.shape(x, target, trim, t)
        smp = sh.sample
        x = np.array(smp.x_ref)
        dx = x - np.array(trim.state)
        du = np.array(smp.u_ref) - np.array(trim.inputs)
        J += 0.5 * (dx**2 @ np.array(GAME_Q) + du**2 @ np.array(GAME_R)) * dt
    print(name, f"J of the demands {J:.0f}")
