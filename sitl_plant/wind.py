"""Wind in the truth plant: steady wind, linear shear, 1-cosine gusts and Dryden turbulence.

Frames and signs (the longitudinal plane)
-----------------------------------------
* Earth axes of the plant: x horizontal along the track, positive in the direction of flight; z up.
  The wind ``w = (w_x, w_z)`` is the velocity of the air: ``w_x > 0`` is a tailwind, ``w_z > 0`` an
  updraft. The steady wind, the shear and the 1-cosine gusts are given in these axes.
* Dryden turbulence components in body axes (MIL-F-8785C's medium/high-altitude axes, and the
  axes the MATLAB Aerospace Blockset's Dryden block outputs): ``u_g`` along body x (forward),
  ``w_g`` along body z (down). They too are air velocities: ``u_g > 0`` blows from behind and
  lowers the airspeed, ``w_g > 0`` blows downwards and lowers the angle of attack. In earth axes
  they add ``(u_g cos theta + w_g sin theta, u_g sin theta - w_g cos theta)`` to ``w``.

Dryden model (MIL-F-8785C 3.7.2 / MIL-HDBK-1797)
------------------------------------------------
Spectra over the spatial frequency Omega (rad/m), one-sided, as the standard writes them:

    Phi_u(Omega) = sigma_u^2 (2 L_u / pi) / (1 + (L_u Omega)^2)
    Phi_w(Omega) = sigma_w^2 (L_w / pi) (1 + 3 (L_w Omega)^2) / (1 + (L_w Omega)^2)^2

i.e. the forming filters ``H_u(s) = sigma_u sqrt(2 L_u/(pi V)) / (1 + (L_u/V) s)`` and
``H_w(s) = sigma_w sqrt(L_w/(pi V)) (1 + sqrt(3) (L_w/V) s) / (1 + (L_w/V) s)^2`` at the airspeed
V, with the autocorrelations over the distance flown xi

    R_u(xi) = sigma_u^2 exp(-xi / L_u),     R_w(xi) = sigma_w^2 (1 - xi / (2 L_w)) exp(-xi / L_w).

(MIL-HDBK-1797 writes the same w spectrum with half the scale length and 2 L_w in the filter.)

Discretization: the filters are realised in normalised states driven by unit white noise in the
dimensionless distance ``s = xi / L``, so their stationary covariance does not depend on L or V:

    eta_u' = -eta_u + sqrt(2) n              (stationary variance 1)
    z_1'   = -z_1 + n,   z_2' = z_1 - z_2    (stationary covariance P0 = [[1/2, 1/4], [1/4, 1/4]])
    u_g = sigma_u eta_u,   w_g = sigma_w (sqrt(3) z_1 + (1 - sqrt(3)) z_2)

and each physics step advances them EXACTLY over ``beta = V_a dt / L`` (the air-relative speed as
flown, held over the step): transition ``exp(-beta)`` and ``exp(-beta) [[1, 0], [beta, 1]]``, and
Gaussian increments with the exact covariance ``1 - exp(-2 beta)`` and ``P0 - Phi P0 Phi'``. So the
sampled sequence has the continuous model's variance and autocorrelation at every step size, and
a change of speed or altitude changes the correlation length, never the variance of the states.
The states start from a draw of their stationary distribution, so a flight is in stationary
turbulence from its first step.

Scale lengths and intensities by altitude h above the ground (MIL-F-8785C 3.7.2, Figs. 7, 10, 11):
* low altitude, h <= 1000 ft: ``L_w = h``, ``L_u = h / (0.177 + 0.000823 h)^1.2`` (h in ft),
  ``sigma_w = 0.1 W_20``, ``sigma_u = sigma_w / (0.177 + 0.000823 h)^0.4``, W_20 the wind at 20 ft;
* medium/high altitude, h >= 2000 ft: ``L_u = L_w = 1750 ft``, ``sigma_u = sigma_w`` from the
  probability-of-exceedance curves of MIL-F-8785C Fig. 7 (interpolated linearly in altitude);
* in between, sigma and L are interpolated linearly in altitude between their values at 1000 ft
  (low-altitude model) and at 2000 ft (medium/high-altitude model).
Severities (MIL-F-8785C 3.7.2, Figs. 7 and 9): light = exceedance 1e-2 and W_20 = 15 kt, moderate =
1e-3 and 30 kt, severe = 1e-5 and 45 kt. The low-altitude fits take feet: this module converts
there and nowhere else. The altitude is clipped below at 10 ft, where L_w = h would vanish.

The rotational gust q_g and the lateral components are not modelled; w_g enters through the angle
of attack the same along the whole aircraft.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from morph_core import kernels
from morph_core.errors import MorphError
from morph_core.quantities import entry, quantity, read_toml

from . import data_path


class WindError(MorphError):
    """A wind file or name is unusable."""


FT_M = 0.3048  # m per ft (exact)
KNOT_M_S = 1852.0 / 3600.0  # m/s per knot (exact)

# MIL-F-8785C Fig. 7: medium/high-altitude turbulence intensity sigma (ft/s) against altitude (ft),
# one curve per probability of exceedance (as digitized in JSBSim's FGWinds, 12 altitudes).
_POE_ALT_FT = (500.0, 1750.0, 3750.0, 7500.0, 15000.0, 25000.0, 35000.0, 45000.0, 55000.0, 65000.0, 75000.0, 80000.0)
POE_SIGMA_FT_S = {
    2e-1: (3.2, 2.2, 1.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    1e-1: (4.2, 3.6, 3.3, 1.6, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
    1e-2: (6.6, 6.9, 7.4, 6.7, 4.6, 2.7, 0.4, 0.0, 0.0, 0.0, 0.0, 0.0),
    1e-3: (8.6, 9.6, 10.6, 10.1, 8.0, 6.6, 5.0, 4.2, 2.7, 0.0, 0.0, 0.0),
    1e-4: (11.8, 13.0, 16.0, 15.1, 11.6, 9.7, 8.1, 8.2, 7.9, 4.9, 3.2, 2.1),
    1e-5: (15.6, 17.6, 23.0, 23.6, 22.1, 20.0, 16.0, 15.1, 12.1, 7.9, 6.2, 5.1),
    1e-6: (18.7, 21.5, 28.4, 30.2, 30.7, 31.0, 25.2, 23.1, 17.5, 10.7, 8.4, 7.2),
}


@dataclass(frozen=True)
class Severity:
    """One turbulence level of MIL-F-8785C: an exceedance curve above 2000 ft, W_20 below 1000 ft."""

    exceedance: float  # probability of exceedance of the Fig. 7 curve
    wind_20ft_m_s: float  # W_20, the wind speed at 20 ft of the low-altitude model


SEVERITIES = {
    "light": Severity(1e-2, 15.0 * KNOT_M_S),
    "moderate": Severity(1e-3, 30.0 * KNOT_M_S),
    "severe": Severity(1e-5, 45.0 * KNOT_M_S),
}
GUST_AXES = ("x", "z")


@dataclass(frozen=True)
class DrydenParameters:
    """The model's intensities and scale lengths at one altitude (SI)."""

    sigma_u_m_s: float
    sigma_w_m_s: float
    L_u_m: float
    L_w_m: float

    def as_dict(self) -> dict[str, float]:
        return dict(vars(self))


def _interp(x: float, xs: tuple[float, ...], ys: tuple[float, ...]) -> float:
    """Piecewise-linear y(x), held constant beyond the ends (a scalar np.interp, without its overhead)."""
    if x <= xs[0]:
        return ys[0]
    if x >= xs[-1]:
        return ys[-1]
    i = bisect_right(xs, x)
    f = (x - xs[i - 1]) / (xs[i] - xs[i - 1])
    return ys[i - 1] + f * (ys[i] - ys[i - 1])


def _low_altitude(h_ft: float, w20_m_s: float) -> tuple[float, float, float, float]:
    """MIL-F-8785C low-altitude model (h <= 1000 ft, Figs. 10 and 11): sigma_u, sigma_w (m/s), L_u, L_w (m).

    The fits take h in feet."""
    k = 0.177 + 0.000823 * h_ft
    sigma_w = 0.1 * w20_m_s
    return sigma_w / k**0.4, sigma_w, h_ft / k**1.2 * FT_M, h_ft * FT_M


def _high_altitude(h_ft: float, exceedance: float) -> tuple[float, float, float, float]:
    """MIL-F-8785C medium/high-altitude model (h >= 2000 ft): isotropic, L = 1750 ft, sigma from Fig. 7."""
    sigma = _interp(h_ft, _POE_ALT_FT, POE_SIGMA_FT_S[exceedance]) * FT_M
    return sigma, sigma, 1750.0 * FT_M, 1750.0 * FT_M


def dryden_parameters(alt_m: float, severity: str | Severity) -> DrydenParameters:
    """sigma_u, sigma_w, L_u, L_w of MIL-F-8785C at ``alt_m`` above the ground for a severity."""
    sev = SEVERITIES[severity] if isinstance(severity, str) else severity
    h_ft = max(alt_m / FT_M, 10.0)
    values: tuple[float, ...]
    if h_ft <= 1000.0:
        values = _low_altitude(h_ft, sev.wind_20ft_m_s)
    elif h_ft >= 2000.0:
        values = _high_altitude(h_ft, sev.exceedance)
    else:
        f = (h_ft - 1000.0) / 1000.0
        low, high = _low_altitude(1000.0, sev.wind_20ft_m_s), _high_altitude(2000.0, sev.exceedance)
        values = tuple(a + f * (b - a) for a, b in zip(low, high))
    return DrydenParameters(*values)


# --- the gust filters: pure functions of (state, step, noise) ---------------------------------
SQRT3 = math.sqrt(3.0)
_W_MIX = (SQRT3, 1.0 - SQRT3)  # w_g / sigma_w = sqrt(3) z1 + (1 - sqrt(3)) z2


def dryden_step(
    eta: tuple[float, float, float], beta_u: float, beta_w: float, n: tuple[float, float, float]
) -> tuple[float, float, float]:
    """Advance the normalised Dryden states ``(eta_u, z1, z2)`` exactly over ``beta = V_a dt / L``.

    ``n``: three independent standard normal draws. The increments have the exact covariance of
    the continuous filters over the step (module docstring); ``expm1`` keeps the small-beta terms
    accurate (at 10 ms and 40 m/s, beta is about 1e-3). The states and draws may be numpy arrays
    (independent runs side by side, as ``sitl-plant wind-check`` steps them); the betas are floats.
    """
    eta_u, z1, z2 = eta
    a = math.exp(-beta_u)
    eta_u = a * eta_u + math.sqrt(-math.expm1(-2.0 * beta_u)) * n[0]
    e = math.exp(-beta_w)
    e2 = e * e
    one_minus_e2 = -math.expm1(-2.0 * beta_w)
    q11 = 0.5 * one_minus_e2  # P0 - Phi P0 Phi', entry by entry
    q12 = 0.25 * one_minus_e2 - 0.5 * beta_w * e2
    q22 = 0.25 * one_minus_e2 - e2 * beta_w * (0.5 * beta_w + 0.5)
    l11 = math.sqrt(q11)
    l21 = q12 / l11
    l22 = math.sqrt(max(0.0, q22 - l21 * l21))
    z1, z2 = e * z1 + l11 * n[1], e * (beta_w * z1 + z2) + l21 * n[1] + l22 * n[2]
    return eta_u, z1, z2


def dryden_stationary(n: tuple[float, float, float]) -> tuple[float, float, float]:
    """A draw of the normalised states from their stationary distribution (Cholesky of P0)."""
    c = 1.0 / (2.0 * math.sqrt(2.0))
    return n[0], math.sqrt(0.5) * n[1], c * (n[1] + n[2])


def dryden_output(eta: tuple[float, float, float], p: DrydenParameters) -> tuple[float, float]:
    """(u_g, w_g) in m/s, body axes (module docstring), from the normalised states."""
    return p.sigma_u_m_s * eta[0], p.sigma_w_m_s * (_W_MIX[0] * eta[1] + _W_MIX[1] * eta[2])


def one_minus_cosine(amplitude_m_s: float, fraction: float) -> float:
    """The 1-cosine gust ``A/2 (1 - cos(2 pi f))`` at fraction f of its length (0 outside [0, 1])."""
    if not 0.0 <= fraction <= 1.0:
        return 0.0
    return 0.5 * amplitude_m_s * (1.0 - math.cos(2.0 * math.pi * fraction))


def earth_wind(
    steady_x_m_s: float, steady_z_m_s: float, gust_u_m_s: float, gust_w_m_s: float, theta_rad: float
) -> tuple[float, float]:
    """Total (w_x, w_z) in earth axes from the earth-axis part and the body-axis Dryden components."""
    c, s = math.cos(theta_rad), math.sin(theta_rad)
    return (steady_x_m_s + gust_u_m_s * c + gust_w_m_s * s, steady_z_m_s + gust_u_m_s * s - gust_w_m_s * c)


# --- settings ----------------------------------------------------------------------------------
_LIMITS = {  # catch typos and unit slips, not physics
    "along_track_m_s": (-60.0, 60.0),
    "vertical_m_s": (-30.0, 30.0),
    "gradient_per_s": (-0.5, 0.5),
    "reference_alt_m": (0.0, 11000.0),
    "amplitude_m_s": (-50.0, 50.0),
    "start_s": (0.0, 1e6),
    "length_m": (1.0, 1e5),
    "duration_s": (0.01, 3600.0),
}


def _in_range(key: str, value: float, where: str) -> float:
    """``value`` if finite and within the limits of ``key``; else an error naming ``where``."""
    lo, hi = _LIMITS[key]
    if not (math.isfinite(value) and lo <= value <= hi):
        raise WindError(f"{where} = {value:g} is outside [{lo:g}, {hi:g}]")
    return value


@dataclass(frozen=True)
class Gust:
    """A discrete 1-cosine gust (the MIL-F-8785C discrete gust's shape, as a full bump).

    ``v = A/2 (1 - cos(2 pi x / length))`` for x in [0, length] of air flown through since the first
    physics step at or after ``start_s`` (or, with ``duration_s``, of time since ``start_s``), zero
    elsewhere. Its peak A is reached halfway, at the standard's half-length d_m = length / 2.
    """

    axis: str  # "x": along track (+ tailwind), "z": vertical (+ up)
    amplitude_m_s: float  # peak A (negative: a headwind or a downdraft)
    start_s: float
    length_m: float | None = None  # full length 2 d_m, flown at the air-relative speed
    duration_s: float | None = None  # or the full duration

    def __post_init__(self) -> None:
        if self.axis not in GUST_AXES:
            raise WindError(f"gust axis must be one of {', '.join(GUST_AXES)}, got {self.axis!r}")
        if (self.length_m is None) == (self.duration_s is None):
            raise WindError("a gust needs exactly one of length_m and duration_s")
        for key in ("amplitude_m_s", "start_s", "length_m", "duration_s"):
            if getattr(self, key) is not None:
                _in_range(key, getattr(self, key), f"gust {key}")

    @property
    def start_us(self) -> int:
        return int(round(self.start_s * 1e6))


@dataclass(frozen=True)
class WindSettings:
    """A wind for one flight; every part may be off (zero, None, no gusts)."""

    name: str = "calm"
    along_track_m_s: float = 0.0  # steady w_x at shear_ref_alt_m (+ tailwind)
    vertical_m_s: float = 0.0  # steady w_z (+ up)
    shear_per_s: float = 0.0  # d w_x / d h, (m/s)/m: w_x = along_track + shear (h - ref)
    shear_ref_alt_m: float = 0.0
    turbulence: str | None = None  # a key of SEVERITIES, or None: no Dryden turbulence
    gusts: tuple[Gust, ...] = ()

    def __post_init__(self) -> None:
        if self.turbulence is not None and self.turbulence not in SEVERITIES:
            raise WindError(f"turbulence must be one of {', '.join(SEVERITIES)} or None, got {self.turbulence!r}")
        for field, key in (
            ("along_track_m_s", "along_track_m_s"),
            ("vertical_m_s", "vertical_m_s"),
            ("shear_per_s", "gradient_per_s"),
            ("shear_ref_alt_m", "reference_alt_m"),
        ):
            _in_range(key, getattr(self, field), f"wind {field}")
        if not all(isinstance(g, Gust) for g in self.gusts):
            raise WindError("gusts must be a tuple of Gust")

    def steady_x_m_s(self, alt_m: float) -> float:
        """The along-track wind of the steady part and the linear shear at an altitude."""
        return self.along_track_m_s + self.shear_per_s * (alt_m - self.shear_ref_alt_m)


_STEADY = {"along_track_m_s": "m/s", "vertical_m_s": "m/s"}
_SHEAR = {"gradient_per_s": "1/s", "reference_alt_m": "m"}
_GUST_NUMBERS = {"amplitude_m_s": "m/s", "start_s": "s", "length_m": "m", "duration_s": "s"}


def _choice(doc: dict, section: str, key: str, options) -> str:
    item = entry(doc, section, key, "-", WindError)
    value = item.get("value")
    if not isinstance(value, str) or value not in options:
        raise WindError(f"[{section}] {key} must be one of {', '.join(options)}, got {value!r}")
    return value


def _table(doc: dict, section: str, keys) -> dict:
    table = doc.get(section, {})
    if not isinstance(table, dict):
        raise WindError(f"[{section}] must be a table")
    unknown = set(table) - set(keys)
    if unknown:
        raise WindError(f"[{section}]: unknown keys {sorted(unknown)} (known: {', '.join(keys)})")
    return table


def _number(doc: dict, section: str, key: str, unit: str) -> float:
    return _in_range(key, quantity(doc, section, key, unit, WindError), f"[{section}] {key}")


def _gust(item: object, k: int) -> Gust:
    where = f"gust {k + 1}"
    if not isinstance(item, dict):
        raise WindError(f"[[gust]] number {k + 1} must be a table")
    doc = {where: item}
    _table(doc, where, ("axis", *_GUST_NUMBERS))
    if ("length_m" in item) == ("duration_s" in item):
        raise WindError(f"[{where}] needs exactly one of length_m and duration_s")
    extent = "length_m" if "length_m" in item else "duration_s"
    return Gust(
        axis=_choice(doc, where, "axis", GUST_AXES),
        amplitude_m_s=_number(doc, where, "amplitude_m_s", "m/s"),
        start_s=_number(doc, where, "start_s", "s"),
        **{extent: _number(doc, where, extent, _GUST_NUMBERS[extent])},
    )


def _optional(doc: dict, section: str, key: str, unit: str) -> float:
    return _number(doc, section, key, unit) if key in doc.get(section, {}) else 0.0


def wind_from_dict(doc: dict, name: str) -> WindSettings:
    """A :class:`WindSettings` from a parsed wind document (a wind file, or a table of a scenario)."""
    if not isinstance(doc, dict):
        raise WindError("a wind must be a table")
    unknown = set(doc) - {"steady", "shear", "turbulence", "gust"}
    if unknown:
        raise WindError(f"unknown wind sections {sorted(unknown)} (known: steady, shear, turbulence, gust)")
    _table(doc, "steady", _STEADY)
    shear = _table(doc, "shear", _SHEAR)
    turbulence = _table(doc, "turbulence", ("severity",))
    gusts = doc.get("gust", [])
    if not isinstance(gusts, list):
        raise WindError("gusts are an array of tables: [[gust]]")
    if shear and set(shear) != set(_SHEAR):
        raise WindError(f"[shear] needs both {' and '.join(_SHEAR)}")
    return WindSettings(
        name=name,
        along_track_m_s=_optional(doc, "steady", "along_track_m_s", "m/s"),
        vertical_m_s=_optional(doc, "steady", "vertical_m_s", "m/s"),
        shear_per_s=_optional(doc, "shear", "gradient_per_s", "1/s"),
        shear_ref_alt_m=_optional(doc, "shear", "reference_alt_m", "m"),
        turbulence=_choice(doc, "turbulence", "severity", tuple(SEVERITIES)) if turbulence else None,
        gusts=tuple(_gust(item, k) for k, item in enumerate(gusts)),
    )


def shipped_winds() -> tuple[str, ...]:
    """Names of the winds shipped in ``sitl_plant/data/wind``."""
    return tuple(sorted(p.stem for p in data_path("wind").glob("*.toml")))


def is_wind_file(name_or_path: str | Path) -> bool:
    """Whether :func:`load_wind` reads this as a file path (a Path, ``*.toml``, or with a separator)
    rather than a shipped name."""
    text = str(name_or_path)
    return isinstance(name_or_path, Path) or text.endswith(".toml") or "/" in text or "\\" in text


def load_wind(name_or_path: str | Path) -> WindSettings:
    """A shipped wind by name (``calm``, ``light``, ...) or a wind TOML file by path."""
    text = str(name_or_path)
    if is_wind_file(name_or_path):
        path = Path(name_or_path)
        return wind_from_dict(read_toml(path, WindError), path.stem)
    if text not in shipped_winds():
        raise WindError(f"unknown wind {text!r}; shipped: {', '.join(shipped_winds())} (or give a FILE.toml)")
    return wind_from_dict(read_toml(data_path("wind") / f"{text}.toml", WindError), text)


# --- the wind along one flight -------------------------------------------------------------------
@dataclass(frozen=True)
class WindSample:
    """The wind at one instant: the total in earth axes and the Dryden part in body axes (m/s)."""

    x_m_s: float
    z_m_s: float
    gust_u_m_s: float
    gust_w_m_s: float


def turbulence_rng(seed: int) -> np.random.Generator:
    """The turbulence's own stream: derived from the plant seed, independent of the plant's noise stream."""
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(0x77696E64,)))


_new_object = object.__new__
_NOISE_BLOCK = 3 * 512  # normal draws fetched at a time (3 per physics step)
_FLOWN = ("sigma_u_m_s", "sigma_w_m_s", "L_u_m", "L_w_m", "tau_u_s", "tau_w_s")


class WindModel:
    """The wind one aircraft flies through, stepped with the physics (no I/O, no wall clock).

    The plant calls :meth:`sample` for the wind at the current time, altitude and pitch (held over
    the next physics step), then :meth:`advance` once per step with the air-relative speed it flew.

    Built where the compiled kernels are on (:mod:`morph_core.kernels`), its state lives in the arrays
    of :mod:`morph_core.kernels.wind` (``compiled``), which the plant's compiled step in a wind moves
    on in the same call as the physics; :meth:`sample`, :meth:`advance` and :meth:`stats` answer the
    same either way (the same numbers, the same draws).
    """

    def __init__(self, settings: WindSettings, seed: int, step_s: float = 0.01):
        self.settings = settings
        self.air_distance_m = 0.0  # air flown through, for gusts given by length
        self._entry_m: list[float | None] = [None] * len(settings.gusts)
        self._rng = turbulence_rng(seed) if settings.turbulence else None
        self._noise: list[float] = []
        self._next = 0
        self._eta = dryden_stationary(self._draw()) if self._rng is not None else (0.0, 0.0, 0.0)
        self._params: tuple[float, DrydenParameters | None] = (math.nan, None)
        self._start: tuple[float, ...] | None = None
        self._sums = [0.0] * len(_FLOWN)
        self._low = [math.inf] * len(_FLOWN)
        self._high = [-math.inf] * len(_FLOWN)
        self._steps = 0
        self._samples = 0
        self._square_sums = [0.0, 0.0]
        self.compiled = None
        if kernels.enabled():
            from morph_core.kernels import wind as kw

            sev = SEVERITIES[settings.turbulence] if settings.turbulence else None
            curve = POE_SIGMA_FT_S[sev.exceedance] if sev is not None else (0.0,) * len(_POE_ALT_FT)
            wc, ws, gusts = kw.new_arrays(settings, sev, _POE_ALT_FT, curve, step_s, int(round(step_s * 1e6)))
            ws[kw.WS_ETA : kw.WS_ETA + 3] = self._eta
            ws[kw.WS_NEXT] = self._next
            self.kw, self.compiled = kw, (wc, ws, gusts)
            self.noise = np.array(self._noise if self._noise else [0.0] * 3)

    def refill(self) -> None:
        """Compiled: keep three deviates ahead for the next step (the block drawn as the Python path does)."""
        assert self.compiled is not None  # only the compiled path calls this
        ws = self.compiled[1]
        if self._rng is not None and ws[self.kw.WS_NEXT] + 3 > len(self.noise):
            self.noise = self._rng.standard_normal(_NOISE_BLOCK)
            ws[self.kw.WS_NEXT] = 0

    def last_sample(self) -> WindSample:
        """Compiled: the sample the kernel wrote last."""
        assert self.compiled is not None  # only the compiled path calls this
        o = self.kw.WS_SAMPLE
        x, z, u, w = self.compiled[1][o : o + 4].tolist()
        out = _new_object(WindSample)
        out.__dict__.update(x_m_s=x, z_m_s=z, gust_u_m_s=u, gust_w_m_s=w)
        return out

    def _draw(self) -> tuple[float, float, float]:
        if self._next + 3 > len(self._noise):
            assert self._rng is not None  # drawn from only with turbulence
            self._noise, self._next = self._rng.standard_normal(_NOISE_BLOCK).tolist(), 0
        i = self._next
        self._next += 3
        return self._noise[i], self._noise[i + 1], self._noise[i + 2]

    def parameters(self, alt_m: float) -> DrydenParameters | None:
        """The Dryden model's sigma and L at this altitude (None without turbulence)."""
        if self.settings.turbulence is None:
            return None
        if self._params[0] != alt_m:  # sample() and advance() ask at the same altitude
            self._params = (alt_m, dryden_parameters(alt_m, self.settings.turbulence))
        return self._params[1]

    def sample(self, time_us: int, alt_m: float, theta_rad: float) -> WindSample:
        """The wind at this instant (call once per physics step, after :meth:`advance`)."""
        if self.compiled is not None:
            wc, ws, gusts = self.compiled
            self.kw.sample(wc, ws, gusts, float(time_us), alt_m, theta_rad)
            return self.last_sample()
        s = self.settings
        wx, wz = s.steady_x_m_s(alt_m), s.vertical_m_s
        for k, g in enumerate(s.gusts):
            if g.duration_s is not None:
                v = one_minus_cosine(g.amplitude_m_s, (time_us - g.start_us) / 1e6 / g.duration_s)
            else:
                if self._entry_m[k] is None and time_us >= g.start_us:
                    self._entry_m[k] = self.air_distance_m
                entered = self._entry_m[k]
                assert g.length_m is not None  # a gust has exactly one of duration_s and length_m
                v = (
                    0.0
                    if entered is None
                    else one_minus_cosine(g.amplitude_m_s, (self.air_distance_m - entered) / g.length_m)
                )
            if g.axis == "x":
                wx += v
            else:
                wz += v
        p = self.parameters(alt_m)
        u_g, w_g = (0.0, 0.0) if p is None else dryden_output(self._eta, p)
        self._samples += 1
        self._square_sums[0] += u_g * u_g
        self._square_sums[1] += w_g * w_g
        return WindSample(*earth_wind(wx, wz, u_g, w_g, theta_rad), u_g, w_g)

    def advance(self, airspeed_m_s: float, alt_m: float, dt_s: float) -> None:
        """Move the gust states over one physics step flown at ``airspeed_m_s`` (air-relative)."""
        if self.compiled is not None:
            self.refill()
            wc, ws, _ = self.compiled
            self.kw.advance(wc, ws, self.noise, airspeed_m_s, alt_m, dt_s)
            return
        self.air_distance_m += airspeed_m_s * dt_s
        p = self.parameters(alt_m)
        if p is None:
            return
        self._eta = dryden_step(self._eta, airspeed_m_s * dt_s / p.L_u_m, airspeed_m_s * dt_s / p.L_w_m, self._draw())
        flown = (p.sigma_u_m_s, p.sigma_w_m_s, p.L_u_m, p.L_w_m, p.L_u_m / airspeed_m_s, p.L_w_m / airspeed_m_s)
        if self._start is None:
            self._start = flown
        self._steps += 1
        for i, value in enumerate(flown):
            self._sums[i] += value
            if value < self._low[i]:
                self._low[i] = value
            if value > self._high[i]:
                self._high[i] = value

    def _from_compiled(self) -> None:
        """The compiled state's statistics into the attributes :meth:`stats` reads."""
        assert self.compiled is not None  # only the compiled path calls this
        kw, ws = self.kw, self.compiled[1].tolist()
        f = len(_FLOWN)
        self.air_distance_m = ws[kw.WS_AIR_M]
        self._steps, self._samples = int(ws[kw.WS_STEPS]), int(ws[kw.WS_SAMPLES])
        self._square_sums = [ws[kw.WS_SQ_U], ws[kw.WS_SQ_W]]
        self._start = tuple(ws[kw.WS_START : kw.WS_START + f]) if ws[kw.WS_HAS_START] else None
        self._sums = ws[kw.WS_SUMS : kw.WS_SUMS + f]
        self._low, self._high = ws[kw.WS_LOW : kw.WS_LOW + f], ws[kw.WS_HIGH : kw.WS_HIGH + f]

    def stats(self) -> dict:
        """What was flown: the Dryden sigma, L and L/V_a (``tau``) at the first step, their mean over
        the steps (time-weighted: every step is as long), min and max; the RMS of the logged u_g, w_g."""
        if self.compiled is not None:
            self._from_compiled()
        s = self.settings
        out: dict[str, object] = {
            "name": s.name,
            "turbulence": s.turbulence,
            "steady_along_track_m_s": s.along_track_m_s,
            "steady_vertical_m_s": s.vertical_m_s,
            "shear_per_s": s.shear_per_s,
            "shear_ref_alt_m": s.shear_ref_alt_m,
            "gusts": len(s.gusts),
            "air_distance_m": self.air_distance_m,
        }
        if self._steps:
            named = lambda values: dict(zip(_FLOWN, values))  # noqa: E731
            out["dryden"] = {
                "steps": self._steps,
                "start": named(self._start),
                "mean": named(v / self._steps for v in self._sums),
                "min": named(self._low),
                "max": named(self._high),
            }
        if self._samples:
            out["gust_rms_m_s"] = {
                "u": math.sqrt(self._square_sums[0] / self._samples),
                "w": math.sqrt(self._square_sums[1] / self._samples),
                "samples": self._samples,
            }
        return out
