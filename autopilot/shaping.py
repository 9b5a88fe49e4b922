"""The reference shaper: rate-limited, energy-aware airspeed and altitude demands (TECS-like) for every controller.

A linear law handed a step (a 200 m climb, a 20 m/s speed change) answers with commands far outside its
linearization, and clipping the error it sees (the old ``ErrorClip``) makes equilibria that depend on the
clip. Here the target is reached through a **moving reference** the controller follows:

- per channel (airspeed V, altitude h) a demand r(t) with rate v(t): v moves towards
  ``sign(e) min(v_max, sqrt(2 a_max |e|))`` (e = target - r) by at most ``a_max`` per second, so the demand
  brakes onto the target and stops on it exactly; v_max is TECS_ACC_MAX for V (m/s^2), TECS_CLMB_MAX /
  TECS_SINK_MAX for h (m/s); a_max is TECS_JERK_MAX (m/s^3) and TECS_VERT_ACC (m/s^2);
- **energy-aware**: the specific total energy rate of the demands, E' = V_r V_r' + g h_r', stays within what
  the throttle can give at the demanded point: the trim throttle there (the autopilot's airframe file, at the
  span flown) leaves (1 - TECS_THR_MARGIN) of its headroom, E'_max = (1 - m) (THR_MAX - thr_e) T/% V_r / mass
  (and E'_min likewise with THR_MIN). When speed and height together ask for more, TECS_SPDWEIGHT shares
  what there is: 2 speed first, 0 height first, 1 half each (a share one does not use goes to the other);
- **feed-forward** (TECS: total energy rate to throttle, energy balance to pitch): the demanded point's trim
  minus the target's (elevator, throttle, alpha), the thrust of the demanded energy rate,
  m (V_r' + g sin gamma_r) / (T/% cos alpha_r) % of throttle, and the climb angle gamma_r = asin(h_r' / V_r) in
  the pitch demand; the reference state x_r = [V_r, alpha_r, alpha_r + gamma_r, gamma_r', h_r];
- **integral action** (TECS's integrators): while a channel's demand rests on its target, neither elevator
  nor throttle was saturated and the errors are small (INT_BAND), I' = (r - y) / TECS_INT_TAU on V and h
  (clamped to +-INT_MAX), so the flight's
  equilibrium is the target's even when the controller's trim is not the aircraft's (another airframe, a
  span stuck away from the design's, an actuator bias);
- **bounded errors**: the errors from the demands the controller sees are clipped to ERR_MAX_SPD and
  ERR_MAX_ALT, so a gust's large error is answered as one of that size (a linear law given a 30 m altitude
  error in severe turbulence trades its airspeed down to the stall);
- **stall protection** (TECS's underspeed: the airspeed wins over the height): a law holding its altitude in a
  lasting downdraft pitches up and trades its airspeed down to the stall (severe turbulence: 14 m/s of sink for
  seconds, the throttle already at 100 %). With the airspeed (low-passed over STALL_FILTER_S, so a passing
  horizontal gust does not count) below V_p = max(AIRSPEED_MIN, V_r - TECS_UNDERSPD), a factor p rises linearly
  to 1 at V_p - TECS_UNDERSPD. The protection engages while the throttle demand is beyond the demands' energy
  budget (trim + (1 - TECS_THR_MARGIN) of the headroom: no energy left to add), or once p reaches 1 whatever the
  throttle (a law that sees clipped errors may hold a part throttle while its airspeed runs out), and holds until
  the airspeed is back above V_p. Engaged, the controller sees (1 - p) of an altitude error below the demand (one
  above it unchanged), the throttle demand goes the fraction p of the way to THR_MAX, and the height integrator
  holds: at p = 1 the law is asked for no height at all, only for the airspeed, at full throttle, as TECS's
  underspeed does. TECS_UNDERSPD = 0 turns it off.

The controller sees x_c = x - x_r + x_e - I (x_e its own trim): the error from the moving reference, as if it
were the error from its trim, and the pipeline adds the feed-forward u_r - u_e to its demand
(:meth:`TecsShaper.feed_forward`). When the demand has reached the target and I = 0, x_c = x: the flight's
equilibrium is the target's whatever the step size.

Everything runs on the simulated time ``t_s`` the pipeline passes (never the wall clock): a lockstep flight
repeats exactly. The demands depend only on the initial state, the targets and the airframe file, not on
the controller: every controller flies the same demands.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields

from morph_core.airframe import Airframe
from morph_core.errors import TrimError
from morph_core.longitudinal import STATE_NAMES
from morph_core.simlink import ActuatorCommand, actuator_command
from morph_core.trim import TrimPoint, trim_level

from .controllers import FlightTarget

V, ALPHA, THETA, Q, H = (STATE_NAMES.index(n) for n in ("V", "alpha", "theta", "q", "h"))
ParamGetter = Callable[[str], float]

#: REF_MODE values: what the controller sees of the state
REF_MODES = ("off", "clip", "shape")
#: the integrators' bounds: about the old clipping's ERR_MAX_SPD, ERR_MAX_ALT (a trim mismatch larger than
#: this is a fault, not an offset to integrate away)
INT_MAX_V_M_S = 3.0
INT_MAX_H_M = 20.0
#: ... and they integrate only while the errors from the demands lie inside the ellipse of these half-axes
#: (both at once: a drag the file does not know shows as a 1.2 m/s airspeed error with the altitude held, and
#: must still be integrated): a steady offset is small and lasting, a gust's error large and passing
#: (integrating every error made moderate turbulence cost 60 % more)
INT_BAND_V_M_S = 2.0
INT_BAND_H_M = 5.0
#: trim table grid of the feed-forward (bilinear between nodes): airspeed, altitude
GRID_V_M_S = 1.0
GRID_H_M = 100.0
#: a gap in the simulated time longer than this (a plant restart, a disarmed spell) starts the demands afresh
RESTART_GAP_S = 1.0
#: the least energy rate the demands keep (as a climb rate, m/s), so they reach every target even where the
#: trim throttle leaves no headroom (the controller then lags them; the integrators wait for it)
ENERGY_FLOOR_M_S = 0.25
#: the low-pass of the airspeed the stall protection judges (s): longer than a gust's passing, shorter than the
#: seconds a downdraft takes to bleed the airspeed away
STALL_FILTER_S = 1.0
#: a demand this close to its target, at a rate this small, has arrived (then it is set to the target)
_ARRIVED = 1e-9


@dataclass(frozen=True)
class ShaperLimits:
    """The shaper's parameters, read from the vehicle's (units in the names; module docstring)."""

    accel_max_m_s2: float = 1.0
    jerk_max_m_s3: float = 0.5
    climb_max_m_s: float = 5.0
    sink_max_m_s: float = 5.0
    vert_acc_m_s2: float = 0.5
    speed_weight: float = 1.0
    throttle_margin: float = 0.3
    integrator_tau_s: float = 30.0
    throttle_min_pct: float = 0.0
    throttle_max_pct: float = 100.0
    elevator_limit_rad: float = 0.7
    err_max_v_m_s: float = 3.0
    err_max_h_m: float = 10.0
    underspeed_m_s: float = 2.0
    airspeed_min_m_s: float = 30.0


# the parameters of ShaperLimits, in its fields' order
LIMIT_PARAMS = (
    "TECS_ACC_MAX",
    "TECS_JERK_MAX",
    "TECS_CLMB_MAX",
    "TECS_SINK_MAX",
    "TECS_VERT_ACC",
    "TECS_SPDWEIGHT",
    "TECS_THR_MARGIN",
    "TECS_INT_TAU",
    "THR_MIN",
    "THR_MAX",
    "ELEV_LIMIT",
    "ERR_MAX_SPD",
    "ERR_MAX_ALT",
    "TECS_UNDERSPD",
    "AIRSPEED_MIN",
)


@dataclass(frozen=True)
class ReferenceSample:
    """The demands at one step: what the controller follows (SI; throttle in %).

    ``x_ref``: [V, alpha, theta, q, h] of the demanded point; ``u_ref``: its elevator and throttle (the
    controller's trim plus the feed-forward); ``airspeed_rate_m_s2``, ``climb_rate_m_s``: the demands' rates;
    ``energy_rate_w_kg`` their specific total energy rate and ``energy_rate_max_w_kg`` what the throttle allowed;
    ``integrator``: (I_V m/s, I_h m); ``arrived``: both demands rest on the target; ``stall_protection``: the
    factor p of the stall protection (0 off .. 1 the altitude error below the demand ignored)."""

    time_s: float
    x_ref: tuple[float, float, float, float, float]
    u_ref: tuple[float, float]
    airspeed_rate_m_s2: float
    climb_rate_m_s: float
    energy_rate_w_kg: float
    energy_rate_max_w_kg: float
    integrator: tuple[float, float]
    arrived: bool
    stall_protection: float = 0.0


def reference_sample(*values) -> ReferenceSample:
    """``ReferenceSample(*values)``, equal in every way, filled directly instead of through the frozen
    dataclass's ``object.__setattr__`` per field (the shaper makes one per step)."""
    sample = object.__new__(ReferenceSample)
    sample.__dict__.update(zip(_SAMPLE_FIELDS, values, strict=True))
    return sample


_SAMPLE_FIELDS = tuple(f.name for f in fields(ReferenceSample))


class _Channel:
    """One demand r with its rate v: braking onto the target (module docstring)."""

    __slots__ = ("r", "v")

    def __init__(self, r: float, v: float = 0.0):
        self.r, self.v = r, v

    def desired_rate(self, target: float, v_up: float, v_down: float, a_max: float, dt: float) -> float:
        e = target - self.r
        if e == 0.0:
            return 0.0
        if dt > 0:
            # the fastest rate from which braking at a_max per step (rate first, then the position) stops on
            # the target and not past it: n steps cover a dt^2 n (n + 1) / 2
            step = a_max * dt
            brake = 0.5 * step * (math.sqrt(1.0 + 8.0 * abs(e) / (step * dt)) - 1.0)
        else:
            brake = math.sqrt(2.0 * a_max * abs(e))
        return min(v_up, brake) if e > 0 else -min(v_down, brake)

    def advance(self, target: float, v_des: float, a_max: float, dt: float) -> None:
        step = a_max * dt
        v_new = self.v + max(-step, min(step, v_des - self.v))
        r_new = self.r + v_new * dt
        arrived = (target - self.r) * (target - r_new) <= 0.0 or abs(target - r_new) <= _ARRIVED * max(1.0, abs(target))
        if arrived and abs(self.v) <= step * (1.0 + 1e-9):
            self.r, self.v = target, 0.0  # on it, and the rate stops within the acceleration limit
            return
        self.r, self.v = r_new, v_new

    def at(self, target: float) -> bool:
        return self.r == target and self.v == 0.0


class _TrimTable:
    """Trims of the airframe file on a (V, h) grid at one span, bilinear between nodes: alpha, elevator,
    throttle. A node without a trim takes the nearest one that has (the demands pass there only briefly)."""

    def __init__(self, airframe: Airframe, xi: float):
        self.airframe, self.xi = airframe, xi
        self._nodes: dict[tuple[int, int], tuple[float, float, float] | None] = {}
        self._cell: tuple[int, int] | None = None
        self._corners: tuple[tuple[float, float, float] | None, ...] = ()

    def _node(self, i: int, j: int) -> tuple[float, float, float] | None:
        key = (i, j)
        if key not in self._nodes:
            try:
                t = trim_level(self.airframe, i * GRID_V_M_S, j * GRID_H_M, self.xi)
                self._nodes[key] = (t.alpha_rad, t.elevator_rad, t.throttle_pct)
            except TrimError:
                self._nodes[key] = None
        return self._nodes[key]

    def at(self, airspeed_m_s: float, alt_m: float) -> tuple[float, float, float] | None:
        fv, fh = airspeed_m_s / GRID_V_M_S, alt_m / GRID_H_M
        i, j = math.floor(fv), math.floor(fh)
        if (i, j) != self._cell:
            self._cell = (i, j)
            self._corners = tuple(self._node(i + a, j + b) for a in (0, 1) for b in (0, 1))
        sv, sh = fv - i, fh - j
        c00, c01, c10, c11 = self._corners
        if c00 is not None and c01 is not None and c10 is not None and c11 is not None:
            w00, w01, w10, w11 = (1 - sv) * (1 - sh), (1 - sv) * sh, sv * (1 - sh), sv * sh
            alpha, elev, thr = (w00 * a + w01 * b + w10 * c + w11 * d for a, b, c, d in zip(c00, c01, c10, c11))
            return alpha, elev, thr
        good = [
            (c, w)
            for c, w in zip(self._corners, ((1 - sv) * (1 - sh), (1 - sv) * sh, sv * (1 - sh), sv * sh))
            if c is not None
        ]
        if not good:
            return None
        total = sum(w for _, w in good)
        if total <= 0:
            return good[0][0]
        alpha, elev, thr = (sum(c[k] * w for c, w in good) / total for k in range(3))
        return alpha, elev, thr


class TecsShaper:
    """The moving reference of the module docstring, one per vehicle. ``param`` reads the vehicle's parameters
    at every step (a change applies at once); ``airframe`` is the autopilot's file (trims, mass, thrust)."""

    def __init__(self, param: ParamGetter, airframe: Airframe):
        self.param, self.airframe = param, airframe
        self._tables: dict[float, _TrimTable] = {}
        self._there: dict[
            tuple[int, float, float], tuple[float, float, float] | None
        ] = {}  # the target's point in a table
        self.sample: ReferenceSample | None = None  # the last step's demands (None before the first)
        self.restarts = 0
        self._lim = ShaperLimits()
        self._lim_values: tuple[float, ...] = ()
        self._reset()

    def _reset(self) -> None:
        self._t: float | None = None
        self._speed: _Channel | None = None
        self._alt: _Channel | None = None
        self._i_v = self._i_h = 0.0
        self._v_filtered: float | None = None
        self._throttle_high = self._underspeed = False
        self._saturated = False
        self._u_ff = (0.0, 0.0)
        self._key = None

    def reset(self) -> None:
        """Start the demands afresh from the next state (the next flight, a new mode of shaping)."""
        self._reset()
        self.sample = None

    def _table(self, xi: float) -> _TrimTable:
        key = round(xi, 6)
        if key not in self._tables:
            self._tables[key] = _TrimTable(self.airframe, key)
        return self._tables[key]

    # --- the reference stage ------------------------------------------------------------
    def shape(
        self, x: Sequence[float], target: FlightTarget | None, trim: TrimPoint | None, t_s: float
    ) -> Sequence[float]:
        if trim is None or target is None or not math.isfinite(t_s) or not all(map(math.isfinite, x)):
            return x
        lim = self._limits()
        if self._t is None or t_s < self._t or t_s - self._t > RESTART_GAP_S:
            if self._t is not None:
                self.restarts += 1
            self._reset()
            gamma = x[THETA] - x[ALPHA]  # air-relative flight path angle
            climb = max(-lim.sink_max_m_s, min(lim.climb_max_m_s, x[V] * math.sin(gamma)))
            self._speed, self._alt = _Channel(x[V]), _Channel(x[H], climb)
            self._t = t_s
        dt = t_s - self._t
        self._t = t_s
        v_t, h_t = trim.airspeed_m_s, trim.alt_m
        sp, al = self._speed, self._alt
        assert sp is not None and al is not None  # set with self._t above
        g = self.airframe.gravity_m_s2
        e_max = math.nan
        d_alpha = d_elev = d_thr = gamma_r = gamma_rate = 0.0
        if not (sp.at(v_t) and al.at(h_t)):  # at rest on the target nothing below moves
            table = self._table(target.xi if target.xi is not None else trim.xi)
            m, per_pct = self.airframe.mass_kg, self.airframe.thrust_per_pct_N
            # desired rates, then the energy the throttle can give at the demanded point
            v_rate = sp.desired_rate(v_t, lim.accel_max_m_s2, lim.accel_max_m_s2, lim.jerk_max_m_s3, dt)
            h_rate = al.desired_rate(h_t, lim.climb_max_m_s, lim.sink_max_m_s, lim.vert_acc_m_s2, dt)
            here = table.at(sp.r, al.r)
            if here is not None:
                keep = 1.0 - lim.throttle_margin
                floor = g * ENERGY_FLOOR_M_S
                e_max = max(floor, keep * (lim.throttle_max_pct - here[2]) * per_pct * sp.r / m)
                e_min = min(-floor, keep * (lim.throttle_min_pct - here[2]) * per_pct * sp.r / m)
                v_rate, h_rate = _share_energy(sp.r * v_rate, g * h_rate, e_max, e_min, lim.speed_weight / 2.0)
                v_rate, h_rate = v_rate / sp.r, h_rate / g
            climb_before = al.v
            sp.advance(v_t, v_rate, lim.jerk_max_m_s3, dt)
            al.advance(h_t, h_rate, lim.vert_acc_m_s2, dt)
            gamma_r = math.asin(max(-1.0, min(1.0, al.v / sp.r)))
            gamma_rate = ((al.v - climb_before) / dt / sp.r) if dt > 0 else 0.0
            # feed-forward: the demanded point's trim minus the target's, and the thrust of the energy rate
            key = (id(table), v_t, h_t)
            if key in self._there:
                there = self._there[key]
            else:
                there = self._there[key] = table.at(v_t, h_t)
            if here is not None and there is not None:  # here: before this step's advance (10 ms old)
                d_alpha, d_elev, d_thr = here[0] - there[0], here[1] - there[1], here[2] - there[2]
            d_thr += m * (sp.v + g * math.sin(gamma_r)) / (per_pct * math.cos(trim.alpha_rad + d_alpha))
        alpha_r = trim.alpha_rad + d_alpha
        self._u_ff = (d_elev, d_thr)
        protect = self._stall_protection(x[V], sp.r, dt, lim)
        # integral action on a demand at rest, unless the last command saturated (conditional integration)
        tau = lim.integrator_tau_s
        if tau > 0 and dt > 0 and not self._saturated:
            e_v, e_h = sp.r - x[V], al.r - x[H]
            if (e_v / INT_BAND_V_M_S) ** 2 + (e_h / INT_BAND_H_M) ** 2 < 1.0:
                if sp.at(v_t):
                    self._i_v = max(-INT_MAX_V_M_S, min(INT_MAX_V_M_S, self._i_v + e_v * dt / tau))
                if al.at(h_t) and protect == 0.0:
                    self._i_h = max(-INT_MAX_H_M, min(INT_MAX_H_M, self._i_h + e_h * dt / tau))
        elif tau <= 0:
            self._i_v = self._i_h = 0.0
        x_ref = (sp.r, alpha_r, alpha_r + gamma_r, gamma_rate, al.r)
        self.sample = reference_sample(
            t_s,
            x_ref,
            (trim.elevator_rad + d_elev, trim.throttle_pct + d_thr),
            sp.v,
            al.v,
            sp.r * sp.v + g * al.v,
            e_max,
            (self._i_v, self._i_h),
            sp.at(v_t) and al.at(h_t),
            protect,
        )
        # the errors from the demands, bounded (ERR_MAX_SPD, ERR_MAX_ALT): a gust's error is answered at most as
        # one of that size, so a linear law never trades the airspeed away for a large altitude error
        e_v, e_h = x[V] - sp.r - self._i_v, x[H] - al.r - self._i_h
        if lim.err_max_v_m_s > 0:
            e_v = max(-lim.err_max_v_m_s, min(lim.err_max_v_m_s, e_v))
        if lim.err_max_h_m > 0:
            e_h = max(-lim.err_max_h_m, min(lim.err_max_h_m, e_h))
        if e_h < 0.0:  # below the demand: the climb it asks for yields to the airspeed (stall protection)
            e_h *= 1.0 - protect
        return (v_t + e_v, x[ALPHA] - d_alpha, x[THETA] - d_alpha - gamma_r, x[Q] - gamma_rate, h_t + e_h)

    def _limits(self) -> ShaperLimits:
        """The parameters now (a change applies at once); a new ShaperLimits only when one changed."""
        values = tuple(map(self.param, LIMIT_PARAMS))
        if values != self._lim_values:
            self._lim, self._lim_values = ShaperLimits(*values), values
        return self._lim

    def _stall_protection(self, airspeed_m_s: float, demand_m_s: float, dt: float, lim: ShaperLimits) -> float:
        """The stall protection's factor p (module docstring) for the measured airspeed, the low-pass stepped."""
        vf = self._v_filtered
        vf = airspeed_m_s if vf is None else vf + dt / (STALL_FILTER_S + dt) * (airspeed_m_s - vf)
        self._v_filtered = vf
        band = lim.underspeed_m_s
        if band <= 0:
            return 0.0
        start = max(lim.airspeed_min_m_s, demand_m_s - band)
        p = max(0.0, min(1.0, (start - vf) / band))
        # TECS's underspeed: engaged when slow with the throttle beyond what the demands' energy budget leaves
        # (trim + (1 - TECS_THR_MARGIN) of the headroom: the energy is short), or at p = 1 whatever the throttle
        # (a law that sees clipped errors may hold a part throttle while its airspeed runs out), held until the
        # airspeed is back above V_p
        self._underspeed = p > 0.0 and (self._underspeed or self._throttle_high or p >= 1.0)
        return p if self._underspeed else 0.0

    def feed_forward(self, cmd: ActuatorCommand, t_s: float) -> ActuatorCommand:
        """The controller's demand plus the reference's feed-forward; notes whether it saturates elevator or
        throttle (the integrators then hold)."""
        if self.sample is None or self.sample.time_s != t_s:
            return cmd
        e, t = cmd.elevator_rad + self._u_ff[0], cmd.throttle_pct + self._u_ff[1]
        lim = self._lim
        p = self.sample.stall_protection
        if p > 0.0 and t < lim.throttle_max_pct:  # TECS's underspeed: the throttle goes to THR_MAX (at p = 1)
            t += p * (lim.throttle_max_pct - t)
        self._saturated = not (abs(e) < lim.elevator_limit_rad and lim.throttle_min_pct < t < lim.throttle_max_pct)
        trim_thr = self.sample.u_ref[1]
        self._throttle_high = t >= trim_thr + (1.0 - lim.throttle_margin) * (lim.throttle_max_pct - trim_thr)
        return actuator_command(e, t, cmd.xi)


def _share_energy(e_speed: float, e_height: float, e_max: float, e_min: float, speed_share: float):
    """The two channels' specific energy rates (W/kg) within [e_min, e_max]: each is sure of its share of what
    there is (``speed_share`` for speed, the rest for height), and a share one does not need goes to the other."""
    total = e_speed + e_height
    if e_min <= total <= e_max:
        return e_speed, e_height
    avail = e_max if total > e_max else e_min
    sign = 1.0 if avail >= 0 else -1.0
    # work in the direction of the shortage: both rates as positive amounts of the scarce energy
    s, h, a = e_speed * sign, e_height * sign, abs(avail)
    s_new = min(s, max(speed_share * a, a - h))
    h_new = min(h, a - s_new)
    return s_new * sign, h_new * sign


class ReferenceSelect:
    """The vehicle's reference stage: REF_MODE picks, at every step, 0 none (the controller sees the state, as
    the paper's controllers do), 1 the error clipping (ERR_MAX_SPD, ERR_MAX_ALT) or 2 the moving reference of
    :class:`TecsShaper` (the default). Switching to the shaper starts its demands from the state then."""

    def __init__(self, param: ParamGetter, airframe: Airframe):
        from .pipeline import ErrorClip, NoShaping

        self.param = param
        self.tecs = TecsShaper(param, airframe)
        self._stages = (NoShaping(), ErrorClip(param), self.tecs)
        self._mode = int(param("REF_MODE"))

    @property
    def stage(self):
        mode = int(self.param("REF_MODE"))
        if mode != self._mode:
            self._mode = mode
            self.tecs.reset()
        return self._stages[mode]

    def shape(self, x, target, trim, t_s):
        return self.stage.shape(x, target, trim, t_s)

    def feed_forward(self, cmd: ActuatorCommand, t_s: float) -> ActuatorCommand:
        return self._stages[self._mode].feed_forward(cmd, t_s)

    def reset(self) -> None:
        self.tecs.reset()
