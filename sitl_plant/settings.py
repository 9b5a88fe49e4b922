"""Typed plant settings loaded from TOML (``data/plant.toml`` plus an optional override file)."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

from morph_core.errors import MorphError
from morph_core.quantities import quantity, read_toml

from . import DEFAULT_SETTINGS, data_path


class SettingsError(MorphError):
    """A plant settings file or flag has a bad value."""


@dataclass(frozen=True)
class ActuatorSettings:
    elevator_limit_rad: float
    throttle_min_pct: float
    throttle_max_pct: float
    span_rate_limit_per_s: float
    elevator_lag_s: float
    throttle_lag_s: float
    span_lag_s: float


@dataclass(frozen=True)
class NoiseSettings:
    """Standard deviations of white Gaussian noise, drawn once per physics step."""

    elevator_rad: float
    throttle_pct: float
    span: float
    airspeed_m_s: float
    alpha_rad: float
    theta_rad: float
    q_rad_s: float
    alt_m: float

    @property
    def actuator_std(self) -> tuple[float, float, float]:
        return (self.elevator_rad, self.throttle_pct, self.span)

    @property
    def sensor_std(self) -> tuple[float, float, float, float, float]:
        return (self.airspeed_m_s, self.alpha_rad, self.theta_rad, self.q_rad_s, self.alt_m)


@dataclass(frozen=True)
class InitialState:
    airspeed_m_s: float
    alpha_rad: float
    theta_rad: float
    q_rad_s: float
    alt_m: float
    span: float

    @property
    def state(self) -> tuple[float, float, float, float, float]:
        return (self.airspeed_m_s, self.alpha_rad, self.theta_rad, self.q_rad_s, self.alt_m)


@dataclass(frozen=True)
class PlantSettings:
    step_s: float
    actuators: ActuatorSettings
    noise: NoiseSettings
    initial: InitialState
    home_lat_deg: float
    home_lon_deg: float
    heading_rad: float
    seed: int = 0
    xi_fixed: float | None = None  # hold ξ here (a jammed span), ignoring span commands

    @property
    def step_us(self) -> int:
        return int(round(self.step_s * 1e6))

    def with_changes(self, **changes) -> PlantSettings:
        """A copy with top-level fields changed, re-validated."""
        return validate(replace(self, **changes))


_SECTIONS = {
    "actuators": (
        ActuatorSettings,
        {
            "elevator_limit_rad": "rad",
            "throttle_min_pct": "%",
            "throttle_max_pct": "%",
            "span_rate_limit_per_s": "1/s",
            "elevator_lag_s": "s",
            "throttle_lag_s": "s",
            "span_lag_s": "s",
        },
    ),
    "initial": (
        InitialState,
        {"airspeed_m_s": "m/s", "alpha_rad": "rad", "theta_rad": "rad", "q_rad_s": "rad/s", "alt_m": "m", "span": "-"},
    ),
}
_NOISE = {
    "actuator_noise": {"elevator_rad": "rad", "throttle_pct": "%", "span": "-"},
    "sensor_noise": {"airspeed_m_s": "m/s", "alpha_rad": "rad", "theta_rad": "rad", "q_rad_s": "rad/s", "alt_m": "m"},
}
_TRACK = {"home_lat_deg": "deg", "home_lon_deg": "deg", "heading_deg": "deg"}


def _merged(base: dict, override: dict) -> dict:
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in base.items()}
    for section, table in override.items():
        if section not in out or not isinstance(table, dict):
            raise SettingsError(f"unknown settings section [{section}]")
        unknown = set(table) - set(out[section])
        if unknown:
            raise SettingsError(f"[{section}]: unknown settings {sorted(unknown)}")
        out[section].update(table)
    return out


def validate(s: PlantSettings) -> PlantSettings:
    """Check ranges; raise :class:`SettingsError` with the offending name."""
    if not 1e-4 <= s.step_s <= 0.1 or abs(s.step_s * 1e6 - s.step_us) > 1e-6:
        raise SettingsError(f"step_s must be a whole number of microseconds in [1e-4, 0.1] s, got {s.step_s}")
    a = s.actuators
    if not 0 < a.elevator_limit_rad <= 0.7:
        raise SettingsError("elevator_limit_rad must be in (0, 0.7] (the wire scale is 0.7 rad)")
    if not 0 <= a.throttle_min_pct < a.throttle_max_pct <= 100:
        raise SettingsError("throttle limits must satisfy 0 <= min < max <= 100 %")
    if a.span_rate_limit_per_s <= 0:
        raise SettingsError("span_rate_limit_per_s must be positive")
    for name in ("elevator_lag_s", "throttle_lag_s", "span_lag_s"):
        if getattr(a, name) < 0:
            raise SettingsError(f"{name} must be >= 0")
    for name, value in vars(s.noise).items():
        if value < 0:
            raise SettingsError(f"noise {name} must be >= 0 (a standard deviation)")
    i = s.initial
    if i.airspeed_m_s <= 0 or not 0 <= i.alt_m < 11000 or not 0 <= i.span <= 1:
        raise SettingsError("initial state needs airspeed > 0, altitude in [0, 11000) m, span in [0, 1]")
    if s.xi_fixed is not None and not 0 <= s.xi_fixed <= 1:
        raise SettingsError(f"fixed span must be in [0, 1], got {s.xi_fixed}")
    if not -90 < s.home_lat_deg < 90 or not -180 <= s.home_lon_deg <= 180:
        raise SettingsError("home latitude/longitude out of range")
    if not isinstance(s.seed, int) or s.seed < 0:
        raise SettingsError(f"seed must be a non-negative integer, got {s.seed!r}")
    return s


def settings_from_dict(doc: dict) -> PlantSettings:
    def section(name, units):
        return {k: quantity(doc, name, k, u, SettingsError) for k, u in units.items()}

    parts = {name: cls(**section(name, units)) for name, (cls, units) in _SECTIONS.items()}
    noise = NoiseSettings(
        **section("actuator_noise", _NOISE["actuator_noise"]), **section("sensor_noise", _NOISE["sensor_noise"])
    )
    track = section("track", _TRACK)
    return validate(
        PlantSettings(
            step_s=quantity(doc, "integration", "step_s", "s", SettingsError),
            actuators=parts["actuators"],
            noise=noise,
            initial=parts["initial"],
            home_lat_deg=track["home_lat_deg"],
            home_lon_deg=track["home_lon_deg"],
            heading_rad=math.radians(track["heading_deg"]),
        )
    )


def load_settings(override: str | Path | None = None) -> PlantSettings:
    """The shipped defaults, updated by an override file of the same shape."""
    doc = read_toml(data_path(DEFAULT_SETTINGS), SettingsError)
    if override is not None:
        doc = _merged(doc, read_toml(override, SettingsError))
    return settings_from_dict(doc)
