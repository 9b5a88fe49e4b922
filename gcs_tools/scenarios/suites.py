"""Shipped scenarios and suites, found by name, and folders of scenario files.

A suite file (``suites/NAME.toml``) lists shipped scenario names::

    description = "..."
    scenarios = ["paper", "speed-step-30-50", ...]

It may say what its campaign flies by default (:func:`suite_campaign`): ``seeds_per_class = 20``, 20
paired seeds per class spread over the class's scenarios (seed s flies the class's scenario s mod n)
instead of 20 seeds per scenario, and ``controllers = [...]``, the controller rows. A folder given to
:func:`load_suite` is a suite of every ``*.toml`` in it, with the campaign's defaults.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from morph_core.quantities import read_toml

from .scenario import Scenario, ScenarioError, read_scenario_file

MAX_SUITE = 10_000


def _shipped(folder: str) -> Path:
    return Path(str(resources.files(__package__).joinpath(folder)))


def shipped_scenarios() -> tuple[str, ...]:
    """Names of the scenarios shipped in ``gcs_tools/scenarios/data``."""
    return tuple(sorted(p.stem for p in _shipped("data").glob("*.toml")))


def shipped_suites() -> tuple[str, ...]:
    return tuple(sorted(p.stem for p in _shipped("suites").glob("*.toml")))


def _is_path(text: str) -> bool:
    return text.endswith(".toml") or "/" in text or "\\" in text or text.startswith(".")


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A shipped scenario by name, or a scenario file."""
    text = str(name_or_path)
    if isinstance(name_or_path, Path) or _is_path(text):
        return read_scenario_file(name_or_path)
    path = _shipped("data") / f"{text}.toml"
    if not path.is_file():
        raise ScenarioError(
            f"no shipped scenario {text!r}; shipped: {', '.join(shipped_scenarios())} (or give a .toml file)"
        )
    return read_scenario_file(path)


def load_suite(name_or_dir: str | Path) -> tuple[Scenario, ...]:
    """A shipped suite (``quick``, ``full``) or a folder of scenario files, in a stable order."""
    text = str(name_or_dir)
    if isinstance(name_or_dir, Path) or _is_path(text) or Path(text).is_dir():
        folder = Path(name_or_dir)
        if not folder.is_dir():
            raise ScenarioError(f"{folder} is not a folder of scenario files")
        files = sorted(folder.glob("*.toml"))[: MAX_SUITE + 1]
        if not files:
            raise ScenarioError(f"{folder} holds no *.toml scenario files")
        if len(files) > MAX_SUITE:
            raise ScenarioError(f"{folder}: more than {MAX_SUITE} scenario files")
        return _unique(str(folder), tuple(read_scenario_file(p) for p in files))
    path = _shipped("suites") / f"{text}.toml"
    if not path.is_file():
        raise ScenarioError(
            f"no shipped suite {text!r}; shipped: {', '.join(shipped_suites())} (or give a folder of scenario files)"
        )
    doc = read_toml(path, ScenarioError)
    names = doc.get("scenarios")
    if not isinstance(names, list) or not names or not all(isinstance(n, str) for n in names):
        raise ScenarioError(f"{path}: scenarios must be a non-empty list of shipped scenario names")
    return _unique(str(path), tuple(load_scenario(n) for n in names))


def suite_campaign(name_or_dir: str | Path) -> dict:
    """What a shipped suite says of its campaign: ``seeds_per_class`` (None: seeds per scenario) and
    ``controllers`` (None: every row); both None for a folder of scenario files."""
    text = str(name_or_dir)
    path = _shipped("suites") / f"{text}.toml"
    out: dict = {"seeds_per_class": None, "controllers": None}
    if isinstance(name_or_dir, Path) or _is_path(text) or Path(text).is_dir() or not path.is_file():
        return out
    doc = read_toml(path, ScenarioError)
    n = doc.get("seeds_per_class")
    if n is not None:
        if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= 100_000:
            raise ScenarioError(f"{path}: seeds_per_class must be a whole number from 1 to 100000, got {n!r}")
        out["seeds_per_class"] = n
    c = doc.get("controllers")
    if c is not None:
        if not isinstance(c, list) or not c or not all(isinstance(x, str) for x in c) or len(set(c)) != len(c):
            raise ScenarioError(f"{path}: controllers must be a non-empty list of distinct controller rows")
        out["controllers"] = tuple(c)
    return out


def _unique(where: str, scenarios: tuple[Scenario, ...]) -> tuple[Scenario, ...]:
    seen: dict[str, str] = {}
    for s in scenarios:
        if s.name in seen:
            raise ScenarioError(
                f"{where}: two scenarios are named {s.name!r} ({seen[s.name]} and {s.source}); cells are keyed by name"
            )
        seen[s.name] = s.source
    return scenarios
