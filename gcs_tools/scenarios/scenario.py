"""A scenario is data: a TOML file naming everything one flight needs (docs/scenarios.md).

The plant's sections (``[initial]``, ``[actuators]``, ``[actuator_noise]``,
``[sensor_noise]``) have the shape of ``sitl_plant/data/plant.toml`` and
override its defaults entry by entry, each ``{ value, unit, source }``; they
are checked by the plant's own settings code. Targets carry their units in
their names (``time_s``, ``airspeed_m_s``, ``alt_m``) and a ``source`` each.
Extra autopilot parameters (``[vehicle]``) are checked against the
parameter table. Every problem is one :class:`ScenarioError` line naming the
file and the key.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from autopilot.params import ParamError, ParamStore
from morph_core.errors import MorphError
from morph_core.quantities import as_number, quantity, read_toml
from sitl_plant import DEFAULT_SETTINGS
from sitl_plant import data_path as plant_data
from sitl_plant.settings import PlantSettings, SettingsError, settings_from_dict

from .airframes import check_airframe_spec

# what the controller sees (the vehicle's REF_MODE): the true errors, ERR_MAX_ALT/ERR_MAX_SPD clipping them, or the
# moving reference of autopilot.shaping (the vehicle's default)
REFERENCES = ("off", "clip", "shape")
REF_MODE = {"off": 0, "clip": 1, "shape": 2}
PLANT_SECTIONS = ("initial", "actuators", "actuator_noise", "sensor_noise")
SECTIONS = ("scenario", *PLANT_SECTIONS, "dispersion", "target", "span", "wind", "vehicle")
SCENARIO_KEYS = ("name", "class", "description", "airframe", "reference", "duration_s", "xi_e")
TARGET_KEYS = ("time_s", "airspeed_m_s", "alt_m", "source")
WIND_KINDS = ("name", "file", "settings")
DEFAULT_XI_E = 0.2  # the paper's xi_e (and GAME_XI_E's default)
MAX_DURATION_S = 3600.0
MAX_TARGETS = 100
# A target's altitude is set by a mission waypoint reached at once (WP_ALT_ACCEPT, see flight.py): a step beyond
# the acceptance radius would wait for the aircraft instead of the clock.
MAX_ALT_STEP_M = 900.0
# Parameters a scenario may not set: the flight sets them (the controller, the seed, the mission's timing).
RESERVED_PARAMS = ("CTRL_TYPE", "EXC_SEED", "WP_ALT_ACCEPT", "MIS_RESTART")
CLIP_PARAMS = ("ERR_MAX_ALT", "ERR_MAX_SPD")
# [dispersion]: per-seed Gaussian offsets of the initial state, key -> (unit, the largest standard deviation
# accepted). The bounds keep a dispersed start a start of the same scenario, not another manoeuvre.
DISPERSION_KEYS = {
    "airspeed_m_s": ("m/s", 5.0),
    "alpha_rad": ("rad", 0.05),
    "theta_rad": ("rad", 0.05),
    "q_rad_s": ("rad/s", 0.2),
    "alt_m": ("m", 50.0),
}
DISPERSION_TRUNCATION = 3.0  # draws are clipped to +-3 sigma: no seed starts in a far tail
_DISPERSION_STREAM = 0x0D15_9E75  # the dispersion's own random stream, apart from the plant's noise
_NAME = re.compile(r"^[a-z0-9][a-z0-9._-]{0,63}$")
_GRID_TOL = 1e-9


class ScenarioError(MorphError):
    """A scenario or suite file is missing, malformed or asks for something the product cannot fly."""


@dataclass(frozen=True)
class TargetStep:
    """From ``time_s`` on (simulated seconds from arming), fly ``airspeed_m_s`` at ``alt_m``."""

    time_s: float
    airspeed_m_s: float
    alt_m: float


@dataclass(frozen=True)
class WindSpec:
    """The wind: a shipped name (``kind`` "name"), a file ("file", an absolute path) or an inline table
    ("inline", its canonical JSON)."""

    kind: str
    value: str


@dataclass(frozen=True)
class Scenario:
    """Everything one flight needs; see docs/scenarios.md for the file format."""

    name: str
    scenario_class: str
    description: str
    duration_s: float
    airframe: str  # "nominal", a morph_core.perturb case, "seed:N" or a path
    targets: tuple[TargetStep, ...]
    xi_e: float  # span of the trims J is measured about (-)
    plant: PlantSettings  # initial state, actuators, noise, jam (seed 0: the cell's)
    wind: WindSpec | None = None
    reference: str = "shape"
    vehicle_params: tuple[tuple[str, float], ...] = ()
    source: str = ""  # the file it was read from ("" if made in code)
    dispersion: tuple[tuple[str, float], ...] = ()  # [dispersion]: (initial-state key, standard deviation)

    @property
    def step_s(self) -> float:
        return self.plant.step_s

    @property
    def steps(self) -> int:
        """Physics steps flown (the truth log has one more row: the initial state)."""
        return int(round(self.duration_s / self.plant.step_s))

    @property
    def seeded(self) -> bool:
        """Whether the seed changes this flight: actuator or sensor noise, Dryden turbulence, or the
        excitation (EXC_ELEV, EXC_THR). Without any, every seed flies the same cell."""
        from .wind import wind_settings

        w = wind_settings(self.wind, self.name)
        params = dict(self.vehicle_params)
        return (
            any(v > 0 for v in vars(self.plant.noise).values())
            or (w is not None and w.turbulence is not None)
            or params.get("EXC_ELEV", 0.0) > 0
            or params.get("EXC_THR", 0.0) > 0
            or any(sigma > 0 for _, sigma in self.dispersion)
        )

    def dispersed(self, seed: int) -> Scenario:
        """This scenario as seed ``seed`` flies it: the initial state offset by the ``[dispersion]`` draw of
        that seed (seed 0, or no dispersion: the scenario itself, bit for bit). The draw comes from a stream
        of its own (the seed and a fixed tag), so it leaves the plant's noise stream untouched, and every
        key draws whether its sigma is zero or not, so adding a key does not move the others' draws."""
        if seed == 0 or not any(sigma > 0 for _, sigma in self.dispersion):
            return self
        z = np.random.default_rng([int(seed), _DISPERSION_STREAM]).standard_normal(len(DISPERSION_KEYS))
        z = np.clip(z, -DISPERSION_TRUNCATION, DISPERSION_TRUNCATION)
        sigma = dict(self.dispersion)
        start = self.plant.initial
        changes = {
            key: getattr(start, key) + float(zk) * sigma.get(key, 0.0)
            for key, zk in zip(DISPERSION_KEYS, z)
            if sigma.get(key, 0.0) > 0
        }
        return replace(self, plant=self.plant.with_changes(initial=replace(start, **changes)))

    @property
    def xi_fixed(self) -> float | None:
        """The jammed span (the plant ignores span commands), or None."""
        return self.plant.xi_fixed

    def with_airframe(self, spec: str) -> Scenario:
        """The same scenario flown on another plant airframe (a campaign's variant cell)."""
        folder = Path(self.source).parent if self.source else None
        return replace(self, airframe=check_airframe_spec(spec, folder))


# --------------------------------------------------------------------------- reading


def _string(where: str, table: dict, key: str, default: str | None = None) -> str:
    value = table.get(key, default)
    if value is None:
        raise ScenarioError(f"{where}: missing {key}")
    if not isinstance(value, str):
        raise ScenarioError(f"{where}: {key} must be a string, got {value!r}")
    return value


def _table(where: str, table, allowed) -> dict:
    if not isinstance(table, dict):
        raise ScenarioError(f"{where}: expected a table, got {table!r}")
    unknown = sorted(set(table) - set(allowed))
    if unknown:
        raise ScenarioError(f"{where}: unknown keys {unknown}; allowed: {', '.join(allowed)}")
    return table


def _plant_settings(doc: dict) -> PlantSettings:
    """The plant's defaults with the scenario's plant sections laid over them, checked by the plant's code."""
    base = read_toml(plant_data(DEFAULT_SETTINGS), ScenarioError)
    for section in PLANT_SECTIONS:
        if section in doc:
            base[section].update(_table(f"[{section}]", doc[section], base[section]))
    try:
        settings = settings_from_dict(base)
    except SettingsError as exc:
        raise ScenarioError(str(exc)) from None
    if "fixed" in _table("[span]", doc.get("span", {}), ("fixed",)):
        try:
            settings = settings.with_changes(xi_fixed=quantity(doc, "span", "fixed", "-", ScenarioError))
        except SettingsError as exc:
            raise ScenarioError(f"[span] {exc}") from None
    return settings


def _dispersion(doc: dict) -> tuple[tuple[str, float], ...]:
    """The ``[dispersion]`` table: standard deviations of the initial state's per-seed offsets."""
    table = _table("[dispersion]", doc.get("dispersion", {}), DISPERSION_KEYS)
    out = []
    for key, (unit, largest) in DISPERSION_KEYS.items():
        if key in table:
            sigma = quantity(doc, "dispersion", key, unit, ScenarioError)
            if not 0.0 <= sigma <= largest:
                raise ScenarioError(
                    f"[dispersion] {key} is a standard deviation in [0, {largest:g}] {unit}, got {sigma:g}"
                )
            out.append((key, sigma))
    return tuple(out)


def _on_grid(value: float, step_s: float) -> bool:
    n = value / step_s
    return abs(n - round(n)) <= _GRID_TOL * max(1.0, abs(n))


def _targets(doc: dict, duration_s: float, step_s: float) -> tuple[TargetStep, ...]:
    raw = doc.get("target")
    if not isinstance(raw, list) or not raw:
        raise ScenarioError("needs at least one [[target]] (time_s, airspeed_m_s, alt_m, source)")
    if len(raw) > MAX_TARGETS:
        raise ScenarioError(f"at most {MAX_TARGETS} targets, got {len(raw)}")
    out = []
    for k, item in enumerate(raw, start=1):
        where = f"[[target]] {k}"
        item = _table(where, item, TARGET_KEYS)
        missing = [key for key in TARGET_KEYS if key not in item]
        if missing:
            raise ScenarioError(f"{where}: missing {', '.join(missing)}")
        if not isinstance(item["source"], str) or not item["source"]:
            raise ScenarioError(f"{where}: source must be a non-empty string")
        t, v, h = (as_number(f"{where} {key}", item[key], ScenarioError) for key in TARGET_KEYS[:3])
        if not _on_grid(t, step_s):
            raise ScenarioError(f"{where}: time_s {t:g} is not on the physics step grid ({step_s:g} s)")
        out.append(TargetStep(round(t / step_s) * step_s, v, h))
    if out[0].time_s != 0.0:
        raise ScenarioError(
            f"the first target must be at time_s = 0 (what the aircraft flies from arming), got {out[0].time_s:g}"
        )
    for a, b in zip(out, out[1:]):
        if not b.time_s > a.time_s:
            raise ScenarioError(f"target times must increase, got {a.time_s:g} then {b.time_s:g}")
        if abs(b.alt_m - a.alt_m) > MAX_ALT_STEP_M:
            raise ScenarioError(
                f"altitude steps must be at most {MAX_ALT_STEP_M:g} m, got {a.alt_m:g} to {b.alt_m:g} m"
            )
    if out[-1].time_s >= duration_s:
        raise ScenarioError(f"the last target (at {out[-1].time_s:g} s) must start before the end ({duration_s:g} s)")
    return tuple(out)


def _wind(doc: dict, folder: Path | None) -> WindSpec | None:
    if "wind" not in doc:
        return None
    table = _table("[wind]", doc["wind"], WIND_KINDS)
    if len(table) != 1:
        raise ScenarioError(
            "[wind] takes exactly one of name (a shipped wind), file (a wind TOML) or settings "
            "(an inline table of a wind file's shape)"
        )
    kind, value = next(iter(table.items()))
    if kind == "settings":
        if not isinstance(value, dict):
            raise ScenarioError("[wind] settings must be a table")
        return WindSpec("inline", json.dumps(value, sort_keys=True))
    if not isinstance(value, str) or not value:
        raise ScenarioError(f"[wind] {kind} must be a non-empty string, got {value!r}")
    if kind == "name":
        if not _NAME.match(value):
            raise ScenarioError(f"[wind] name {value!r} is not a shipped wind's name (a file goes in file = ...)")
        return WindSpec("name", value)
    path = Path(value)
    if not path.is_absolute() and folder is not None:
        path = folder / path
    if not path.is_file():
        raise ScenarioError(f"[wind] file {value!r} not found (relative paths are from the scenario's folder)")
    return WindSpec("file", str(path.resolve()))


def _vehicle(doc: dict, reference: str) -> tuple[tuple[str, float], ...]:
    table = doc.get("vehicle", {})
    if not isinstance(table, dict):
        raise ScenarioError("[vehicle] must be a table of PARAMETER = value")
    store = ParamStore(None)
    out = []
    for name, value in table.items():
        if name in RESERVED_PARAMS:
            raise ScenarioError(
                f"[vehicle] {name} is set by the flight itself (the cell's controller, seed or mission timing)"
            )
        if reference != "clip" and name in CLIP_PARAMS:
            raise ScenarioError(f'[vehicle] {name} clips the errors, but reference = "{reference}" (use "clip")')
        if name == "REF_MODE":
            raise ScenarioError("[vehicle] REF_MODE is the scenario's reference (off, clip, shape)")
        try:
            out.append((name, store.check(name, value)))
        except ParamError as exc:
            raise ScenarioError(f"[vehicle] {exc}") from None
    return tuple(out)


def vehicle_limit(scenario_params: dict[str, float], name: str) -> float:
    """A vehicle parameter as the scenario flies it: its ``[vehicle]`` value, else the default."""
    return scenario_params.get(name, ParamStore(None).get(name))


def _check_limits(targets, params: dict[str, float]) -> None:
    """Every target inside the vehicle's AIRSPEED_MIN..MAX and ALT_MIN..MAX: it would refuse it otherwise."""
    lo_v, hi_v, lo_h, hi_h = (vehicle_limit(params, n) for n in ("AIRSPEED_MIN", "AIRSPEED_MAX", "ALT_MIN", "ALT_MAX"))
    for k, t in enumerate(targets, start=1):
        if not lo_v <= t.airspeed_m_s <= hi_v:
            raise ScenarioError(
                f"[[target]] {k}: airspeed {t.airspeed_m_s:g} m/s outside the vehicle's "
                f"AIRSPEED_MIN..AIRSPEED_MAX ({lo_v:g}..{hi_v:g} m/s)"
            )
        if not lo_h <= t.alt_m <= hi_h:
            raise ScenarioError(
                f"[[target]] {k}: altitude {t.alt_m:g} m outside the vehicle's ALT_MIN..ALT_MAX ({lo_h:g}..{hi_h:g} m)"
            )


def scenario_from_dict(
    doc: dict, where: str = "scenario", folder: Path | None = None, default_name: str | None = None
) -> Scenario:
    """A checked :class:`Scenario` from a parsed document; ``where`` (the file) starts every error message,
    ``folder`` anchors relative paths, ``default_name`` is the name when [scenario] gives none."""
    try:
        return _scenario(doc, folder, default_name, where)
    except ScenarioError as exc:
        raise ScenarioError(f"{where}: {exc}") from None


def _scenario(doc, folder: Path | None, default_name: str | None, where: str) -> Scenario:
    if not isinstance(doc, dict):
        raise ScenarioError("expected a TOML document")
    _table("the file", doc, SECTIONS)
    head = _table("[scenario]", doc.get("scenario", {}), SCENARIO_KEYS)
    name = _string("[scenario]", head, "name", default_name)
    scenario_class = _string("[scenario]", head, "class")
    for what, value in (("name", name), ("class", scenario_class)):
        if not _NAME.match(value):
            raise ScenarioError(f"[scenario] {what} {value!r} must be 1-64 lower-case letters, digits, '.', '_' or '-'")
    description = _string("[scenario]", head, "description", "")
    reference = _string("[scenario]", head, "reference", "shape")
    if reference not in REFERENCES:
        raise ScenarioError(f"[scenario] reference must be one of {', '.join(REFERENCES)}, got {reference!r}")
    try:
        airframe = check_airframe_spec(_string("[scenario]", head, "airframe", "nominal"), folder)
    except MorphError as exc:
        raise ScenarioError(f"[scenario] airframe: {exc}") from None
    plant = _plant_settings(doc)
    duration = quantity(doc, "scenario", "duration_s", "s", ScenarioError)
    if not 0.0 < duration <= MAX_DURATION_S:
        raise ScenarioError(f"[scenario] duration_s must be in (0, {MAX_DURATION_S:g}] s, got {duration:g}")
    if not _on_grid(duration, plant.step_s):
        raise ScenarioError(
            f"[scenario] duration_s {duration:g} is not a whole number of physics steps ({plant.step_s:g} s)"
        )
    xi_e = quantity(doc, "scenario", "xi_e", "-", ScenarioError) if "xi_e" in head else DEFAULT_XI_E
    if not 0.0 <= xi_e <= 1.0:
        raise ScenarioError(f"[scenario] xi_e must be in [0, 1], got {xi_e:g}")
    targets = _targets(doc, duration, plant.step_s)
    dispersion = _dispersion(doc)
    vehicle = _vehicle(doc, reference)
    _check_limits(targets, dict(vehicle))
    wind = _wind(doc, folder)
    from .wind import wind_settings

    wind_settings(wind, name)  # the plant's own checks, now rather than in flight
    return Scenario(
        name=name,
        scenario_class=scenario_class,
        description=description,
        duration_s=duration,
        airframe=airframe,
        targets=targets,
        xi_e=xi_e,
        plant=plant,
        wind=wind,
        reference=reference,
        vehicle_params=vehicle,
        source=where if folder is not None else "",
        dispersion=dispersion,
    )


def read_scenario_file(path: str | Path) -> Scenario:
    """The scenario in ``path`` (its name: [scenario] name, else the file's stem)."""
    path = Path(path)
    if path.is_dir():
        raise ScenarioError(f"{path} is a folder, not a scenario file (a folder of scenarios is a suite)")
    try:
        doc = read_toml(path, ScenarioError)
    except OSError as exc:
        raise ScenarioError(f"{path}: {exc.strerror or exc}") from None
    return scenario_from_dict(doc, str(path), path.resolve().parent, path.stem)


# --------------------------------------------------------------------------- writing for the plant process

_UNITS = {
    "actuators": {
        "elevator_limit_rad": "rad",
        "throttle_min_pct": "%",
        "throttle_max_pct": "%",
        "span_rate_limit_per_s": "1/s",
        "elevator_lag_s": "s",
        "throttle_lag_s": "s",
        "span_lag_s": "s",
    },
    "actuator_noise": {"elevator_rad": "rad", "throttle_pct": "%", "span": "-"},
    "sensor_noise": {"airspeed_m_s": "m/s", "alpha_rad": "rad", "theta_rad": "rad", "q_rad_s": "rad/s", "alt_m": "m"},
    "initial": {
        "airspeed_m_s": "m/s",
        "alpha_rad": "rad",
        "theta_rad": "rad",
        "q_rad_s": "rad/s",
        "alt_m": "m",
        "span": "-",
    },
}


def settings_text(s: PlantSettings) -> str:
    """``s`` as a plant settings file for ``sitl-plant run --config``: the MAVLink flight's plant reads it and
    flies exactly the settings of the in-process one (floats written by repr, so exactly). The seed and the
    span jam are flags of their own (``--seed``, ``--xi-fixed``)."""
    src = 'source = "a scenario (gcs_tools.scenarios)"'
    objects = {"actuators": s.actuators, "actuator_noise": s.noise, "sensor_noise": s.noise, "initial": s.initial}
    lines = ["[integration]", f'step_s = {{ value = {s.step_s!r}, unit = "s", {src} }}', ""]
    for section, units in _UNITS.items():
        lines.append(f"[{section}]")
        for key, unit in units.items():
            lines.append(f'{key} = {{ value = {float(getattr(objects[section], key))!r}, unit = "{unit}", {src} }}')
        lines.append("")
    lines += [
        "[track]",
        f'home_lat_deg = {{ value = {s.home_lat_deg!r}, unit = "deg", {src} }}',
        f'home_lon_deg = {{ value = {s.home_lon_deg!r}, unit = "deg", {src} }}',
        f'heading_deg = {{ value = {math.degrees(s.heading_rad)!r}, unit = "deg", {src} }}',
        "",
    ]
    return "\n".join(lines)
