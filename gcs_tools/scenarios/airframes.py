"""The plant's airframe of a scenario: ``nominal``, a named variant, ``seed:N`` or a file.

A variant (:mod:`morph_core.perturb`) is made from the plant's own shipped
airframe and written once as an airframe TOML file (content-addressed, in a
folder of the system's temporary directory), so the in-process flight and the
plant process of a MAVLink flight read the very same file.
"""

from __future__ import annotations

import hashlib
import re
import tempfile
from functools import lru_cache
from pathlib import Path

from morph_core.airframe import Airframe, load_airframe
from morph_core.atomic import write_atomic
from morph_core.errors import MorphError
from morph_core.perturb import CASES, airframe_toml, perturb
from sitl_plant import DEFAULT_AIRFRAME
from sitl_plant import data_path as plant_data

NOMINAL = "nominal"
_SEED = re.compile(r"^seed:(\d{1,9})$")
CACHE_DIR = Path(tempfile.gettempdir()) / "morph-sitl-airframes"


class AirframeSpecError(MorphError):
    """An airframe spec names no airframe (unknown case, bad seed, missing file)."""


def check_airframe_spec(spec: str, folder: Path | None = None) -> str:
    """``spec`` checked and normalized: a path becomes absolute (relative paths are from ``folder``)."""
    if not isinstance(spec, str) or not spec:
        raise AirframeSpecError(
            f"an airframe is nominal, a variant ({', '.join(CASES)}), seed:N or a file; got {spec!r}"
        )
    if spec == NOMINAL or spec in CASES or _SEED.match(spec):
        return spec
    if spec.startswith("seed:"):
        raise AirframeSpecError(f"{spec!r}: seed:N needs an integer N of 0 or more")
    path = Path(spec)
    if not path.is_absolute() and folder is not None:
        path = folder / path
    if path.suffix != ".toml" or not path.is_file():
        raise AirframeSpecError(
            f"airframe {spec!r} is not nominal, a variant ({', '.join(CASES)}), seed:N or an existing .toml file"
        )
    return str(path.resolve())


def plant_airframe(spec: str) -> Path:
    """The airframe file the plant flies for ``spec`` (a variant is written on first use)."""
    spec = check_airframe_spec(spec)
    if spec == NOMINAL:
        return plant_data(DEFAULT_AIRFRAME)
    if spec in CASES or _SEED.match(spec):
        return _variant_file(spec)
    return Path(spec)


@lru_cache(maxsize=64)
def _variant_file(spec: str) -> Path:
    base = load_airframe(plant_data(DEFAULT_AIRFRAME))
    m = _SEED.match(spec)
    variant = perturb(base, seed=int(m.group(1))) if m else perturb(base, case=spec)
    text = airframe_toml(variant).encode()
    path = CACHE_DIR / f"{spec.replace(':', '-')}-{hashlib.sha256(text).hexdigest()[:16]}.toml"
    if not path.exists() or path.read_bytes() != text:
        write_atomic(path, text)
    return path


@lru_cache(maxsize=64)
def _load(path: str, mtime_ns: int, size: int) -> Airframe:
    return load_airframe(path)


def load_plant_airframe(spec: str) -> Airframe:
    """The plant's :class:`Airframe` for ``spec`` (read once per file version)."""
    path = plant_airframe(spec)
    st = path.stat()
    return _load(str(path), st.st_mtime_ns, st.st_size)
