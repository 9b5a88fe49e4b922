"""Controllers behind one interface (:mod:`.base`), built through one registry (:mod:`.registry`).

A built-in is chosen by the CTRL_TYPE parameter; an outside controller by a spec (an entry point of the
``morph_sitl.controllers`` group, ``module:Class`` or ``FILE.py:Class``): docs/controllers-api.md.
"""

from __future__ import annotations

from .base import ActuatorLimits, Controller, ControllerBase, FlightTarget, missing_members
from .registry import (
    ENTRY_POINT_GROUP,
    EXTERNAL_CTRL_TYPE,
    REGISTRY,
    ControllerContext,
    ControllerRegistry,
    Registration,
    build,
    build_controller,
    controller_for_params,
    controller_spec,
    register,
    resolve,
)

__all__ = [
    "ActuatorLimits",
    "Controller",
    "ControllerBase",
    "ControllerContext",
    "ControllerRegistry",
    "ENTRY_POINT_GROUP",
    "EXTERNAL_CTRL_TYPE",
    "FlightTarget",
    "REGISTRY",
    "Registration",
    "build",
    "build_controller",
    "controller_for_params",
    "controller_spec",
    "missing_members",
    "register",
    "resolve",
]
