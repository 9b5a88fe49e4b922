"""Airframe variants: the aircraft as it may really be, against its data sheet.

A variant scales, for every Table III coefficient, the constant term and the
xi term by one factor each, and the mass by another; the h_km and mach terms,
the geometry, the propulsion and the atmosphere stay. Factors come from a
seeded draw (uniform within 1 +- ``scale``, mass within 1 +- ``mass_scale``)
or from a named case (:data:`CASES`). The result is an ordinary
:class:`Airframe`, written back as a TOML file the loader reads
(:func:`airframe_toml`), each value's source naming its factor.

The control derivatives CLde and CMde are Table III coefficients too, so a
variant's g(x) differs from the file's: an autopilot flying its nominal file
knows g only approximately, as on a real aircraft.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from .airframe import _AERO_UNITS, _SCALARS, AERO_COEFFICIENTS, Airframe, LinearFit
from .errors import MorphError

DEFAULT_SCALE = 0.25
DEFAULT_MASS_SCALE = 0.10
MAX_SCALE = 0.9  # a factor must stay positive: a sign flip is another aircraft, not a variant

# Named cases: (coefficient -> (const factor, xi factor)), mass factor. The first three are the
# perturbations measured on the nominal controllers before this existed (docs/controllers-overview.md,
# "The unknown aircraft").
CASES: dict[str, tuple[dict[str, tuple[float, float]], float, str]] = {
    "more-drag": (
        {"CD0": (1.3, 1.3), "CDa": (1.3, 1.3), "CDa2": (1.3, 1.3)},
        1.0,
        "every drag fit 30 % higher (CD0, CDa, CDa2)",
    ),
    "less-lift": ({"CL0": (0.9, 0.9), "CLa": (0.9, 0.9)}, 1.0, "lift fits 10 % lower (CL0, CLa)"),
    "weak-pitch": (
        {"CMa": (0.75, 0.75), "CMq": (0.75, 0.75)},
        1.0,
        "pitch stiffness and damping 25 % weaker (CMa, CMq)",
    ),
    "heavy": ({}, 1.1, "10 % heavier"),
}


class PerturbError(MorphError):
    """A variant cannot be made from these settings (unknown case, bad scale)."""


@dataclass(frozen=True)
class Variant:
    """A perturbed airframe and how it was made."""

    airframe: Airframe
    factors: dict[str, tuple[float, float]]  # coefficient -> (const factor, xi factor)
    mass_factor: float
    how: str  # "seed 3, +-25 % / +-10 %" or "case more-drag: ..."

    def as_dict(self) -> dict:
        return {
            "how": self.how,
            "mass_factor": self.mass_factor,
            "factors": {k: {"const": c, "xi": x} for k, (c, x) in self.factors.items()},
        }


def _check_scale(name: str, value: float) -> float:
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise PerturbError(f"{name} must be a number, got {value!r}") from None
    if not (math.isfinite(value) and 0.0 <= value <= MAX_SCALE):
        raise PerturbError(f"{name} must be within 0 .. {MAX_SCALE:g} (a fraction, 0.25 = +-25 %), got {value}")
    return value


def apply_factors(af: Airframe, factors: dict[str, tuple[float, float]], mass_factor: float, name: str) -> Airframe:
    """``af`` with each named coefficient's const and xi terms and the mass scaled."""
    unknown = set(factors) - set(AERO_COEFFICIENTS)
    if unknown:
        raise PerturbError(f"unknown coefficients {sorted(unknown)}")
    aero = {}
    for key, fit in af.aero.items():
        fc, fx = factors.get(key, (1.0, 1.0))
        aero[key] = replace(fit, const=fit.const * fc, xi=fit.xi * fx)
    return replace(af, name=name, mass_kg=af.mass_kg * mass_factor, aero=aero)


def perturb(
    af: Airframe,
    seed: int | None = None,
    case: str | None = None,
    scale: float = DEFAULT_SCALE,
    mass_scale: float = DEFAULT_MASS_SCALE,
) -> Variant:
    """A seeded variant (``seed``) or a named one (``case``, which ignores the seed and scales)."""
    if case is not None:
        if case not in CASES:
            raise PerturbError(f"unknown case {case!r}; choose one of {', '.join(CASES)}")
        factors, mass_factor, about = CASES[case]
        how = f"case {case}: {about}"
    else:
        if seed is None or isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise PerturbError(f"seed must be an integer of 0 or more, got {seed!r}")
        scale, mass_scale = _check_scale("scale", scale), _check_scale("mass scale", mass_scale)
        rng = np.random.default_rng([int(seed), 0x6D6F7270])  # one stream per seed, apart from other draws
        draws = rng.uniform(1.0 - scale, 1.0 + scale, size=(len(AERO_COEFFICIENTS), 2))
        factors = {k: (float(c), float(x)) for k, (c, x) in zip(AERO_COEFFICIENTS, draws)}
        mass_factor = float(rng.uniform(1.0 - mass_scale, 1.0 + mass_scale))
        how = f"seed {seed}, coefficients within +-{100 * scale:g} %, mass within +-{100 * mass_scale:g} %"
    full = {k: factors.get(k, (1.0, 1.0)) for k in AERO_COEFFICIENTS}
    return Variant(apply_factors(af, full, mass_factor, f"{af.name} [variant: {how}]"), full, mass_factor, how)


def _fmt(v: float) -> str:
    return repr(float(v))


def airframe_toml(variant: Variant) -> str:
    """The variant as an airframe TOML file (every value with its unit and source)."""
    af = variant.airframe
    lines = [
        "# A variant of the airframe: the aircraft as it may really be (morph-gcs airframe perturb).",
        f"# {variant.how}",
        "",
        f"name = {_quote(af.name)}",
        "",
    ]
    section = None
    for sec, key, unit in _SCALARS:
        if sec != section:
            lines += ([""] if section else []) + [f"[{sec}]"]
            section = sec
        src = f"nominal x {variant.mass_factor:.6f} ({variant.how})" if key == "mass_kg" else "nominal"
        lines.append(f"{key} = {{ value = {_fmt(getattr(af, key))}, unit = {_quote(unit)}, source = {_quote(src)} }}")
    lines += ["", "[aero]"]
    for key in AERO_COEFFICIENTS:
        fit: LinearFit = af.aero[key]
        fc, fx = variant.factors[key]
        src = f"paper Table III, const x {fc:.6f}, xi x {fx:.6f}"
        lines.append(
            f"{key} = {{ const = {_fmt(fit.const)}, h_km = {_fmt(fit.h_km)}, mach = {_fmt(fit.mach)}, "
            f"xi = {_fmt(fit.xi)}, unit = {_quote(_AERO_UNITS[key])}, source = {_quote(src)} }}"
        )
    return "\n".join(lines) + "\n"


def _quote(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'
