"""Controllers from outside the package, for the registry's tests: good ones in two shapes, and bad ones."""

from __future__ import annotations

from autopilot.controllers import ControllerBase
from morph_core.simlink import ActuatorCommand


class HoldTrim(ControllerBase):
    """The trim's inputs whatever the state: the smallest controller there is."""

    name = "hold_trim"

    def __init__(self, context):
        self.trims, self.xi_e = context.trims, context.param("GAME_XI_E")

    def set_target(self, target):
        self.trim = self.trims.get(target.airspeed_m_s, target.alt_m, self.xi_e).trim
        return self.trim

    def command(self, x):
        return ActuatorCommand(self.trim.elevator_rad, self.trim.throttle_pct, self.trim.xi)


class NoTrimAboveFl260(HoldTrim):
    """Holds the trim, but has none above 8000 m (as a controller on a model taught lower down): the flight's
    refusal path."""

    name = "no_trim_above_8000"

    def set_target(self, target):
        from morph_core.errors import TrimError

        if target.alt_m > 8000.0:
            raise TrimError(f"no trim above 8000 m (asked {target.alt_m:g} m)")
        return super().set_target(target)


def make_hold_trim(context):
    """A factory function instead of a class."""
    return HoldTrim(context)


class NotAController:
    """No interface at all."""


class NoCommand:
    """Everything but ``command``."""

    name, trim, uses_model = "no_command", None, False

    def set_target(self, target): ...
    def refresh(self): ...
    def set_lockstep(self, lockstep): ...
    def set_model(self, model): ...
    def solve_check(self, x):
        return ""

    def stats(self):
        return {}


class RaisesOnBuild(HoldTrim):
    def __init__(self, context):
        raise RuntimeError("refuses to be built")


def makes_nothing(context):
    """A factory that returns something that is not a controller."""
    return 42


NOT_CALLABLE = 3
