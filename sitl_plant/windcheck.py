"""Measure the Dryden gusts the plant flies against the model's own sigma and L (``sitl-plant wind-check``).

The gust filters of :mod:`sitl_plant.wind` are stepped at the plant's step for many independent
runs side by side (the filter functions take arrays of states). Each run starts from the stationary
distribution, so together they are one long stationary record with no transient to cut. The mean
is known to be zero; lag products are averaged over the runs and over time.

Statistical error of the result, for a record of total duration D: the variance estimate has a
relative standard error of sqrt(2 T_u / D) for u_g (exponential autocorrelation, T_u = L_u / V)
and sqrt(1.25 T_w / D) for w_g (the Dryden w form, T_w = L_w / V): the integral of rho^2 is
T_u and 5 T_w / 8.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import minimize_scalar

from .wind import DrydenParameters, dryden_output, dryden_stationary, dryden_step


def dryden_u_shape(x):
    """rho_u at the lag x = V tau / L_u."""
    return np.exp(-x)


def dryden_w_shape(x):
    """rho_w at the lag x = V tau / L_w."""
    return (1.0 - 0.5 * x) * np.exp(-x)


def variance_standard_errors(T_u_s: float, T_w_s: float, duration_s: float) -> tuple[float, float]:
    """Relative standard errors of the measured variances of u_g and w_g over ``duration_s``."""
    return math.sqrt(2.0 * T_u_s / duration_s), math.sqrt(1.25 * T_w_s / duration_s)


def lag_steps(params: DrydenParameters, airspeed_m_s: float, dt_s: float) -> tuple[int, int]:
    """How many lags of the autocorrelations are measured: up to 2.5 L/V, for u and for w."""
    return (round(2.5 * params.L_u_m / airspeed_m_s / dt_s), round(2.5 * params.L_w_m / airspeed_m_s / dt_s))


def measure(
    params: DrydenParameters,
    airspeed_m_s: float,
    *,
    dt_s: float = 0.01,
    runs: int = 256,
    steps: int = 32768,
    seed: int = 1,
    batch: int = 64,
) -> dict:
    """Variances and autocorrelations (lags 0 .. 2.5 L/V) of u_g and w_g over ``runs`` x ``steps`` steps."""
    rng = np.random.default_rng(seed)
    beta_u, beta_w = airspeed_m_s * dt_s / params.L_u_m, airspeed_m_s * dt_s / params.L_w_m
    lags = lag_steps(params, airspeed_m_s, dt_s)
    if max(lags) >= steps:
        raise ValueError(f"runs of {steps} steps are too short for lags up to 2.5 L/V = {max(lags)} steps")
    sums = [np.zeros(lags[0]), np.zeros(lags[1])]
    done = 0
    while done < runs:
        n = min(batch, runs - done)
        eta = dryden_stationary(tuple(rng.standard_normal((3, n))))
        u, w = np.empty((steps, n)), np.empty((steps, n))
        for k in range(steps):
            u[k], w[k] = dryden_output(eta, params)
            eta = dryden_step(eta, beta_u, beta_w, tuple(rng.standard_normal((3, n))))
        for i, x in enumerate((u, w)):
            spectrum = np.fft.rfft(x, 2 * steps, axis=0)
            sums[i] += np.fft.irfft(spectrum * np.conj(spectrum), axis=0)[: lags[i]].sum(axis=1)
        done += n
    cov_u, cov_w = (s / (runs * (steps - np.arange(len(s)))) for s in sums)
    return {
        "var_u": float(cov_u[0]),
        "var_w": float(cov_w[0]),
        "rho_u": cov_u / cov_u[0],
        "rho_w": cov_w / cov_w[0],
        "duration_s": runs * steps * dt_s,
        "dt_s": dt_s,
    }


def fitted_time_constant(rho: np.ndarray, dt_s: float, shape, guess_s: float) -> float:
    """The T of ``rho(tau) = shape(tau / T)`` fitting the measured autocorrelation best (least squares)."""
    tau = np.arange(len(rho)) * dt_s
    fit = minimize_scalar(
        lambda T: float(np.sum((rho - shape(tau / T)) ** 2)),
        bounds=(0.2 * guess_s, 5.0 * guess_s),
        method="bounded",
        options={"xatol": 1e-6},
    )
    return float(fit.x)


def check(params: DrydenParameters, airspeed_m_s: float, seed: int = 1, **kw) -> dict:
    """Measured against model: variance ratios and fitted-over-model time constants (1 is a match)."""
    m = measure(params, airspeed_m_s, seed=seed, **kw)
    T_u, T_w = params.L_u_m / airspeed_m_s, params.L_w_m / airspeed_m_s
    se_u, se_w = variance_standard_errors(T_u, T_w, m["duration_s"])
    return {
        "seed": seed,
        "duration_s": m["duration_s"],
        "T_u_s": T_u,
        "T_w_s": T_w,
        "var_u_ratio": m["var_u"] / params.sigma_u_m_s**2,
        "var_w_ratio": m["var_w"] / params.sigma_w_m_s**2,
        "var_u_standard_error": se_u,
        "var_w_standard_error": se_w,
        "T_u_ratio": fitted_time_constant(m["rho_u"], m["dt_s"], dryden_u_shape, T_u) / T_u,
        "T_w_ratio": fitted_time_constant(m["rho_w"], m["dt_s"], dryden_w_shape, T_w) / T_w,
        "rho_u": m["rho_u"],
        "rho_w": m["rho_w"],
    }
