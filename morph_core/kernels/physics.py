"""The plant's physics step, compiled: actuators (lags, rate limit, noise) and RK4 of eq. (1).

Bit for bit the numpy/math path of :mod:`morph_core.longitudinal` and
``sitl_plant.plant``: every expression keeps Python's order of operations (left to right,
no reassociation, no fused multiply-add: numba compiles without fastmath), the
transcendental functions are the same C library's (``sin``, ``cos``, ``exp``, ``pow``), and
``min``/``max`` are written out with Python's rule (the first argument wins a tie or a NaN).
The noise draws stay numpy's: the caller draws them (in blocks, which gives the same
stream as drawing eight per step) and passes the step's eight in.

Layouts (lengths derived from the name tuples, one place):

- airframe constants ``AIRFRAME_FIELDS`` then the Table III fits, 4 terms per coefficient in
  ``AERO_COEFFICIENTS`` order (:func:`airframe_constants`);
- actuator settings ``ACTUATOR_FIELDS`` (:func:`actuator_constants`);
- the work vector ``WORK_FIELDS``: actuator positions, demand, applied positions, sensor
  noise, the state [V, alpha, theta, q, h, track] and the candidate next state;
- one buffer holds all of them and a block of ``DRAW_BLOCK`` steps' noise draws
  (:func:`new_buffer`): one array argument is most of what a call from Python costs here
  (about 0.15 us per array), and the kernel's own work is about 0.6 us.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..airframe import AERO_COEFFICIENTS, Airframe
from ..geo import EARTH_RADIUS_M

AIRFRAME_FIELDS = (
    "mass_kg",
    "gravity_m_s2",
    "Iy_kg_m2",
    "wing_area_m2",
    "chord_m",
    "thrust_per_pct_N",
    "rho0_kg_m3",
    "h_scale_km",
    "rho_exponent",
    "a_coeff",
    "T0_K",
    "lapse_K_km",
)
_N_AF = len(AIRFRAME_FIELDS)
(_M, _G, _IY, _S, _C, _T, _RHO0, _HS, _NEXP, _AC, _T0, _LAPSE) = range(_N_AF)
_FIT = {name: _N_AF + 4 * i for i, name in enumerate(AERO_COEFFICIENTS)}  # const, h_km, mach, xi
_CL0, _CLA, _CLDE, _CLQ = (_FIT[k] for k in ("CL0", "CLa", "CLde", "CLq"))
_CD0, _CDA, _CDA2 = (_FIT[k] for k in ("CD0", "CDa", "CDa2"))
_CM0, _CMA, _CMDE, _CMQ = (_FIT[k] for k in ("CM0", "CMa", "CMde", "CMq"))
N_AIRFRAME = _N_AF + 4 * len(AERO_COEFFICIENTS)

ACTUATOR_FIELDS = (
    "elevator_limit_rad",
    "throttle_min_pct",
    "throttle_max_pct",
    "span_rate_limit_per_s",
    "elevator_lag_s",
    "throttle_lag_s",
    "span_lag_s",
    "noise_elevator_rad",
    "noise_throttle_pct",
    "noise_span",
    "noise_airspeed_m_s",
    "noise_alpha_rad",
    "noise_theta_rad",
    "noise_q_rad_s",
    "noise_alt_m",
    "noisy",
    "xi_fixed",
    "has_xi_fixed",
    "step_s",
)
(
    _ELIM,
    _TMIN,
    _TMAX,
    _SRATE,
    _ELAG,
    _TLAG,
    _SLAG,
    _NE,
    _NT,
    _NX,
    _NV,
    _NA,
    _NTH,
    _NQ,
    _NH,
    _NOISY,
    _SFIX,
    _HAS_SFIX,
    _DT,
) = range(len(ACTUATOR_FIELDS))
N_ACTUATOR = len(ACTUATOR_FIELDS)

WORK_FIELDS = (
    "pos_elevator",
    "pos_throttle",
    "pos_span",
    "demand_elevator",
    "demand_throttle",
    "demand_span",
    "applied_elevator",
    "applied_throttle",
    "applied_span",
    "noise_V",
    "noise_alpha",
    "noise_theta",
    "noise_q",
    "noise_h",
    "V",
    "alpha",
    "theta",
    "q",
    "h",
    "track",
    "next_V",
    "next_alpha",
    "next_theta",
    "next_q",
    "next_h",
    "next_track",
)
W_POS, W_DEMAND, W_APPLIED, W_NOISE, W_Y, W_NEXT = (
    WORK_FIELDS.index(k) for k in ("pos_elevator", "demand_elevator", "applied_elevator", "noise_V", "V", "next_V")
)
N_WORK = len(WORK_FIELDS)
N_DRAWS = 8  # per noisy step: 3 actuator, 5 sensor
DRAW_BLOCK = 256  # steps of noise draws held in the buffer

B_AIRFRAME = 0
B_ACTUATOR = B_AIRFRAME + N_AIRFRAME
B_WORK = B_ACTUATOR + N_ACTUATOR
B_DRAWS = B_WORK + N_WORK
N_BUFFER = B_DRAWS + DRAW_BLOCK * N_DRAWS


def airframe_constants(af: Airframe) -> np.ndarray:
    c = [float(getattr(af, k)) for k in AIRFRAME_FIELDS]
    for name in AERO_COEFFICIENTS:
        fit = af.aero[name]
        c += [fit.const, fit.h_km, fit.mach, fit.xi]
    return np.array(c, dtype=np.float64)


def actuator_constants(actuators, noise, xi_fixed: float | None, step_s: float) -> np.ndarray:
    """``actuators``/``noise``: the plant's ActuatorSettings and NoiseSettings (duck-typed: this
    package does not import the plant)."""
    a = [
        actuators.elevator_limit_rad,
        actuators.throttle_min_pct,
        actuators.throttle_max_pct,
        actuators.span_rate_limit_per_s,
        actuators.elevator_lag_s,
        actuators.throttle_lag_s,
        actuators.span_lag_s,
        *noise.actuator_std,
        *noise.sensor_std,
    ]
    noisy = any(v > 0 for v in vars(noise).values())
    a += [
        1.0 if noisy else 0.0,
        0.0 if xi_fixed is None else float(xi_fixed),
        0.0 if xi_fixed is None else 1.0,
        float(step_s),
    ]
    return np.array(a, dtype=np.float64)


def new_buffer(af: Airframe, actuators, noise, xi_fixed: float | None, step_s: float) -> np.ndarray:
    """The kernel's one buffer: constants filled in, work and draws zero."""
    buf = np.zeros(N_BUFFER)
    buf[B_AIRFRAME:B_ACTUATOR] = airframe_constants(af)
    buf[B_ACTUATOR:B_WORK] = actuator_constants(actuators, noise, xi_fixed, step_s)
    return buf


@njit(cache=True)
def _py_min(a, b):
    return b if b < a else a  # Python's min(a, b): a on a tie or when b is NaN


@njit(cache=True)
def _py_max(a, b):
    return b if b > a else a


@njit(cache=True)
def _fit(c, k, h_km, mach, xi):
    return c[k] + c[k + 1] * h_km + c[k + 2] * mach + c[k + 3] * xi


@njit(cache=True)
def _atmosphere(c, h):
    """Density and speed of sound: longitudinal.atmosphere, term by term."""
    h_km = h / 1000.0
    return c[_RHO0] * (1.0 - h_km / c[_HS]) ** c[_NEXP], c[_AC] * math.sqrt(c[_T0] - c[_LAPSE] * h_km)


@njit(cache=True)
def _forces(c, V, alpha, q, h, de, thr, xi):
    """Thrust, lift, drag, moment and the density: longitudinal.forces, term by term."""
    h_km = h / 1000.0
    rho, sound = _atmosphere(c, h)
    mach = V / sound
    qbar_S = 0.5 * rho * V * V * c[_S]
    rate = c[_C] / (2.0 * V) * q
    CL = (
        _fit(c, _CL0, h_km, mach, xi)
        + _fit(c, _CLA, h_km, mach, xi) * alpha
        + _fit(c, _CLDE, h_km, mach, xi) * de
        + _fit(c, _CLQ, h_km, mach, xi) * rate
    )
    CD = (
        _fit(c, _CD0, h_km, mach, xi)
        + _fit(c, _CDA, h_km, mach, xi) * alpha
        + _fit(c, _CDA2, h_km, mach, xi) * alpha * alpha
    )
    CM = (
        _fit(c, _CM0, h_km, mach, xi)
        + _fit(c, _CMA, h_km, mach, xi) * alpha
        + _fit(c, _CMDE, h_km, mach, xi) * de
        + _fit(c, _CMQ, h_km, mach, xi) * rate
    )
    return c[_T] * thr, qbar_S * CL, qbar_S * CD, qbar_S * c[_C] * CM, rho


# sensors(): io[0:3] the inputs home latitude, longitude (deg) and heading (rad); io[3:12] the outputs
IO_HOME_LAT, IO_HOME_LON, IO_HEADING = 0, 1, 2
N_IO = 12
RHO_SEA_LEVEL = 1.225  # kg/m^3: morph_core.simlink's, for the indicated airspeed (a test checks)


@njit(cache=True)
def sensors(c, io, V, alpha, theta, q, h, V_k, alpha_k, track, de, thr, xi):
    """What Plant.sample derives from the state beside the noisy state itself, term by term as its
    Python: io[3:12] = latitude, longitude (deg), NED velocity (m/s, inertial), body specific force
    (m/s^2, from the air-relative state and the applied inputs ``de``, ``thr``, ``xi``) and the
    indicated airspeed (m/s)."""
    heading = io[IO_HEADING]
    lat0 = io[IO_HOME_LAT]
    north, east = track * math.cos(heading), track * math.sin(heading)
    io[3] = lat0 + math.degrees(north / EARTH_RADIUS_M)
    io[4] = io[IO_HOME_LON] + math.degrees(east / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
    gamma = theta - alpha_k
    horizontal = V_k * math.cos(gamma)
    io[5], io[6], io[7] = horizontal * math.cos(heading), horizontal * math.sin(heading), -V_k * math.sin(gamma)
    thrust, lift, drag, _moment, rho = _forces(c, V, alpha, q, h, de, thr, xi)
    ca, sa = math.cos(alpha), math.sin(alpha)
    m = c[_M]
    io[8], io[9], io[10] = (thrust + lift * sa - drag * ca) / m, 0.0, (-lift * ca - drag * sa) / m
    io[11] = V * math.sqrt(rho / RHO_SEA_LEVEL)


@njit(cache=True)
def derivatives(c, V, alpha, theta, q, h, de, thr, xi):
    """x_n' (5 values) and the along-track ground speed: longitudinal.derivatives, term by term."""
    thrust, lift, drag, moment, _rho = _forces(c, V, alpha, q, h, de, thr, xi)
    m, g = c[_M], c[_G]
    gamma = theta - alpha
    return (
        (thrust * math.cos(alpha) - drag) / m - g * math.sin(gamma),
        -(thrust * math.sin(alpha) + lift) / (m * V) + q + g * math.cos(gamma) / V,
        q,
        moment / c[_IY],
        V * math.sin(gamma),
        V * math.cos(theta - alpha),
    )


@njit(cache=True)
def rk4(c, y0, y1, y2, y3, y4, de, thr, xi, h):
    """One classical RK4 step of [V, alpha, theta, q, h] (plant.rk4_step's order of operations), and
    the track's increment over it (added to the track by the caller, as a + h/6 (...) is)."""
    half = 0.5 * h
    a0, a1, a2, a3, a4, a5 = derivatives(c, y0, y1, y2, y3, y4, de, thr, xi)
    b0, b1, b2, b3, b4, b5 = derivatives(
        c, y0 + half * a0, y1 + half * a1, y2 + half * a2, y3 + half * a3, y4 + half * a4, de, thr, xi
    )
    c0, c1, c2, c3, c4, c5 = derivatives(
        c, y0 + half * b0, y1 + half * b1, y2 + half * b2, y3 + half * b3, y4 + half * b4, de, thr, xi
    )
    d0, d1, d2, d3, d4, d5 = derivatives(
        c, y0 + h * c0, y1 + h * c1, y2 + h * c2, y3 + h * c3, y4 + h * c4, de, thr, xi
    )
    s = h / 6.0
    return (
        y0 + s * (a0 + 2.0 * b0 + 2.0 * c0 + d0),
        y1 + s * (a1 + 2.0 * b1 + 2.0 * c1 + d1),
        y2 + s * (a2 + 2.0 * b2 + 2.0 * c2 + d2),
        y3 + s * (a3 + 2.0 * b3 + 2.0 * c3 + d3),
        y4 + s * (a4 + 2.0 * b4 + 2.0 * c4 + d4),
        s * (a5 + 2.0 * b5 + 2.0 * c5 + d5),
    )


@njit(cache=True)
def derivatives_in_wind(c, V, alpha, theta, q, h, de, thr, xi, wx, wz):
    """x_k' of the inertial state in a wind held over the step (5 values) and the along-track ground
    speed: longitudinal.derivatives_in_wind, term by term (``math.hypot`` is numba's, which may differ
    from CPython's correctly rounded one in the last bit: the wind step is the same to rounding)."""
    gamma = theta - alpha
    cg, sg = math.cos(gamma), math.sin(gamma)
    vx, vz = V * cg - wx, V * sg - wz
    V_a = math.hypot(vx, vz)
    thrust, lift, drag, moment, _rho = _forces(c, V_a, theta - math.atan2(vz, vx), q, h, de, thr, xi)
    m, g = c[_M], c[_G]
    ca, sa = vx / V_a, vz / V_a
    ax = (thrust * math.cos(theta) - drag * ca - lift * sa) / m
    az = (thrust * math.sin(theta) - drag * sa + lift * ca) / m - g
    gamma_dot = (az * cg - ax * sg) / V
    return ax * cg + az * sg, q - gamma_dot, q, moment / c[_IY], V * sg, V * math.cos(theta - alpha)


@njit(cache=True)
def rk4_in_wind(c, y, de, thr, xi, wx, wz, h, out):
    """One RK4 step of the inertial state and track ``y`` (6 values) in the held wind (wx, wz), into
    ``out`` (6 values), in plant.rk4_step's order of operations."""
    half = 0.5 * h
    a0, a1, a2, a3, a4, a5 = derivatives_in_wind(c, y[0], y[1], y[2], y[3], y[4], de, thr, xi, wx, wz)
    b0, b1, b2, b3, b4, b5 = derivatives_in_wind(
        c, y[0] + half * a0, y[1] + half * a1, y[2] + half * a2, y[3] + half * a3, y[4] + half * a4, de, thr, xi, wx, wz
    )
    c0, c1, c2, c3, c4, c5 = derivatives_in_wind(
        c, y[0] + half * b0, y[1] + half * b1, y[2] + half * b2, y[3] + half * b3, y[4] + half * b4, de, thr, xi, wx, wz
    )
    d0, d1, d2, d3, d4, d5 = derivatives_in_wind(
        c, y[0] + h * c0, y[1] + h * c1, y[2] + h * c2, y[3] + h * c3, y[4] + h * c4, de, thr, xi, wx, wz
    )
    s = h / 6.0
    out[0] = y[0] + s * (a0 + 2.0 * b0 + 2.0 * c0 + d0)
    out[1] = y[1] + s * (a1 + 2.0 * b1 + 2.0 * c1 + d1)
    out[2] = y[2] + s * (a2 + 2.0 * b2 + 2.0 * c2 + d2)
    out[3] = y[3] + s * (a3 + 2.0 * b3 + 2.0 * c3 + d3)
    out[4] = y[4] + s * (a4 + 2.0 * b4 + 2.0 * c4 + d4)
    out[5] = y[5] + s * (a5 + 2.0 * b5 + 2.0 * c5 + d5)


@njit(cache=True)
def _lag(position, demand, tau_s, dt_s):
    if tau_s <= 0.0:
        return demand
    return position + (demand - position) * (1.0 - math.exp(-dt_s / tau_s))


@njit(cache=True)
def move_actuators(buf, row):
    """The actuators of one step on the buffer's work vector (Plant._move_actuators, term by term): the
    positions move towards the demand, noise (row ``row`` of the block's draws) makes the applied
    positions and the sensor noise. Returns the applied (elevator, throttle, span)."""
    a = buf[B_ACTUATOR:B_WORK]
    w = buf[B_WORK:B_DRAWS]
    draws = buf[B_DRAWS + row * N_DRAWS : B_DRAWS + (row + 1) * N_DRAWS]
    dt = a[_DT]
    pe, pt, ps = w[W_POS], w[W_POS + 1], w[W_POS + 2]
    de, dtp, dxi = w[W_DEMAND], w[W_DEMAND + 1], w[W_DEMAND + 2]
    elevator = de if math.isnan(pe) else _lag(pe, de, a[_ELAG], dt)
    throttle = dtp if math.isnan(pt) else _lag(pt, dtp, a[_TLAG], dt)
    if a[_HAS_SFIX] > 0.0:
        xi = a[_SFIX]
    else:
        target = _lag(ps, dxi, a[_SLAG], dt)
        max_move = a[_SRATE] * dt
        xi = ps + _py_min(max_move, _py_max(-max_move, target - ps))
    w[W_POS], w[W_POS + 1], w[W_POS + 2] = elevator, throttle, xi
    if a[_NOISY] > 0.0:
        lim = a[_ELIM]
        ue = _py_min(lim, _py_max(-lim, elevator + a[_NE] * draws[0]))
        ut = _py_min(a[_TMAX], _py_max(a[_TMIN], throttle + a[_NT] * draws[1]))
        ux = _py_min(1.0, _py_max(0.0, xi + a[_NX] * draws[2]))
        for i in range(5):
            w[W_NOISE + i] = a[_NV + i] * draws[3 + i]
    else:
        ue, ut, ux = elevator, throttle, xi
    w[W_APPLIED], w[W_APPLIED + 1], w[W_APPLIED + 2] = ue, ut, ux
    return ue, ut, ux


@njit(cache=True)
def step(buf, row):
    """One physics step on the buffer's work vector: actuators move towards the demand, noise is
    applied (the draws of row ``row`` of the block: eight normal deviates; unread without
    noise), RK4 integrates with the applied positions into the ``next_*`` slots.

    Returns True when the next state is in the model's domain (finite, V > 0, h >= 0); then
    it is also copied into the state slots. Otherwise the state slots keep the old state, as
    the plant keeps its state when it raises.
    """
    c = buf[B_AIRFRAME:B_ACTUATOR]
    a = buf[B_ACTUATOR:B_WORK]
    w = buf[B_WORK:B_DRAWS]
    ue, ut, ux = move_actuators(buf, row)
    dt = a[_DT]
    y = W_Y
    n0, n1, n2, n3, n4, dtrack = rk4(c, w[y], w[y + 1], w[y + 2], w[y + 3], w[y + 4], ue, ut, ux, dt)
    n5 = w[y + 5] + dtrack
    w[W_NEXT], w[W_NEXT + 1], w[W_NEXT + 2], w[W_NEXT + 3], w[W_NEXT + 4], w[W_NEXT + 5] = n0, n1, n2, n3, n4, n5
    finite = (
        math.isfinite(n0)
        and math.isfinite(n1)
        and math.isfinite(n2)
        and math.isfinite(n3)
        and math.isfinite(n4)
        and math.isfinite(n5)
    )
    ok = finite and n0 > 0.0 and n4 >= 0.0
    if ok:
        for i in range(6):
            w[y + i] = w[W_NEXT + i]
    return ok
