"""The autopilot: the MAVLink vehicle that ground stations see.

It estimates the state from the sim link, runs modes and missions, computes
actuator commands with a controller behind one interface, and speaks the
GCS protocols. It never imports :mod:`sitl_plant`: what it knows of the
aircraft is its own airframe file (``data/airframe.toml``).
"""

from importlib import resources
from pathlib import Path


def data_path(name: str) -> Path:
    """Path of a file shipped in ``autopilot/data``."""
    return Path(str(resources.files(__package__).joinpath("data", name)))


DEFAULT_AIRFRAME = "airframe.toml"
