"""The data campaign's plan: sorties per span over altitude bands, legs over the airspeeds the file trims at.

A plan is data (``gcs_tools/learning/data/campaign.toml``, or a file of that shape given to
``morph-gcs collect --plan``): the minutes per span, the leg length, the airspeed range, the trim margins,
the excitation and the altitude bands with their share of a span's time. :func:`sorties` turns it, for one
span, the autopilot's airframe file and a seed, into the flights to make: one per band, each started at the
file's level trim of its first leg and flying legs of (airspeed, altitude) drawn uniformly over the band and
over the airspeeds at which the file trims with margin there (:func:`airspeed_range`). A band the file
cannot trim in at that span (a short wing high up) is left out, and the plan says so.

Why bands and not one flight per span: a climb of 4000 m at the 1-2 m/s the error clipping allows takes
over half an hour, while a sortie started at its band costs a SITL start (about a second).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as M

from morph_core.airframe import Airframe
from morph_core.errors import MorphError, TrimError
from morph_core.mission_item import MissionItem
from morph_core.quantities import quantity, read_toml
from morph_core.trim import TrimPoint, trim_level

DEFAULT_PLAN = Path(__file__).parent / "data" / "campaign.toml"
SPEED_STEP_M_S = 0.5  # resolution of the airspeed range search
_CAMPAIGN = (
    ("minutes_per_span", "min"),
    ("leg_s", "s"),
    ("speed_step_m_s", "m/s"),
    ("alt_step_m", "m"),
    ("climb_margin_m_s", "m/s"),
    ("airspeed_min_m_s", "m/s"),
    ("airspeed_max_m_s", "m/s"),
    ("trim_alpha_max_rad", "rad"),
    ("trim_throttle_max_pct", "%"),
)
_EXCITATION = (("elevator_rad", "rad"), ("throttle_pct", "%"), ("period_s", "s"))
_BAND = (("alt_min_m", "m"), ("alt_max_m", "m"), ("share", "-"))


class PlanError(MorphError):
    """A campaign plan file is missing, malformed or inconsistent."""


@dataclass(frozen=True)
class Band:
    name: str
    alt_min_m: float
    alt_max_m: float
    share: float  # of a span's flight time


@dataclass(frozen=True)
class Excitation:
    elevator_rad: float  # std of the random elevator offset (EXC_ELEV)
    throttle_pct: float  # std of the random throttle offset (EXC_THR)
    period_s: float  # each offset held this long (EXC_PERIOD)

    def params(self, seed: int) -> dict[str, float]:
        """The vehicle parameters of this excitation with seed ``seed``."""
        return {
            "EXC_ELEV": self.elevator_rad,
            "EXC_THR": self.throttle_pct,
            "EXC_PERIOD": self.period_s,
            "EXC_SEED": int(seed) % 1_000_001,
        }


@dataclass(frozen=True)
class CampaignPlan:
    minutes_per_span: float
    leg_s: float
    speed_step_m_s: float  # largest airspeed change between two legs
    alt_step_m: float  # largest altitude change between two legs
    climb_margin_m_s: float  # the altitude is held on legs slower than the range's lowest speed + this
    airspeed_min_m_s: float
    airspeed_max_m_s: float
    trim_alpha_max_rad: float
    trim_throttle_max_pct: float
    excitation: Excitation
    bands: tuple[Band, ...]
    source: str = ""

    def scaled(self, minutes_per_span: float) -> CampaignPlan:
        """The same plan with another length per span (the shares stay)."""
        if not (math.isfinite(minutes_per_span) and minutes_per_span > 0):
            raise PlanError(f"minutes per span must be positive, got {minutes_per_span}")
        return replace(self, minutes_per_span=float(minutes_per_span))

    def as_dict(self) -> dict:
        d = asdict(self)
        d.pop("source")
        return d

    @property
    def sha256(self) -> str:
        """Of everything that changes the flights (not where the plan was read from)."""
        return hashlib.sha256(json.dumps(self.as_dict(), sort_keys=True).encode()).hexdigest()


@dataclass(frozen=True)
class Sortie:
    """One flight of a span: its band, length, start (the file's trim of the first leg) and legs."""

    xi: float
    band: str
    index: int  # the band's position in the plan
    duration_s: float
    start: TrimPoint
    legs: tuple[tuple[float, float], ...]  # (airspeed m/s, altitude m), each held leg_s
    airspeed_range_m_s: tuple[float, float]

    def plant_args(self) -> list[str]:
        """``sitl-plant run`` options starting the plant at the sortie's trim with the span held."""
        s = self.start
        return [
            "--xi-fixed",
            f"{self.xi!r}",
            "--xi0",
            f"{self.xi!r}",
            "--airspeed",
            f"{s.airspeed_m_s!r}",
            "--alpha",
            f"{s.alpha_rad!r}",
            "--theta",
            f"{s.theta_rad!r}",
            "--q",
            "0",
            "--altitude",
            f"{s.alt_m!r}",
        ]


def load_plan(path: str | Path | None = None) -> CampaignPlan:
    """The shipped plan, or the file ``path``; PlanError naming the entry otherwise."""
    path = Path(path) if path is not None else DEFAULT_PLAN
    doc = read_toml(path, PlanError)
    c = {k: quantity(doc, "campaign", k, u, PlanError) for k, u in _CAMPAIGN}
    e = {k: quantity(doc, "excitation", k, u, PlanError) for k, u in _EXCITATION}
    raw = doc.get("band")
    if not isinstance(raw, list) or not raw:
        raise PlanError(f"{path}: a plan needs at least one [[band]]")
    bands = []
    for i, b in enumerate(raw):
        if not isinstance(b, dict) or not isinstance(b.get("name"), str) or not b["name"]:
            raise PlanError(f"{path}: band {i + 1} needs a name")
        values = {k: quantity({"band": b}, "band", k, u, PlanError) for k, u in _BAND}
        bands.append(Band(b["name"], **values))
    plan = CampaignPlan(**c, excitation=Excitation(**e), bands=tuple(bands), source=str(path))
    _validate(plan, path)
    return plan


def _validate(plan: CampaignPlan, path) -> None:
    where = str(path)
    if (
        plan.minutes_per_span <= 0
        or plan.leg_s <= 0
        or plan.speed_step_m_s <= 0
        or plan.alt_step_m <= 0
        or plan.climb_margin_m_s < 0
    ):
        raise PlanError(f"{where}: minutes_per_span, leg_s, speed_step_m_s and alt_step_m must be positive")
    if not 0 < plan.airspeed_min_m_s < plan.airspeed_max_m_s:
        raise PlanError(f"{where}: airspeeds must satisfy 0 < airspeed_min_m_s < airspeed_max_m_s")
    if not 0 < plan.trim_alpha_max_rad <= 0.35 or not 0 < plan.trim_throttle_max_pct <= 100:
        raise PlanError(f"{where}: trim_alpha_max_rad must be in (0, 0.35] rad and trim_throttle_max_pct in (0, 100]")
    ex = plan.excitation
    if ex.elevator_rad < 0 or ex.throttle_pct < 0 or ex.period_s <= 0:
        raise PlanError(f"{where}: excitation deviations must be >= 0 and its period positive")
    names = [b.name for b in plan.bands]
    if len(set(names)) != len(names):
        raise PlanError(f"{where}: band names must differ, got {names}")
    for b in plan.bands:
        if not 0 < b.alt_min_m < b.alt_max_m <= 11000 or not 0 < b.share <= 1:
            raise PlanError(
                f"{where}: band {b.name!r} needs 0 < alt_min_m < alt_max_m <= 11000 m and a share in (0, 1]"
            )
    total = sum(b.share for b in plan.bands)
    if not math.isclose(total, 1.0, abs_tol=1e-6):
        raise PlanError(f"{where}: the bands' shares must add up to 1, they add up to {total:g}")


def _trims_with_margin(plan: CampaignPlan, af: Airframe, v: float, h: float, xi: float) -> bool:
    try:
        t = trim_level(af, v, h, xi)
    except TrimError:
        return False
    return abs(t.alpha_rad) <= plan.trim_alpha_max_rad and t.throttle_pct <= plan.trim_throttle_max_pct


def airspeed_range(plan: CampaignPlan, af: Airframe, xi: float, band: Band) -> tuple[float, float] | None:
    """The airspeeds (lowest, highest) at which ``af`` trims with the plan's margins at both ends of the
    band (on a grid of SPEED_STEP_M_S), or None when there are fewer than two such speeds."""
    speeds = np.arange(plan.airspeed_min_m_s, plan.airspeed_max_m_s + 1e-9, SPEED_STEP_M_S)
    ok = [
        float(v)
        for v in speeds
        if all(_trims_with_margin(plan, af, float(v), h, xi) for h in (band.alt_min_m, band.alt_max_m))
    ]
    if len(ok) < 2:
        return None
    return ok[0], ok[-1]


def sorties(
    plan: CampaignPlan, af: Airframe, xi: float, seed: int, span_index: int = 0
) -> tuple[list[Sortie], list[str]]:
    """(the sorties of span ``xi``, one line per band left out and why). Deterministic in
    (plan, airframe, xi, seed, span_index)."""
    out, skipped = [], []
    for j, band in enumerate(plan.bands):
        rng = np.random.default_rng([int(seed), int(span_index), j, 0x706C616E])
        span_v = airspeed_range(plan, af, xi, band)
        if span_v is None:
            skipped.append(
                f"span {xi:g}, band {band.name}: the file trims nowhere in "
                f"{plan.airspeed_min_m_s:g}..{plan.airspeed_max_m_s:g} m/s with alpha <= "
                f"{plan.trim_alpha_max_rad:g} rad and throttle <= {plan.trim_throttle_max_pct:g} % there"
            )
            continue
        duration = plan.minutes_per_span * 60.0 * band.share
        legs = _sweep(plan, span_v, band, int(math.ceil(duration / plan.leg_s)), rng)
        start = trim_level(af, legs[0][0], legs[0][1], xi)
        out.append(Sortie(float(xi), band.name, j, duration, start, legs, span_v))
    return out, skipped


def _sweep(plan: CampaignPlan, span_v: tuple[float, float], band: Band, n_legs: int, rng) -> tuple:
    """``n_legs`` legs (the ones the sortie's time holds) sweeping the airspeed range from a random end to
    the other and back (so the sortie's last legs fly again speeds its first ones flew: a held-out end of a
    flight is not an extrapolation) in equal steps, none larger than ``plan.speed_step_m_s`` (the campaign's
    LQR flies a model that may be tens of per cent off, and a large step can take it into a stall it cannot
    fly out of); the altitude a random walk of steps of at most ``plan.alt_step_m`` reflected inside the
    band, held on the legs within ``plan.climb_margin_m_s`` of the slowest speed."""
    lo, hi = span_v
    step = min(plan.speed_step_m_s, 2.0 * (hi - lo) / max(n_legs - 1, 1))
    n_legs += 1  # one more than the flight lasts: the mission never runs out
    n_grid = int(math.floor((hi - lo) / step + 1e-9)) + 1
    grid = lo + step * np.arange(n_grid)
    cycle = np.concatenate([grid, grid[-2:0:-1]]) if n_grid > 2 else grid
    if rng.random() < 0.5:
        cycle = np.concatenate([cycle[n_grid - 1 :], cycle[: n_grid - 1]])  # start at the fast end
    h = float(rng.uniform(band.alt_min_m, band.alt_max_m))
    legs = []
    for k in range(n_legs):
        v = float(cycle[k % len(cycle)])
        nxt = float(cycle[(k + 1) % len(cycle)])
        legs.append((round(v, 2), round(h, 1)))
        if min(v, nxt) < lo + plan.climb_margin_m_s:
            continue  # near the slowest speed a climb costs airspeed the aircraft does not have
        h += float(rng.uniform(-plan.alt_step_m, plan.alt_step_m))
        if h > band.alt_max_m:
            h = 2 * band.alt_max_m - h
        if h < band.alt_min_m:
            h = 2 * band.alt_min_m - h
        h = min(max(h, band.alt_min_m), band.alt_max_m)
    return tuple(legs)


def mission(sortie: Sortie, leg_s: float) -> list[MissionItem]:
    """Item 0 (home), then per leg: the airspeed, the altitude and a hold of ``leg_s``."""
    items = [MissionItem(0, M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_NAV_WAYPOINT, z=sortie.start.alt_m)]
    for v, h in sortie.legs:
        n = len(items)
        items += [
            MissionItem(n, M.MAV_FRAME_MISSION, M.MAV_CMD_DO_CHANGE_SPEED, param1=0, param2=v, param3=-1),
            MissionItem(n + 1, M.MAV_FRAME_GLOBAL_INT, M.MAV_CMD_NAV_WAYPOINT, param1=0.0, z=h),
            MissionItem(n + 2, M.MAV_FRAME_MISSION, M.MAV_CMD_NAV_LOITER_TIME, param1=leg_s),
        ]
    return items
