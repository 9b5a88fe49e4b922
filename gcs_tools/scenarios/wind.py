"""The scenario's wind, handed to the plant: in process as the ``Plant``'s ``wind``, through MAVLink as
``sitl-plant run --wind FILE``; both read the same :class:`sitl_plant.wind.WindSettings`.

A scenario names a shipped wind (``[wind] name``), a wind file (``file``) or writes one inline
(``[wind.settings]``, the sections of a wind file: ``steady``, ``shear``, ``turbulence``, ``[[gust]]``).
An inline wind goes to the plant process as a file written from the table (:func:`wind_toml`).
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

from morph_core.errors import MorphError
from sitl_plant.wind import WindSettings, load_wind, shipped_winds, wind_from_dict

from .scenario import Scenario, ScenarioError, WindSpec


@lru_cache(maxsize=64)
def wind_settings(spec: WindSpec | None, name: str = "inline") -> WindSettings | None:
    """The plant's wind for ``spec`` (None: still air); raises ScenarioError for a wind the plant refuses."""
    if spec is None:
        return None
    try:
        if spec.kind == "name":
            if spec.value not in shipped_winds():
                raise ScenarioError(f"[wind] unknown wind {spec.value!r}; shipped: {', '.join(shipped_winds())}")
            return load_wind(spec.value)
        if spec.kind == "file":
            return load_wind(Path(spec.value))
        return wind_from_dict(json.loads(spec.value), name)
    except ScenarioError:
        raise
    except MorphError as exc:
        raise ScenarioError(f"[wind] {exc}") from None


def plant_wind(scenario: Scenario) -> dict:
    """Keyword arguments of :class:`sitl_plant.plant.Plant` for the scenario's wind ({} in still air)."""
    w = wind_settings(scenario.wind, scenario.name)
    return {} if w is None else {"wind": w}


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v) if isinstance(v, int) else repr(float(v))
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a TOML basic string
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{json.dumps(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise ScenarioError(f"[wind] settings: cannot write a {type(v).__name__} value")


def wind_toml(table: dict) -> str:
    """An inline wind table (already checked by :func:`wind_settings`) as a wind file."""
    lines = []
    for section, body in table.items():
        items = body if isinstance(body, list) else [body]
        for item in items:
            lines.append(f"[[{section}]]" if isinstance(body, list) else f"[{section}]")
            lines += [f"{json.dumps(k)} = {_toml_value(v)}" for k, v in item.items()]
            lines.append("")
    return "\n".join(lines)


def wind_file(scenario: Scenario, folder: Path) -> Path | str | None:
    """What ``sitl-plant run --wind`` gets: a shipped name, the wind file, or the inline table written into
    ``folder``; None in still air."""
    spec = scenario.wind
    if spec is None:
        return None
    wind_settings(spec, scenario.name)  # refused here, in one line, not by the plant process
    if spec.kind == "name":
        return spec.value
    if spec.kind == "file":
        return Path(spec.value)
    path = folder / f"{scenario.name}.toml"  # the stem names the wind, as in process
    path.write_text(wind_toml(json.loads(spec.value)))
    return path
