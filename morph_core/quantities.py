"""Reading `{ value, unit, source }` entries from TOML data files.

Shared by every data file of the project (airframes, plant settings): each
value must carry the unit the code expects and a source, or it is refused.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

from .errors import MorphError


def read_toml(path: str | Path, error: type[MorphError]) -> dict:
    """Parse a TOML file, turning I/O and syntax problems into ``error``."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise error(f"file not found: {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{path} is not valid TOML: {exc}") from None
    except UnicodeDecodeError:
        raise error(f"{path} is not valid TOML: not UTF-8 text") from None


def as_number(where: str, value: object, error: type[MorphError]) -> float:
    """A finite float, or ``error`` naming where the bad value was."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise error(f"{where}: expected a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise error(f"{where}: value must be finite, got {value}")
    return value


def entry(doc: dict, section: str, key: str, unit: str, error: type[MorphError]) -> dict:
    """The table ``[section] key`` after checking it has ``unit`` and a source."""
    where = f"[{section}] {key}"
    try:
        item = doc[section][key]
    except (KeyError, TypeError):
        raise error(f"missing {where}") from None
    if not isinstance(item, dict):
        raise error(f"{where}: expected {{ value, unit, source }}, got {item!r}")
    if not item.get("source"):
        raise error(f"{where}: every value needs a 'source'")
    if item.get("unit") != unit:
        raise error(f"{where}: unit must be {unit!r}, file says {item.get('unit')!r}")
    return item


def quantity(doc: dict, section: str, key: str, unit: str, error: type[MorphError]) -> float:
    """The checked ``value`` of ``[section] key``."""
    item = entry(doc, section, key, unit, error)
    return as_number(f"[{section}] {key}", item.get("value"), error)
