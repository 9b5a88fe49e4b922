"""The truth plant: the paper's aircraft, its actuators and sensors, behind a MAVLink sim link.

It knows nothing of the controller. Library entry points: :class:`Plant`
(physics, no I/O), :func:`load_settings`, :func:`sitl_plant.wind.load_wind`
(a wind to fly through), and :mod:`sitl_plant.server` (the sim link).
Command line: ``sitl-plant``.
"""

from importlib import resources
from pathlib import Path


def data_path(name: str) -> Path:
    """Path of a file shipped in ``sitl_plant/data``."""
    return Path(str(resources.files(__package__).joinpath("data", name)))


DEFAULT_AIRFRAME = "airframe.toml"
DEFAULT_SETTINGS = "plant.toml"
