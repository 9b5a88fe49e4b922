"""Ground-station tools: the ``morph-gcs`` command line, the pieces it is built from, and a Python API.

``from gcs_tools import Sitl`` (see :mod:`gcs_tools.api`) starts a SITL in a
``with`` block; ``demo_mission()`` is the mission ``make demo`` flies. Both are
imported on first use, so the command line does not pay for them.
"""

from __future__ import annotations

__all__ = ["Sitl", "ScenarioResult", "demo_mission"]


def __getattr__(name: str):
    if name in ("Sitl", "ScenarioResult"):
        from . import api

        return getattr(api, name)
    if name == "demo_mission":
        from .sitl.demo import demo_mission

        return demo_mission
    raise AttributeError(f"module 'gcs_tools' has no attribute {name!r}")
