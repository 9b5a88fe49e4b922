"""The controller interface: everything the vehicle asks of a control law, with defaults in a base class.

A controller turns the estimated state into an actuator demand about the trim of its active target. The
vehicle calls, and nothing else (no attribute is probed for):

- ``set_target(target)`` when the target changes (a new trim; TrimError when there is none);
- ``command(x)`` once per physics step, with x = [V, alpha, theta, q, h] (SI, the index map of
  :mod:`morph_core.longitudinal`) as the reference stage shaped it; the demand is unsaturated;
- ``refresh()`` once that command is out (a pipelined solve or a learning step for the next one);
- ``set_lockstep(lockstep)`` when the plant says whether it runs in lockstep (then a controller budgets
  by iterations only, so a flight repeats exactly) or in real time;
- ``set_model(model)`` with a new learned model between two steps (ModelUnusableError or TrimError
  when it cannot fly it: the old one keeps flying); ``uses_model`` says whether models matter to it;
- ``solve_check(x)`` when a candidate model is judged: "" if the law solves its own problem at x, else why;
- ``trim``: the TrimPoint of the active target (None before the first), held while the plant is silent;
- ``stats()`` for telemetry, the autopilot's ``--stats-json`` and the benchmarks.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol, runtime_checkable

from morph_core.errors import ConfigurationError
from morph_core.renamed import NOT_GIVEN, renamed_attribute, renamed_keyword

if TYPE_CHECKING:  # types only: importing the controller interface stays cheap (launchers resolve specs)
    from morph_core.simlink import ActuatorCommand
    from morph_core.trim import TrimPoint


@dataclass(frozen=True)
class FlightTarget:
    """What modes and missions ask for: an airspeed and an altitude (SI).

    ``xi`` pins the span ratio ξ (a manual span command, or a span found stuck); None lets the
    controller choose (a fixed-span controller then uses its own setting). ``span``, the former name
    of ``xi``, still works for one release as a keyword and as an attribute, with a DeprecationWarning.
    """

    airspeed_m_s: float
    alt_m: float
    xi: float | None = None

    def __init__(
        self, airspeed_m_s: float, alt_m: float, xi: float | None = None, *, span: float | None = NOT_GIVEN
    ) -> None:
        if span is not NOT_GIVEN:
            xi = renamed_keyword("FlightTarget", "span", "xi", NOT_GIVEN if xi is None else xi, span)
        object.__setattr__(self, "airspeed_m_s", airspeed_m_s)  # as the dataclass's __init__ sets a frozen one
        object.__setattr__(self, "alt_m", alt_m)
        object.__setattr__(self, "xi", xi)

    span = renamed_attribute("FlightTarget", "span", "xi")


@dataclass(frozen=True)
class ActuatorLimits:
    """The actuators as the designs take them: the travel the vehicle saturates every command to (elevator
    +-``elevator_rad``, throttle in [``throttle_min_pct``, ``throttle_max_pct``], span ratio in [``span_min``,
    ``span_max``]) and the span's speed: ``span_rate_per_s`` (the most it moves per second, 1/s) and ``span_lag_s``
    (its first-order lag, s). Limits that cross (THR_MIN above THR_MAX) are kept as set: the saturation then gives
    the maximum, as it always has."""

    elevator_rad: float = 0.7
    throttle_min_pct: float = 0.0
    throttle_max_pct: float = 100.0
    span_min: float = 0.0
    span_max: float = 1.0
    span_rate_per_s: float = 0.25
    span_lag_s: float = 0.0

    def __post_init__(self) -> None:
        values = (
            self.elevator_rad,
            self.throttle_min_pct,
            self.throttle_max_pct,
            self.span_min,
            self.span_max,
            self.span_rate_per_s,
            self.span_lag_s,
        )
        if not (
            all(map(math.isfinite, values))
            and self.elevator_rad > 0
            and self.span_rate_per_s > 0
            and self.span_lag_s >= 0
        ):
            raise ConfigurationError(
                f"actuator limits must be finite, the elevator's and the span rate positive, "
                f"the span lag not negative, got {values}"
            )

    @classmethod
    def from_params(cls, param: Callable[[str], float]) -> ActuatorLimits:
        """The vehicle's parameters ELEV_LIMIT (rad), THR_MIN and THR_MAX (%); the span's full travel; its rate
        SPAN_RATE_MAX (1/s), or the slower one the vehicle measured (ACT_SPAN_RATE, when not 0); SPAN_LAG (s)."""
        rate, measured = param("SPAN_RATE_MAX"), param("ACT_SPAN_RATE")
        return cls(
            param("ELEV_LIMIT"),
            param("THR_MIN"),
            param("THR_MAX"),
            span_rate_per_s=min(rate, measured) if measured > 0 else rate,
            span_lag_s=param("SPAN_LAG"),
        )


@runtime_checkable
class Controller(Protocol):
    """One control law, as the vehicle drives it (module docstring)."""

    name: str
    trim: TrimPoint | None
    uses_model: bool

    def set_target(self, target: FlightTarget) -> TrimPoint:
        """Re-trim for a new target; raises TrimError when none exists."""

    def command(self, x: Sequence[float]) -> ActuatorCommand:
        """Actuator demand for state x (unsaturated: the vehicle applies limits)."""

    def refresh(self) -> None:
        """The last command is out: prepare the next one (runs while the plant integrates)."""

    def set_lockstep(self, lockstep: bool) -> None:
        """The plant runs in lockstep (budget by iterations only) or in real time."""

    def set_model(self, model) -> None:
        """Fly a new learned model from the next step on; raises (nothing changed) when it cannot."""

    def solve_check(self, x: Sequence[float]) -> str:
        """ "" if the law solves its own problem at x with its present model, else why not."""

    def stats(self) -> dict:
        """Counters and timings for telemetry and benchmarks."""


class ControllerBase(ABC):
    """Defaults for everything but ``set_target`` and ``command``: a law without a pipelined step, that
    does not budget by time, does not fly the learned model and always solves. Subclasses set ``name``
    (default: the class's name) and ``trim`` (in ``set_target``)."""

    name: str = "controller"
    trim: TrimPoint | None = None
    uses_model: bool = False

    def __init_subclass__(cls, **kw) -> None:
        super().__init_subclass__(**kw)
        if "name" not in cls.__dict__:
            cls.name = cls.__name__

    @abstractmethod
    def set_target(self, target: FlightTarget) -> TrimPoint:
        """Re-trim for a new target; raises TrimError when none exists."""

    @abstractmethod
    def command(self, x: Sequence[float]) -> ActuatorCommand:
        """Actuator demand for state x (unsaturated)."""

    def refresh(self) -> None:
        return None

    def set_lockstep(self, lockstep: bool) -> None:
        return None

    def set_model(self, model) -> None:
        return None

    def solve_check(self, x: Sequence[float]) -> str:
        return ""

    def stats(self) -> dict:
        return {"controller": self.name}


#: the protocol's members, in the order a missing one is named
PROTOCOL_MEMBERS = (
    "name",
    "trim",
    "uses_model",
    "set_target",
    "command",
    "refresh",
    "set_lockstep",
    "set_model",
    "solve_check",
    "stats",
)
_METHODS = frozenset(PROTOCOL_MEMBERS[3:])


def missing_members(obj) -> list[str]:
    """The protocol members ``obj`` (an instance, or a class before it is built) lacks: [] for a controller.

    This is the one place that looks at a controller's attributes: the registry asks it once, when a
    controller is resolved or built, so nothing that drives a controller ever has to."""
    missing = []
    for member in PROTOCOL_MEMBERS:
        if isinstance(obj, type) and member not in _METHODS:
            continue  # data members may first be set in __init__
        if not hasattr(obj, member) or (member in _METHODS and not callable(getattr(obj, member))):
            missing.append(member)
    return missing
