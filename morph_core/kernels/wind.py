"""The wind along a flight, compiled: the Dryden filters, the gusts, and the plant's whole step in a wind.

Term by term the Python of :mod:`sitl_plant.wind` (``dryden_parameters``, ``dryden_step``,
``dryden_output``, ``earth_wind``, ``WindModel.sample`` / ``advance`` and their statistics) and of
``Plant._step_in_wind`` (actuators, RK4 of the inertial motion in the held wind, the wind moved on,
the air-relative velocity): Python's order of operations, Python's ``min``/``max`` rule, the C library's
``exp``, ``expm1``, ``pow``, ``sin``, ``cos``. The turbulence's normal deviates stay numpy's, drawn by
the caller in the same blocks, so a seed gives the same draws. The airspeed and angle of attack of the
air-relative state are left to the caller's ``math.hypot`` and ``math.atan2`` (numba's ``hypot`` may
differ from CPython's in the last bit), so the logged state keeps CPython's; the RK4 itself
(:func:`.physics.rk4_in_wind`) has numba's inside its stages, as before: a flight in a wind is the
same as the Python path's to rounding, and the same on this path every time.

Layouts:

- ``wc`` (constants, ``WC_*``): the steady wind and shear, the turbulence (on or off, W_20, the
  exceedance curve of MIL-F-8785C Fig. 7 at its ``N_POE`` altitudes, ft and ft/s), the step;
- ``ws`` (state, ``WS_*``): the air flown through, the normalised Dryden states, the position in the
  noise block, the statistics of what was flown, the last sample, the velocity relative to the air;
- ``gusts``: one row per gust (``G_*``: axis 0 x / 1 z, amplitude, start in us, length or NaN,
  duration or NaN, the air distance where it was entered or NaN);
- ``noise``: the block of normal deviates (three per step).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .physics import (
    B_ACTUATOR,
    B_AIRFRAME,
    B_DRAWS,
    B_WORK,
    W_NEXT,
    W_Y,
    _py_max,
    move_actuators,
    rk4_in_wind,
)

FT_M = 0.3048
N_POE = 12
(WC_ALONG, WC_VERTICAL, WC_SHEAR, WC_SHEAR_REF, WC_TURB, WC_W20, WC_DT, WC_STEP_US) = range(8)
WC_POE_ALT = 8
WC_POE_SIGMA = WC_POE_ALT + N_POE
N_WC = WC_POE_SIGMA + N_POE

FLOWN = 6  # sigma_u, sigma_w, L_u, L_w, tau_u, tau_w
(WS_AIR_M, WS_ETA, WS_NEXT, WS_STEPS, WS_SAMPLES, WS_SQ_U, WS_SQ_W, WS_HAS_START) = (0, 1, 4, 5, 6, 7, 8, 9)
WS_START = 10
WS_SUMS = WS_START + FLOWN
WS_LOW = WS_SUMS + FLOWN
WS_HIGH = WS_LOW + FLOWN
WS_SAMPLE = WS_HIGH + FLOWN  # x, z, u_g, w_g
WS_VELOCITY = WS_SAMPLE + 4  # after a plant step: the velocity relative to the air (v_x, v_z)
N_WS = WS_VELOCITY + 2

G_AXIS, G_AMPLITUDE, G_START_US, G_LENGTH, G_DURATION, G_ENTRY = range(6)
N_G = 6

SQRT3 = math.sqrt(3.0)


def new_arrays(settings, severity, poe_alt_ft, poe_sigma_ft_s, step_s: float, step_us: int):
    """``wc``, ``ws``, ``gusts`` for a :class:`sitl_plant.wind.WindSettings` (duck-typed: this package does
    not import the plant) with its ``severity`` (a Severity, or None without turbulence)."""
    wc = np.zeros(N_WC)
    wc[WC_ALONG], wc[WC_VERTICAL] = settings.along_track_m_s, settings.vertical_m_s
    wc[WC_SHEAR], wc[WC_SHEAR_REF] = settings.shear_per_s, settings.shear_ref_alt_m
    wc[WC_DT], wc[WC_STEP_US] = step_s, step_us
    if severity is not None:
        wc[WC_TURB], wc[WC_W20] = 1.0, severity.wind_20ft_m_s
        wc[WC_POE_ALT : WC_POE_ALT + N_POE] = poe_alt_ft
        wc[WC_POE_SIGMA : WC_POE_SIGMA + N_POE] = poe_sigma_ft_s
    ws = np.zeros(N_WS)
    ws[WS_LOW : WS_LOW + FLOWN] = math.inf
    ws[WS_HIGH : WS_HIGH + FLOWN] = -math.inf
    gusts = np.full((len(settings.gusts), N_G), math.nan)
    for k, g in enumerate(settings.gusts):
        gusts[k, G_AXIS] = 0.0 if g.axis == "x" else 1.0
        gusts[k, G_AMPLITUDE], gusts[k, G_START_US] = g.amplitude_m_s, g.start_us
        gusts[k, G_LENGTH] = math.nan if g.length_m is None else g.length_m
        gusts[k, G_DURATION] = math.nan if g.duration_s is None else g.duration_s
    return wc, ws, gusts


@njit(cache=True)
def _interp(x, wc, ys0):
    """wind._interp over the exceedance curve (altitudes at WC_POE_ALT, values from ys0)."""
    xs0 = WC_POE_ALT
    if x <= wc[xs0]:
        return wc[ys0]
    if x >= wc[xs0 + N_POE - 1]:
        return wc[ys0 + N_POE - 1]
    i = 1
    while wc[xs0 + i] <= x:  # bisect_right: the first altitude above x
        i += 1
    f = (x - wc[xs0 + i - 1]) / (wc[xs0 + i] - wc[xs0 + i - 1])
    return wc[ys0 + i - 1] + f * (wc[ys0 + i] - wc[ys0 + i - 1])


@njit(cache=True)
def _low(h_ft, w20):
    k = 0.177 + 0.000823 * h_ft
    sigma_w = 0.1 * w20
    return sigma_w / k**0.4, sigma_w, h_ft / k**1.2 * FT_M, h_ft * FT_M


@njit(cache=True)
def _high(h_ft, wc):
    sigma = _interp(h_ft, wc, WC_POE_SIGMA) * FT_M
    return sigma, sigma, 1750.0 * FT_M, 1750.0 * FT_M


@njit(cache=True)
def dryden_parameters(alt_m, wc):
    """sigma_u, sigma_w, L_u, L_w at ``alt_m`` (wind.dryden_parameters)."""
    h_ft = _py_max(alt_m / FT_M, 10.0)
    if h_ft <= 1000.0:
        return _low(h_ft, wc[WC_W20])
    if h_ft >= 2000.0:
        return _high(h_ft, wc)
    f = (h_ft - 1000.0) / 1000.0
    l0, l1, l2, l3 = _low(1000.0, wc[WC_W20])
    h0, h1, h2, h3 = _high(2000.0, wc)
    return l0 + f * (h0 - l0), l1 + f * (h1 - l1), l2 + f * (h2 - l2), l3 + f * (h3 - l3)


@njit(cache=True)
def _one_minus_cosine(amplitude, fraction):
    if not 0.0 <= fraction <= 1.0:
        return 0.0
    return 0.5 * amplitude * (1.0 - math.cos(2.0 * math.pi * fraction))


@njit(cache=True)
def sample(wc, ws, gusts, time_us, alt_m, theta_rad):
    """WindModel.sample: the wind now into ws[WS_SAMPLE:] (x, z, u_g, w_g), the statistics counted."""
    wx = wc[WC_ALONG] + wc[WC_SHEAR] * (alt_m - wc[WC_SHEAR_REF])
    wz = wc[WC_VERTICAL]
    air = ws[WS_AIR_M]
    for k in range(gusts.shape[0]):
        if not math.isnan(gusts[k, G_DURATION]):
            v = _one_minus_cosine(gusts[k, G_AMPLITUDE], (time_us - gusts[k, G_START_US]) / 1e6 / gusts[k, G_DURATION])
        else:
            if math.isnan(gusts[k, G_ENTRY]) and time_us >= gusts[k, G_START_US]:
                gusts[k, G_ENTRY] = air
            entered = gusts[k, G_ENTRY]
            v = (
                0.0
                if math.isnan(entered)
                else _one_minus_cosine(gusts[k, G_AMPLITUDE], (air - entered) / gusts[k, G_LENGTH])
            )
        if gusts[k, G_AXIS] == 0.0:
            wx += v
        else:
            wz += v
    if wc[WC_TURB] > 0.0:
        su, sw, _, _ = dryden_parameters(alt_m, wc)
        e = WS_ETA
        u_g, w_g = su * ws[e], sw * (SQRT3 * ws[e + 1] + (1.0 - SQRT3) * ws[e + 2])
    else:
        u_g, w_g = 0.0, 0.0
    ws[WS_SAMPLES] += 1.0
    ws[WS_SQ_U] += u_g * u_g
    ws[WS_SQ_W] += w_g * w_g
    c, s = math.cos(theta_rad), math.sin(theta_rad)
    o = WS_SAMPLE
    ws[o], ws[o + 1], ws[o + 2], ws[o + 3] = wx + u_g * c + w_g * s, wz + u_g * s - w_g * c, u_g, w_g


@njit(cache=True)
def advance(wc, ws, noise, airspeed_m_s, alt_m, dt_s):
    """WindModel.advance: the gust states over one step flown at ``airspeed_m_s``; three deviates of
    ``noise`` from ws[WS_NEXT] on (the caller keeps three there)."""
    ws[WS_AIR_M] += airspeed_m_s * dt_s
    if wc[WC_TURB] <= 0.0:
        return
    su, sw, lu, lw = dryden_parameters(alt_m, wc)
    beta_u, beta_w = airspeed_m_s * dt_s / lu, airspeed_m_s * dt_s / lw
    i = int(ws[WS_NEXT])
    n0, n1, n2 = noise[i], noise[i + 1], noise[i + 2]
    ws[WS_NEXT] = i + 3
    e = WS_ETA
    a = math.exp(-beta_u)
    ws[e] = a * ws[e] + math.sqrt(-math.expm1(-2.0 * beta_u)) * n0
    ex = math.exp(-beta_w)
    e2 = ex * ex
    one_minus_e2 = -math.expm1(-2.0 * beta_w)
    q11 = 0.5 * one_minus_e2
    q12 = 0.25 * one_minus_e2 - 0.5 * beta_w * e2
    q22 = 0.25 * one_minus_e2 - e2 * beta_w * (0.5 * beta_w + 0.5)
    l11 = math.sqrt(q11)
    l21 = q12 / l11
    l22 = math.sqrt(_py_max(0.0, q22 - l21 * l21))
    z1, z2 = ws[e + 1], ws[e + 2]
    ws[e + 1], ws[e + 2] = ex * z1 + l11 * n1, ex * (beta_w * z1 + z2) + l21 * n1 + l22 * n2
    f0, f1, f2, f3, f4, f5 = su, sw, lu, lw, lu / airspeed_m_s, lw / airspeed_m_s
    if ws[WS_HAS_START] == 0.0:
        ws[WS_HAS_START] = 1.0
        s0 = WS_START
        ws[s0], ws[s0 + 1], ws[s0 + 2], ws[s0 + 3], ws[s0 + 4], ws[s0 + 5] = f0, f1, f2, f3, f4, f5
    ws[WS_STEPS] += 1.0
    for j in range(FLOWN):
        value = f0 if j == 0 else (f1 if j == 1 else (f2 if j == 2 else (f3 if j == 3 else (f4 if j == 4 else f5))))
        ws[WS_SUMS + j] += value
        if value < ws[WS_LOW + j]:
            ws[WS_LOW + j] = value
        if value > ws[WS_HIGH + j]:
            ws[WS_HIGH + j] = value


@njit(cache=True)
def plant_step(buf, row, wc, ws, gusts, noise, steps, airspeed_m_s, alt_m):
    """Plant._step_in_wind on the physics buffer (its W_Y slots hold the inertial state and track)
    and the wind's arrays, after ``steps`` steps flown at the air-relative ``airspeed_m_s`` and
    ``alt_m``. True when the integrated state is in the domain (finite, V > 0, h >= 0): then W_NEXT
    holds it, the wind has moved on (ws[WS_SAMPLE:] the wind now) and ws[WS_VELOCITY:] is the
    velocity relative to that wind, whose airspeed and angle of attack (``math.hypot``, ``atan2``)
    the caller takes in Python, so that they are CPython's to the last bit. False: W_NEXT holds
    the state that left the domain, the wind did not move on. The state slots are not written."""
    c = buf[B_AIRFRAME:B_ACTUATOR]
    w = buf[B_WORK:B_DRAWS]
    de, thr, xi = move_actuators(buf, row)
    dt = wc[WC_DT]
    o = WS_SAMPLE
    rk4_in_wind(c, w[W_Y : W_Y + 6], de, thr, xi, ws[o], ws[o + 1], dt, w[W_NEXT : W_NEXT + 6])
    n = W_NEXT
    finite = (
        math.isfinite(w[n])
        and math.isfinite(w[n + 1])
        and math.isfinite(w[n + 2])
        and math.isfinite(w[n + 3])
        and math.isfinite(w[n + 4])
        and math.isfinite(w[n + 5])
    )
    if not (finite and w[n] > 0.0 and w[n + 4] >= 0.0):
        return False
    advance(wc, ws, noise, airspeed_m_s, alt_m, dt)
    sample(wc, ws, gusts, (steps + 1) * wc[WC_STEP_US], w[n + 4], w[n + 2])
    # relative_state(y, w_x, w_z) up to the hypot and atan2
    gamma = w[n + 2] - w[n + 1]
    ws[WS_VELOCITY], ws[WS_VELOCITY + 1] = w[n] * math.cos(gamma) - ws[o], w[n] * math.sin(gamma) - ws[o + 1]
    return True
