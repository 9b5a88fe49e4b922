"""The cells of a campaign: every scenario x seed x airframe x controller, and the key each is stored under.

A cell's seed is the plant's seed (noise, turbulence, excitation) and nothing else, so the same seed
flown by two controllers is a paired comparison. The store key hashes everything that fixes the numbers
of a flight: the scenario's content (not only its name), the airframe, the controller, the seed, the way
it is flown and the model it gets; change any and the cell is flown again.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from morph_core.errors import MorphError

NOMINAL = "nominal"


class CampaignError(MorphError):
    """A campaign's request (suite, cells, store, engine) is unusable; the message says how to fix it."""


@dataclass(frozen=True)
class Cell:
    """One flight of a campaign; the row of ``cells.csv`` without its metrics."""

    scenario: str
    scenario_class: str
    seed: int
    airframe: str
    controller: str

    def pairing(self) -> tuple[str, int, str]:
        """What a paired comparison holds equal: the same scenario, seed and airframe."""
        return self.scenario, self.seed, self.airframe

    def label(self) -> str:
        return f"{self.scenario} seed {self.seed} {self.airframe} {self.controller}"


@dataclass(frozen=True)
class Task:
    """What a worker needs to fly a cell: the cell, its scenario object (as the flight function takes it),
    how it is flown and the learned model (None: the shipped one)."""

    cell: Cell
    scenario: Any
    through: str = "inprocess"
    model: Path | None = None
    key: str = ""


def fingerprint(obj) -> str:
    """SHA-256 of a canonical JSON of ``obj`` (dataclasses as dicts, paths and other leaves as strings)."""

    def plain(o):
        if dataclasses.is_dataclass(o) and not isinstance(o, type):
            return {f.name: plain(getattr(o, f.name)) for f in dataclasses.fields(o)}
        if isinstance(o, dict):
            return {str(k): plain(v) for k, v in sorted(o.items(), key=lambda kv: str(kv[0]))}
        if isinstance(o, (list, tuple)):
            return [plain(v) for v in o]
        if isinstance(o, float):
            return repr(o)  # exact, and NaN/inf are not JSON
        if o is None or isinstance(o, (bool, int, str)):
            return o
        return str(o)

    return hashlib.sha256(json.dumps(plain(obj), sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def cell_key(cell: Cell, scenario_fingerprint: str, through: str, model_digest: str) -> str:
    what = {
        "cell": dataclasses.asdict(cell),
        "scenario": scenario_fingerprint,
        "through": through,
        "model": model_digest,
    }
    return hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()[:32]


def parse_seeds(text: str) -> tuple[int, ...]:
    """ "20" (seeds 0..19), "5-9" (5..9 inclusive) or "1,4,7" -> seeds, each >= 0, none twice."""
    text = text.strip()
    try:
        if "," in text:
            seeds = tuple(int(s) for s in text.split(","))
        elif "-" in text[1:]:
            a, b = text.split("-", 1)
            seeds = tuple(range(int(a), int(b) + 1))
        else:
            seeds = tuple(range(int(text)))
    except ValueError:
        raise CampaignError(f"seeds {text!r}: give a count (20), a range (5-9) or a list (1,4,7)") from None
    if not seeds or min(seeds) < 0 or len(set(seeds)) != len(seeds) or len(seeds) > 100_000:
        raise CampaignError(f"seeds {text!r}: need 1 to 100000 distinct seeds >= 0")
    return seeds


SPREADS = ("scenario", "class")


def assign_seeds(scenarios, seeds, *, name_of, class_of, spread: str = "scenario") -> dict[str, tuple[int, ...]]:
    """Scenario name -> the seeds it is flown at.

    ``spread="scenario"``: every scenario every seed. ``spread="class"``: the seeds are the class's, spread
    over its scenarios: seed s flies the class's scenario number s mod n (n scenarios, in suite order), so
    a class of n scenarios and 20 seeds 0..19 has 20 paired seeds and each scenario 20 // n or one more.
    The rule reads the seed's value, not its place in the list: a seed flies the same scenario whatever
    other seeds are asked for, so a longer range reuses every stored cell of a shorter one."""
    if spread not in SPREADS:
        raise CampaignError(f"seeds are spread per {' or per '.join(SPREADS)}, got {spread!r}")
    if spread == "scenario":
        return {name_of(s): tuple(int(x) for x in seeds) for s in scenarios}
    members: dict[str, list[str]] = {}
    for s in scenarios:
        members.setdefault(class_of(s), []).append(name_of(s))
    out = {}
    for names in members.values():
        for i, name in enumerate(names):
            out[name] = tuple(int(x) for x in seeds if int(x) % len(names) == i)
    return out


def plan(
    scenarios,
    seeds,
    controllers,
    airframes=None,
    *,
    name_of,
    class_of,
    airframe_of,
    seeded=lambda scenario: True,
    spread: str = "scenario",
) -> list[Cell]:
    """Every cell, in a stable order (scenario, airframe, seed, controller).

    ``airframes``: fly every scenario on each of these; None: each scenario on its own airframe
    (``airframe_of``). ``name_of``/``class_of`` read a scenario's name and class. ``spread``: which
    scenarios a seed flies (:func:`assign_seeds`). A scenario that the seed cannot change (``seeded``
    false: no noise, no wind) is flown at its first seed only: more seeds would repeat its numbers and
    shrink its confidence intervals for nothing."""
    if not controllers:
        raise CampaignError("no controller to fly")
    if len(set(controllers)) != len(controllers):
        raise CampaignError(f"a controller is named twice: {', '.join(controllers)}")
    names = [name_of(s) for s in scenarios]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise CampaignError(f"two scenarios share the name {dup[0]!r}: a cell must name one scenario")
    if airframes is not None and len(set(airframes)) != len(airframes):
        raise CampaignError(f"an airframe is named twice: {', '.join(airframes)}")
    given = assign_seeds(scenarios, seeds, name_of=name_of, class_of=class_of, spread=spread)
    cells = []
    for s in scenarios:
        mine = given[name_of(s)]
        for airframe in airframes if airframes is not None else (airframe_of(s),):
            for seed in mine if seeded(s) else mine[:1]:
                for c in controllers:
                    cells.append(Cell(name_of(s), class_of(s), int(seed), str(airframe), c))
    return cells
