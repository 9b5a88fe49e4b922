"""Airframe data: a TOML file with a unit and a source on every value.

Loaded into a frozen :class:`Airframe`. Units are checked against the unit the
equations expect, so a file that gives (say) mass in pounds is refused instead
of silently flying a different aircraft.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .errors import AirframeError
from .quantities import as_number, entry, quantity, read_toml

# Names of the aerodynamic coefficient fits, in the order the equations use.
AERO_COEFFICIENTS = (
    "CL0",
    "CLa",
    "CLde",
    "CLq",
    "CD0",
    "CDa",
    "CDa2",
    "CM0",
    "CMa",
    "CMde",
    "CMq",
)
_AERO_TERMS = ("const", "h_km", "mach", "xi")
_AERO_UNITS = {
    "CL0": "-",
    "CLa": "1/rad",
    "CLde": "1/rad",
    "CLq": "1/rad",
    "CD0": "-",
    "CDa": "1/rad",
    "CDa2": "1/rad^2",
    "CM0": "-",
    "CMa": "1/rad",
    "CMde": "1/rad",
    "CMq": "1/rad",
}


@dataclass(frozen=True)
class LinearFit:
    """C = const + h_km * h[km] + mach * Ma + xi * xi_n (the paper's Table III form)."""

    const: float
    h_km: float
    mach: float
    xi: float


@dataclass(frozen=True)
class Airframe:
    """Mass, geometry, propulsion, atmosphere fit and aerodynamic fits, SI units."""

    name: str
    mass_kg: float
    gravity_m_s2: float
    Iy_kg_m2: float
    span_min_m: float
    span_max_m: float
    wing_area_m2: float
    chord_m: float
    thrust_per_pct_N: float
    rho0_kg_m3: float
    h_scale_km: float
    rho_exponent: float
    a_coeff: float
    T0_K: float
    lapse_K_km: float
    aero: dict[str, LinearFit]

    def span_m(self, xi: float) -> float:
        """Wingspan for a morphing ratio xi in [0, 1] (paper's definition of xi_n)."""
        return self.span_min_m + xi * (self.span_max_m - self.span_min_m)


# section, key, expected unit; the order of the Airframe fields after `name`.
_SCALARS = (
    ("mass", "mass_kg", "kg"),
    ("mass", "gravity_m_s2", "m/s^2"),
    ("mass", "Iy_kg_m2", "kg*m^2"),
    ("geometry", "span_min_m", "m"),
    ("geometry", "span_max_m", "m"),
    ("geometry", "wing_area_m2", "m^2"),
    ("geometry", "chord_m", "m"),
    ("propulsion", "thrust_per_pct_N", "N/%"),
    ("atmosphere", "rho0_kg_m3", "kg/m^3"),
    ("atmosphere", "h_scale_km", "km"),
    ("atmosphere", "rho_exponent", "-"),
    ("atmosphere", "a_coeff", "m/s/sqrt(K)"),
    ("atmosphere", "T0_K", "K"),
    ("atmosphere", "lapse_K_km", "K/km"),
)
_POSITIVE = {
    "mass_kg",
    "gravity_m_s2",
    "Iy_kg_m2",
    "span_min_m",
    "span_max_m",
    "wing_area_m2",
    "chord_m",
    "thrust_per_pct_N",
    "rho0_kg_m3",
    "h_scale_km",
    "a_coeff",
    "T0_K",
}


def airframe_from_dict(doc: dict) -> Airframe:
    """Build an :class:`Airframe` from a parsed TOML document, checking every unit."""
    values: dict[str, float] = {}
    for section, key, unit in _SCALARS:
        value = quantity(doc, section, key, unit, AirframeError)
        if key in _POSITIVE and value <= 0.0:
            raise AirframeError(f"[{section}] {key}: must be positive, got {value}")
        values[key] = value
    if values["span_max_m"] <= values["span_min_m"]:
        raise AirframeError("[geometry] span_max_m must exceed span_min_m")
    aero = {}
    for name in AERO_COEFFICIENTS:
        item = entry(doc, "aero", name, _AERO_UNITS[name], AirframeError)
        aero[name] = LinearFit(*(as_number(f"[aero] {name}.{t}", item.get(t), AirframeError) for t in _AERO_TERMS))
    for name in ("CLde", "CMde"):
        if aero[name].xi != 0.0:
            # g(x) must not depend on the span: the model is input-affine in u
            # with the span acting only through the drift (paper eq. 4).
            raise AirframeError(f"[aero] {name}.xi must be 0 (control derivatives independent of span)")
    unknown = set(doc.get("aero", {})) - set(AERO_COEFFICIENTS)
    if unknown:
        raise AirframeError(f"[aero] unknown coefficients: {sorted(unknown)}")
    return Airframe(name=str(doc.get("name", "unnamed airframe")), aero=aero, **values)


def load_airframe(path: str | Path) -> Airframe:
    """Read and check an airframe TOML file."""
    doc = read_toml(path, AirframeError)
    try:
        return airframe_from_dict(doc)
    except AirframeError as exc:
        raise AirframeError(f"{path}: {exc}") from None
