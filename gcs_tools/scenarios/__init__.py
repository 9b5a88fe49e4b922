"""Scenarios as data, one flight of one scenario, one metric extractor (docs/scenarios.md, docs/metrics.md).

    from gcs_tools.scenarios import load_suite, fly
    for scenario in load_suite("quick"):
        r = fly(scenario, "csdre_manifold", seed=0)            # in process; through="mavlink" for the SITL
        print(scenario.name, r.metrics["J"], r.metrics["failed"], r.metrics["failure_reason"])

The names below are imported on first use, so ``morph-gcs`` does not pay for them at start.
"""

from __future__ import annotations

from importlib import import_module

_WHERE = {
    "plant_airframe": "airframes",
    "CONTROLLER_ROWS": "controllers",
    "controller_rows": "controllers",
    "FlightResult": "flight",
    "fly": "flight",
    "mission_items": "flight",
    "METRIC_KEYS": "metrics",
    "extract": "metrics",
    "Scenario": "scenario",
    "ScenarioError": "scenario",
    "TargetStep": "scenario",
    "WindSpec": "scenario",
    "load_scenario": "suites",
    "load_suite": "suites",
    "shipped_scenarios": "suites",
    "shipped_suites": "suites",
}
__all__ = sorted(_WHERE)


def __getattr__(name: str):
    if name in _WHERE:
        return getattr(import_module(f".{_WHERE[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
