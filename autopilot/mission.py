"""Missions on the straight track of the longitudinal model.

The aircraft flies along the home heading, so a mission is a sequence of
airspeed and altitude targets:

- NAV_WAYPOINT: its altitude is the target. It is reached once the
  along-track position has passed the waypoint's projection on the track
  (no position: passed at once) and the altitude is within WP_ALT_ACCEPT,
  or once its hold time (param1, s) has run out after passing.
- DO_CHANGE_SPEED: the airspeed target (param2, m/s; -1 keeps it).
- NAV_LOITER_TIME: hold the current targets for param1 seconds.
- Item 0 is home, as ArduPilot keeps it; the mission runs from item 1.
Other commands are skipped with a warning.

The targets a mission sets are checked when it is uploaded
(:func:`item_problem`, the limits of :class:`TargetLimits`), as ArduPilot
checks the items it is sent: an upload with a target the vehicle would refuse
in flight is refused whole with the matching MISSION_ACK error. The same
check refuses a target in flight (:func:`target_problem`).
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import asdict, dataclass
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from morph_core.atomic import after_saved, remove_stale_temps, write_atomic
from morph_core.geo import EARTH_RADIUS_M
from morph_core.mission_item import GLOBAL_FRAMES, RELATIVE_ALT_FRAMES, MissionItem

log = logging.getLogger("autopilot.mission")

MAX_ITEMS = 500
NAV_WAYPOINT = mavlink.MAV_CMD_NAV_WAYPOINT
NAV_LOITER_TIME = mavlink.MAV_CMD_NAV_LOITER_TIME
DO_CHANGE_SPEED = mavlink.MAV_CMD_DO_CHANGE_SPEED
SUPPORTED = {NAV_WAYPOINT, NAV_LOITER_TIME, DO_CHANGE_SPEED}


@dataclass(frozen=True)
class Home:
    lat_deg: float
    lon_deg: float
    alt_m: float
    heading_rad: float

    def along_track_m(self, lat_deg: float, lon_deg: float) -> float:
        """Projection of a point on the track through home along the heading (flat earth)."""
        north = math.radians(lat_deg - self.lat_deg) * EARTH_RADIUS_M
        east = math.radians(lon_deg - self.lon_deg) * EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg))
        return north * math.cos(self.heading_rad) + east * math.sin(self.heading_rad)


@dataclass(frozen=True)
class TargetLimits:
    """The airspeed (m/s) and altitude (m AMSL) targets the vehicle accepts: AIRSPEED_MIN..MAX, ALT_MIN..MAX."""

    airspeed_min_m_s: float
    airspeed_max_m_s: float
    alt_min_m: float
    alt_max_m: float

    @classmethod
    def from_params(cls, params) -> TargetLimits:
        g = params.get
        return cls(g("AIRSPEED_MIN"), g("AIRSPEED_MAX"), g("ALT_MIN"), g("ALT_MAX"))


def airspeed_problem(airspeed_m_s: float, limits: TargetLimits) -> str | None:
    if math.isfinite(airspeed_m_s) and limits.airspeed_min_m_s <= airspeed_m_s <= limits.airspeed_max_m_s:
        return None
    return (
        f"airspeed {airspeed_m_s:g} m/s outside AIRSPEED_MIN..AIRSPEED_MAX "
        f"({limits.airspeed_min_m_s:g}..{limits.airspeed_max_m_s:g} m/s)"
    )


def altitude_problem(alt_m: float, limits: TargetLimits) -> str | None:
    if math.isfinite(alt_m) and limits.alt_min_m <= alt_m <= limits.alt_max_m:
        return None
    return f"altitude {alt_m:g} m outside ALT_MIN..ALT_MAX ({limits.alt_min_m:g}..{limits.alt_max_m:g} m)"


def target_problem(airspeed_m_s: float, alt_m: float, limits: TargetLimits) -> str | None:
    """Why the vehicle refuses this airspeed and altitude target (None: it accepts it)."""
    return airspeed_problem(airspeed_m_s, limits) or altitude_problem(alt_m, limits)


def item_altitude_m(item: MissionItem, home_alt_m: float | None) -> float | None:
    """A waypoint's altitude target (m AMSL); None for a relative one while home is unknown."""
    if item.frame in RELATIVE_ALT_FRAMES:
        return None if home_alt_m is None else item.z + home_alt_m
    return item.z


def item_problem(item: MissionItem, limits: TargetLimits, home_alt_m: float | None) -> tuple[int, str] | None:
    """(MAV_MISSION_RESULT, reason) for an item whose target the vehicle would refuse, else None.

    Item 0 is home, not a target. DO_CHANGE_SPEED's param2 (m/s; -1, 0 or NaN keep the speed) must
    be within the airspeed limits (MAV_MISSION_INVALID_PARAM2); NAV_WAYPOINT's altitude within the
    altitude limits (MAV_MISSION_INVALID_PARAM7), a relative one counted from ``home_alt_m`` (the
    home, or where the vehicle is before arming sets it; None: checked in flight only)."""
    if item.seq == 0:
        return None
    if item.command == DO_CHANGE_SPEED and math.isfinite(item.param2) and item.param2 > 0:
        why = airspeed_problem(item.param2, limits)
        if why:
            return mavlink.MAV_MISSION_INVALID_PARAM2, why
    elif item.command == NAV_WAYPOINT:
        alt = item_altitude_m(item, home_alt_m)
        why = altitude_problem(alt, limits) if alt is not None else None
        if why:
            where = f" ({item.z:g} m above home)" if item.frame in RELATIVE_ALT_FRAMES else ""
            return mavlink.MAV_MISSION_INVALID_PARAM7, why + where
    return None


class MissionStore:
    """The stored mission (item 0 = home), persisted atomically as JSON."""

    def __init__(self, path: str | Path | None, writer=None):
        self.writer = writer  # a BackgroundWriter: persist off the caller's thread
        self.path = Path(path) if path is not None else None
        self.items: list[MissionItem] = []
        if self.path is not None:
            remove_stale_temps(self.path)  # left by a writer killed mid-write
        if self.path is not None and self.path.exists():
            try:
                self.items = [MissionItem(**d) for d in json.loads(self.path.read_text())]
            except (OSError, ValueError, TypeError) as exc:
                log.warning("mission file %s unreadable (%s): starting empty", self.path, exc)

    def replace(self, items: list[MissionItem], on_saved=None) -> None:
        """Store ``items`` (renumbered from 0).

        Without ``on_saved`` they are the mission at once (and persisted after). With it, they become
        the mission only once on disk, and ``on_saved(error)`` is called then (error None), or with
        the reason when the file could not be written (the mission is then unchanged): the caller
        acknowledges only what a restart will keep."""
        items = [it.renumbered(i) for i, it in enumerate(items)]
        if self.path is None:
            self.items = items
            if on_saved is not None:
                on_saved(None)
            return
        data = json.dumps([asdict(it) for it in items]).encode()
        if on_saved is None:
            if self.writer is not None:
                self.writer.submit(self.path, data)
            else:
                write_atomic(self.path, data)
            self.items = items
            return

        def saved(error: str | None) -> None:
            if error is None:
                self.items = items
            on_saved(error)

        if self.writer is None:
            try:
                write_atomic(self.path, data)
            except OSError as exc:
                saved(exc.strerror or str(exc))
                return
            saved(None)
        else:
            self.writer.submit(self.path, data)
            after_saved(self, saved)


@dataclass
class Targets:
    airspeed_m_s: float
    alt_m: float


class MissionRunner:
    """Walks the mission items, turning them into targets and reached events."""

    def __init__(
        self, items: list[MissionItem], home: Home, start_targets: Targets, alt_accept_m: float, first: int = 1
    ):
        self.items = items
        self.home = home
        self.targets = Targets(start_targets.airspeed_m_s, start_targets.alt_m)
        self.alt_accept_m = alt_accept_m
        self.current = max(1, first) if len(items) > 1 else len(items)
        self.reached: list[tuple[int, float]] = []  # (seq, time_s)
        self.skipped: list[int] = []
        self._entered_s: float | None = None
        self._passed_s: float | None = None
        self.finished = self.current >= len(items)
        self.announced = False  # "mission complete" told once

    def item_altitude_m(self, item: MissionItem) -> float:
        alt_m = item_altitude_m(item, self.home.alt_m)
        assert alt_m is not None  # None only without a home altitude
        return alt_m

    def update(self, t_s: float, alt_m: float, lat_deg: float, lon_deg: float) -> list[int]:
        """Advance through the items; returns the seqs reached in this call."""
        events = []
        while not self.finished:
            item = self.items[self.current]
            if self._entered_s is None:
                self._entered_s = t_s
                self._passed_s = None
                self._enter(item)
            if not self._done(item, t_s, alt_m, lat_deg, lon_deg):
                break
            if item.command in SUPPORTED:
                events.append(item.seq)
                self.reached.append((item.seq, t_s))
            self.current += 1
            self._entered_s = None
            self.finished = self.current >= len(self.items)
        return events

    def _enter(self, item: MissionItem) -> None:
        if item.command == NAV_WAYPOINT and math.isfinite(item.z):
            self.targets.alt_m = self.item_altitude_m(item)
        elif item.command == DO_CHANGE_SPEED and math.isfinite(item.param2) and item.param2 > 0:
            self.targets.airspeed_m_s = item.param2
        elif item.command not in SUPPORTED:
            log.warning("mission item %d: command %d not supported, skipped", item.seq, item.command)
            self.skipped.append(item.seq)

    def _done(self, item: MissionItem, t_s: float, alt_m: float, lat_deg: float, lon_deg: float) -> bool:
        if item.command == NAV_LOITER_TIME:
            hold = item.param1 if math.isfinite(item.param1) else 0.0
            assert self._entered_s is not None  # update() enters the item before asking
            return t_s - self._entered_s >= hold
        if item.command != NAV_WAYPOINT:
            return True
        if self._passed_s is None:
            has_position = item.frame in GLOBAL_FRAMES and (item.x != 0 or item.y != 0)
            if has_position and self.home.along_track_m(lat_deg, lon_deg) < self.home.along_track_m(
                item.lat_deg, item.lon_deg
            ):
                return False
            self._passed_s = t_s
        if abs(alt_m - self.targets.alt_m) <= self.alt_accept_m:
            return True
        hold = item.param1 if math.isfinite(item.param1) else 0.0
        return hold > 0 and t_s - self._passed_s >= hold
