"""What a campaign flies: the binding of its machinery to scenarios and a flight function.

:class:`FlightSide` is everything the campaign needs from outside: how to load a suite, read a
scenario's name, class and airframe, put a scenario on another airframe, write a variant's airframe
file (to learn its model), fly a cell (metrics) and fly it again with its trajectory (plots), and how
to learn a variant model. :func:`scenario_side` binds it to :mod:`gcs_tools.scenarios`; tests bind it to
a small computation of their own.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypedDict

from .cells import NOMINAL, Task
from .models import ModelJob, learn


# Per shipped suite: seeds per scenario and airframe (unless its file says seeds_per_class), and the
# airframes (None: each scenario its own).
class SuiteDefaults(TypedDict):
    seeds: int  # seeds per scenario
    airframes: tuple[str, ...] | None  # None: the nominal airframe alone


SUITE_DEFAULTS: dict[str, SuiteDefaults] = {
    "quick": {"seeds": 5, "airframes": None},
    "full": {"seeds": 20, "airframes": ("nominal", "more-drag", "less-lift", "weak-pitch", "seed:1")},
}
DEFAULT_SEEDS = 20


@dataclass(frozen=True)
class FlightSide:
    load_suite: Callable[[str], tuple]
    name_of: Callable[[Any], str]
    class_of: Callable[[Any], str]
    airframe_of: Callable[[Any], str]
    with_airframe: Callable[[Any, str], Any]
    airframe_toml: Callable[[str], str]
    fly: Callable[[Task], Mapping]
    fly_trajectory: Callable[[Task], tuple[Mapping, Mapping]]
    controllers: Callable[[], tuple[str, ...]]
    seeded: Callable[[Any], bool] = lambda scenario: True
    duration_of: Callable[[Any], float] = lambda scenario: 0.0  # simulated seconds of one flight
    check_controller: Callable[[str], object] | None = None  # raises MorphError for a bad spec
    # what a suite says of its campaign: {"seeds_per_class": int | None, "controllers": tuple | None}
    suite_campaign: Callable[[str], Mapping] = lambda suite: {}
    baseline: str | None = None
    learn: Callable[[ModelJob], dict] = learn


def is_nominal(airframe: str) -> bool:
    return airframe == NOMINAL


# ---- gcs_tools.scenarios (imported in the functions: a worker imports what its flights need, once)


def fly_scenario(task: Task) -> Mapping:
    """The cell's metrics, and the median control step (ms) beside them (a timing, not a metric)."""
    from ..scenarios import fly

    r = fly(task.scenario, task.cell.controller, task.cell.seed, through=task.through, model=task.model)
    return {**r.metrics, "step_median_ms": r.step_time_ms.get("median", math.nan)}


def fly_scenario_trajectory(task: Task) -> tuple[Mapping, Mapping]:
    from ..scenarios import fly

    r = fly(
        task.scenario, task.cell.controller, task.cell.seed, through=task.through, model=task.model, trajectory=True
    )
    return r.metrics, r.trajectory


def _load_suite(name: str):
    from ..scenarios import load_suite

    return load_suite(name)


def _suite_campaign(name: str) -> Mapping:
    from ..scenarios.suites import suite_campaign

    return suite_campaign(name)


def _airframe_toml(spec: str) -> str:
    from ..scenarios import plant_airframe

    return Path(plant_airframe(spec)).read_text()


def _controllers() -> tuple[str, ...]:
    from ..scenarios import controller_rows

    return tuple(controller_rows())


def _check_controller(spec: str):
    from ..scenarios.controllers import controller_setup

    return controller_setup(spec)


def scenario_side() -> FlightSide:
    return FlightSide(
        load_suite=_load_suite,
        name_of=lambda s: s.name,
        class_of=lambda s: s.scenario_class,
        airframe_of=lambda s: s.airframe,
        with_airframe=lambda s, a: s.with_airframe(a),
        airframe_toml=_airframe_toml,
        fly=fly_scenario,
        fly_trajectory=fly_scenario_trajectory,
        controllers=_controllers,
        seeded=lambda s: s.seeded,
        duration_of=lambda s: s.duration_s,
        check_controller=_check_controller,
        suite_campaign=_suite_campaign,
        baseline="lqr_fixed_span_jw",
    )
