"""Longitudinal equations of motion of the variable-span aircraft (paper eqs. 1-4).

State x_n = [V, alpha, theta, q, h] (m/s, rad, rad, rad/s, m), inputs
u_n = [delta_e, delta_t] (rad, %), the span ratio ξ, xi, in [0, 1].

    x_n' = f_n(x_n, xi) + g_n(x_n) u_n

The functions take plain floats and a math library argument ``lib``: ``math``
for speed in the integrator, ``cmath`` for complex-step derivatives, which
give the Jacobians to machine precision from this one implementation.

In a wind the plant integrates the inertial state instead (:func:`derivatives_in_wind`,
real floats only); :func:`relative_state` converts between inertial and air-relative.
"""

from __future__ import annotations

import math

from .airframe import Airframe

# The one index map of the state and input vectors; lengths are derived from it.
STATE_NAMES = ("V", "alpha", "theta", "q", "h")  # m/s, rad, rad, rad/s, m
INPUT_NAMES = ("elevator", "throttle")  # rad, %
N_STATE = len(STATE_NAMES)
#: positions of the states in x, by name
I_V, I_ALPHA, I_THETA, I_Q, I_H = (STATE_NAMES.index(n) for n in ("V", "alpha", "theta", "q", "h"))
N_INPUT = len(INPUT_NAMES)


def atmosphere(af: Airframe, alt_m, lib=math):
    """Air density (kg/m^3) and speed of sound (m/s) from the paper's troposphere fit.

    The fit takes the altitude in KILOMETRES (DESIGN decision 8.1); this is the
    only place that converts.
    """
    h_km = alt_m / 1000.0
    rho = af.rho0_kg_m3 * (1.0 - h_km / af.h_scale_km) ** af.rho_exponent
    sound = af.a_coeff * lib.sqrt(af.T0_K - af.lapse_K_km * h_km)
    return rho, sound


def _fits(af: Airframe, alt_m, mach, xi):
    """Evaluate every Table III fit; h enters in km (DESIGN decision 8.1)."""
    h_km = alt_m / 1000.0
    return {k: c.const + c.h_km * h_km + c.mach * mach + c.xi * xi for k, c in af.aero.items()}


def forces(af: Airframe, x, elevator_rad, throttle_pct, xi, lib=math):
    """Thrust, lift, drag (N) and pitching moment (N m), paper eqs. (2)-(3)."""
    V, alpha, _theta, q, h = x
    rho, sound = atmosphere(af, h, lib)
    c = _fits(af, h, V / sound, xi)
    qbar_S = 0.5 * rho * V * V * af.wing_area_m2
    rate = af.chord_m / (2.0 * V) * q
    CL = c["CL0"] + c["CLa"] * alpha + c["CLde"] * elevator_rad + c["CLq"] * rate
    CD = c["CD0"] + c["CDa"] * alpha + c["CDa2"] * alpha * alpha
    CM = c["CM0"] + c["CMa"] * alpha + c["CMde"] * elevator_rad + c["CMq"] * rate
    return (af.thrust_per_pct_N * throttle_pct, qbar_S * CL, qbar_S * CD, qbar_S * af.chord_m * CM)


def derivatives(af: Airframe, x, elevator_rad, throttle_pct, xi, lib=math):
    """x_n' for state ``x`` (sequence in :data:`STATE_NAMES` order), paper eq. (1)."""
    V, alpha, theta, q, _h = x
    thrust, lift, drag, moment = forces(af, x, elevator_rad, throttle_pct, xi, lib)
    m, g = af.mass_kg, af.gravity_m_s2
    gamma = theta - alpha
    return (
        (thrust * lib.cos(alpha) - drag) / m - g * lib.sin(gamma),
        -(thrust * lib.sin(alpha) + lift) / (m * V) + q + g * lib.cos(gamma) / V,
        q,
        moment / af.Iy_kg_m2,
        V * lib.sin(gamma),
    )


def _velocity_in_wind(x, wind_x_m_s, wind_z_m_s):
    """(v_x, v_z) of the velocity relative to the wind, and cos, sin of the path angle of x."""
    gamma = x[I_THETA] - x[I_ALPHA]
    cg, sg = math.cos(gamma), math.sin(gamma)
    return x[I_V] * cg - wind_x_m_s, x[I_V] * sg - wind_z_m_s, cg, sg


def relative_state(x, wind_x_m_s: float, wind_z_m_s: float):
    """The state [V, alpha, theta, q, h] seen from air moving at (wind_x, wind_z) (m/s, x along
    the track, z up): V and alpha of v - w, theta, q and h unchanged.

    ``relative_state(x_k, w_x, w_z)`` is the air-relative state of the inertial state x_k;
    ``relative_state(x_a, -w_x, -w_z)`` is the inertial state of the air-relative x_a.
    """
    vx, vz, _, _ = _velocity_in_wind(x, wind_x_m_s, wind_z_m_s)
    return (math.hypot(vx, vz), x[I_THETA] - math.atan2(vz, vx), x[I_THETA], x[I_Q], x[I_H])


def derivatives_in_wind(af: Airframe, x_k, elevator_rad, throttle_pct, xi, wind_x_m_s: float, wind_z_m_s: float):
    """x_k' of the inertial state x_k = [V_k, alpha_k = theta - gamma_k, theta, q, h] in a wind held
    constant over the step (w_x along the track, + tailwind; w_z + up; m/s).

    Lift, drag and moment come from the air-relative V_a and alpha_a (eqs. 2-3 on
    v_a = v_k - w); lift is normal to v_a, drag along -v_a, thrust along the body x axis.
    V_k' and gamma_k' are the projections of the total acceleration on the inertial velocity
    axes, h' = V_k sin gamma_k. With w = 0 this is eq. (1) to rounding: :func:`derivatives`.
    """
    V, _alpha, theta, q, _h = x_k
    vx, vz, cg, sg = _velocity_in_wind(x_k, wind_x_m_s, wind_z_m_s)
    V_a = math.hypot(vx, vz)
    thrust, lift, drag, moment = forces(
        af, (V_a, theta - math.atan2(vz, vx), theta, q, x_k[4]), elevator_rad, throttle_pct, xi
    )
    m, g = af.mass_kg, af.gravity_m_s2
    ca, sa = vx / V_a, vz / V_a  # cos, sin of the air-relative path angle
    ax = (thrust * math.cos(theta) - drag * ca - lift * sa) / m
    az = (thrust * math.sin(theta) - drag * sa + lift * ca) / m - g
    gamma_dot = (az * cg - ax * sg) / V
    return (ax * cg + az * sg, q - gamma_dot, q, moment / af.Iy_kg_m2, V * sg)


def specific_force_body(af: Airframe, x, elevator_rad, throttle_pct, xi) -> tuple[float, float, float]:
    """Accelerometer reading (m/s^2, body x forward, z down): non-gravity force / mass.

    ``x`` is the air-relative state: the forces and their body-axis directions depend on V_a and
    alpha_a alone, so in a wind this is the reading as well."""
    alpha = x[I_ALPHA]
    thrust, lift, drag, _ = forces(af, x, elevator_rad, throttle_pct, xi)
    ca, sa = math.cos(alpha), math.sin(alpha)
    m = af.mass_kg
    return ((thrust + lift * sa - drag * ca) / m, 0.0, (-lift * ca - drag * sa) / m)


def control_matrix(af: Airframe, x, lib=math):
    """g_n(x_n), 5x2 as nested tuples: the input-affine part of eq. (4) (the "known g")."""
    V, alpha, _theta, _q, h = x
    rho, sound = atmosphere(af, h, lib)
    c = _fits(af, h, V / sound, 0.0)
    m, T = af.mass_kg, af.thrust_per_pct_N
    qbar_S = 0.5 * rho * V * V * af.wing_area_m2
    return (
        (0.0, T * lib.cos(alpha) / m),
        (-qbar_S * c["CLde"] / (m * V), -T * lib.sin(alpha) / (m * V)),
        (0.0, 0.0),
        (qbar_S * af.chord_m * c["CMde"] / af.Iy_kg_m2, 0.0),
        (0.0, 0.0),
    )


def drift(af: Airframe, x, xi, lib=math):
    """f_n(x_n, xi): the dynamics with zero inputs (what DAIML learns)."""
    return derivatives(af, x, 0.0, 0.0, xi, lib)
