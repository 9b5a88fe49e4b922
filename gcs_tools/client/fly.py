"""Fly a mission from a ground station: upload, AUTO, arm, wait for every item, summarize.

The wait is never silent and never longer than it has to be: a progress line
every ``progress_s`` of wall time, and :class:`MissionWatch` ends it with one
reason as soon as the flight cannot complete (the vehicle did not start, left
AUTO, disarmed, stopped its clock, went quiet or was lost, skipped the
mission's start, reported it complete with items missing, refused a target,
had its mission cleared or replaced by someone else, or spent too long on
one item).

A lost datagram is not an event: an item heard reached without its clocks,
or one the vehicle is past without having been heard reached, is asked for
(:meth:`GcsClient.reached_again`); only the vehicle's own "not reached" makes
a skip or a miss.

Clocks, each named where it is printed:

- **flight time**: the vehicle's clock (``time_boot_ms``) since this flight
  began: the arming, or, on a vehicle already armed, the moment ``fly`` took
  it over. Simulated seconds while the plant steps.
- **truth time**: the plant's simulated time, the truth log's ``time_s``
  (the vehicle sends it with each event as ``SIM_TIME_S``): where plots put
  the marks of the items reached.
- **wall**: the ground station's own clock, for timeouts only.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as M

from morph_core.gcs_wire import MODE_NAMES, MODES
from morph_core.mission_item import RELATIVE_ALT_FRAMES, MissionItem
from morph_core.wire_units import mm_to_m

from .gcs_client import GcsClient, GcsError, GcsFailed, GcsRefused, Reached, command_name

NAV_ITEMS = {M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_TIME, M.MAV_CMD_DO_CHANGE_SPEED}
ARMED = M.MAV_MODE_FLAG_SAFETY_ARMED
STALL_S = 15.0  # wall seconds without news (or with the vehicle's clock standing still)
ITEM_TIMEOUT_S = 300.0  # simulated seconds on one item (plus its own hold time)
PROGRESS_S = 10.0  # wall seconds between progress lines


REFUSED_TEXT = "mission target refused"  # the vehicle's STATUSTEXT when a target cannot be flown
CLEARED_TEXT = "Mission cleared"  # ... when its mission was cleared while flown


@dataclass
class FlightSummary:
    # seq, command, flight_time_s (vehicle clock since this flight began), truth_time_s (the plant's, or None)
    reached: list[dict] = field(default_factory=list)
    missing: list[int] = field(default_factory=list)
    final: dict = field(default_factory=dict)
    failure: str | None = None  # why the wait ended early (None: it did not)
    flight_epoch_s: float | None = None  # the vehicle's clock (s) when this flight began

    def as_dict(self) -> dict:
        return {
            "reached": self.reached,
            "missing": self.missing,
            "final": self.final,
            "failure": self.failure,
            "flight_epoch_s": self.flight_epoch_s,
            "clocks": {
                "flight_time_s": "the vehicle's clock (time_boot_ms) since this flight began",
                "truth_time_s": "the plant's simulated time: the truth log's time_s",
            },
        }


class FlightInterrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`fly_mission`; ``summary`` holds the flight so far (the vehicle flies on)."""

    def __init__(self, summary: FlightSummary, where: str):
        super().__init__(where)
        self.summary, self.where = summary, where


def final_targets(items: list[MissionItem], home_alt_m: float | None) -> tuple[float | None, float | None]:
    """The airspeed and altitude the mission ends on (None where it sets none, or a relative one without home)."""
    v = h = None
    for it in items[1:]:
        if it.command == M.MAV_CMD_DO_CHANGE_SPEED and math.isfinite(it.param2) and it.param2 > 0:
            v = it.param2
        elif it.command == M.MAV_CMD_NAV_WAYPOINT:
            relative = it.frame in RELATIVE_ALT_FRAMES
            h = it.z if not relative else None if home_alt_m is None else it.z + home_alt_m
    return v, h


class MissionWatch:
    """Whether a mission flight is still going somewhere, from the vehicle's messages.

    ``feed`` every message received after arming, ``reached`` every item
    reached; ``failure()`` is None while the flight can still complete, else
    one line saying why it cannot. ``clock`` is the wall clock (monotonic);
    the vehicle's own clock comes from its messages: ``flight_time`` turns a
    ``time_boot_ms`` into the flight time (s since this flight began).
    """

    def __init__(
        self,
        items: list[MissionItem],
        expected: list[int],
        *,
        stall_s: float = STALL_S,
        item_timeout_s: float = ITEM_TIMEOUT_S,
        clock=time.monotonic,
        flight_time=lambda time_boot_ms: time_boot_ms / 1000.0,
    ):
        self.flight_time = flight_time
        self.items = {it.seq: it for it in items}
        self.count = len(items)
        self.expected = list(expected)
        self.stall_s, self.item_timeout_s, self.clock = stall_s, item_timeout_s, clock
        now = clock()
        self.since = now  # when the watch began (arming)
        self.heard = now  # last message of any kind
        self.started = False  # seen armed in AUTO
        self.armed: bool | None = None
        self.mode: int | None = None
        self.vehicle_s: float | None = None
        self.clock_moved = now  # wall time the vehicle's clock last advanced
        self.current: int | None = None
        self.state: int | None = None
        self.airspeed_m_s: float | None = None
        self.alt_m: float | None = None
        self.last_text = ""
        self.done: set[int] = set()  # reached, with the vehicle time it happened
        self.announced: set[int] = set()  # MISSION_ITEM_REACHED seen (its clocks may still be on the way)
        self._first_current: int | None = None  # the first MISSION_CURRENT's item since the start
        self._complete_at_first = False  # ... said the mission was complete
        self.item_since_s: float | None = None  # vehicle time the current item began
        self._wrong_count = 0  # MISSION_CURRENTs in a row with another mission's size
        self._failure: str | None = None
        # what the vehicle said about the mission it flew (a target refused, the mission cleared): a failure
        # even when every item was reached after it (the vehicle skips a target it refuses)
        self.said_failure: str | None = None
        self.texts_read = 0  # how many of the client's texts were read (fly_mission: from the upload's end)

    # --- input -------------------------------------------------------------------------
    def feed(self, msg) -> None:
        now = self.clock()
        self.heard = now
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            self.armed, self.mode = bool(msg.base_mode & ARMED), msg.custom_mode
            if self.armed and self.mode == MODES["AUTO"]:
                self.started = True
            elif self.started and self._failure is None:
                self._failure = (
                    f"the vehicle disarmed{self._said()}"
                    if not self.armed
                    else f"the vehicle left AUTO for {MODE_NAMES.get(self.mode, self.mode)}{self._said()}"
                )
        elif kind in ("ATTITUDE", "SYSTEM_TIME"):
            t = self.flight_time(msg.time_boot_ms)
            if self.vehicle_s is None or t > self.vehicle_s:
                self.vehicle_s, self.clock_moved = t, now
                if self.item_since_s is None:
                    self.item_since_s = t
        elif kind == "MISSION_CURRENT":
            self._on_current(msg)
        elif kind == "VFR_HUD":
            self.airspeed_m_s, self.alt_m = msg.airspeed, msg.alt
        elif kind == "STATUSTEXT" and not getattr(msg, "id", 0):  # a text in one piece (else: said())
            self.said(msg.text)
        elif kind == "MISSION_ITEM_REACHED":
            self.announced.add(msg.seq)

    def read_texts(self, texts: list[str]) -> None:
        """The client's whole texts (``GcsClient.statustexts``) from ``texts_read`` on, each once."""
        for text in texts[self.texts_read :]:
            self.said(text)
        self.texts_read = max(self.texts_read, len(texts))

    def said(self, text: str) -> None:
        """A whole STATUSTEXT of the vehicle (chunks put together)."""
        self.last_text = text
        if self.said_failure is None and text.startswith(REFUSED_TEXT):
            self.said_failure = f"the vehicle refused a target of the mission: {text}"
        elif self.said_failure is None and text.startswith(CLEARED_TEXT):
            self.said_failure = (
                "the vehicle's mission was cleared during the flight (not by this fly: another "
                f"ground station on its link?): {text!r}"
            )
        if self._failure is None:
            self._failure = self.said_failure

    def _on_current(self, msg) -> None:
        if msg.seq != self.current and self.vehicle_s is not None:
            self.item_since_s = self.vehicle_s
        self.current, self.state = msg.seq, getattr(msg, "mission_state", None)
        total = getattr(msg, "total", 0xFFFF)
        # twice in a row: one late MISSION_CURRENT from before the upload is not a replaced mission
        self._wrong_count = self._wrong_count + 1 if total not in (0xFFFF, self.count) else 0
        if self._wrong_count >= 2 and self._failure is None:
            self._failure = (
                f"the vehicle's mission was replaced during the flight: it holds {total} items, this "
                f"flight uploaded {self.count} (another ground station on its link?)"
            )
        if not self.started or self._failure is not None:
            return
        if self._first_current is None:
            self._first_current = msg.seq
            self._complete_at_first = self.state == M.MISSION_STATE_COMPLETE

    def doubted(self) -> list[int]:
        """Items the vehicle is past (its MISSION_CURRENT is beyond them or says the mission is complete,
        or a later item was heard reached) that were not heard reached: a skip, or a MISSION_ITEM_REACHED
        the link lost. Only the vehicle can tell which (:meth:`GcsClient.reached_again`); then
        :meth:`reached` or :meth:`not_reached`."""
        if self._failure is not None:
            return []
        heard = self.done | self.announced
        flying = self._first_current is not None and self.current is not None  # since the start
        complete = flying and self.state == M.MISSION_STATE_COMPLETE
        past = max(heard, default=0)
        if flying and self.current is not None:
            past = max(past, self.current)
        return [s for s in self.expected if s not in heard and (complete or s < past)]

    def not_reached(self, seqs: list[int]) -> None:
        """The vehicle says its mission's current run has not reached ``seqs``, which it is past."""
        if self._failure is not None or not seqs:
            return
        if self.state == M.MISSION_STATE_COMPLETE:
            self._failure = f"the vehicle reports the mission complete, but items {seqs} were not reached" + (
                " (it did not restart the mission)" if self._complete_at_first else ""
            )
        elif self._first_current is not None and seqs[0] == self.expected[0] and seqs[-1] < self._first_current:
            self._failure = (
                f"the vehicle began the mission at item {self._first_current}, not item {self.expected[0]}: "
                f"items {seqs} will not be flown"
            )
        else:
            self._failure = f"the vehicle went on to item {self.current} without reaching items {seqs}"

    def unanswered(self, seqs: list[int], why: str) -> None:
        """The vehicle is past ``seqs``, their MISSION_ITEM_REACHED were not heard, and asking failed."""
        if self._failure is None and seqs:
            where = "the mission complete" if self.state == M.MISSION_STATE_COMPLETE else f"at item {self.current}"
            self._failure = (
                f"the vehicle is {where}, but no MISSION_ITEM_REACHED was heard for items {seqs}, and asking "
                f"it whether it reached them failed: {why}"
            )

    def announced_meanwhile(self, seqs) -> None:
        """MISSION_ITEM_REACHEDs the client took in while it waited on something else (feed saw none of them)."""
        self.announced.update(seqs)

    def reached(self, seq: int, vehicle_s: float | None) -> None:
        self.done.add(seq)
        self.announced.add(seq)
        if vehicle_s is not None:
            self.item_since_s = vehicle_s

    # --- verdicts --------------------------------------------------------------------------
    def missing(self) -> list[int]:
        return [s for s in self.expected if s not in self.done]

    def _said(self) -> str:
        return f" (last message: {self.last_text!r})" if self.last_text else ""

    def _item_text(self) -> str:
        it = self.items.get(self.current) if self.current is not None else None
        return f"item {self.current}" + (f" ({command_name(it.command)})" if it is not None else "")

    def failure(self) -> str | None:
        if self._failure is not None:
            return self._failure
        now = self.clock()
        if now - self.heard >= self.stall_s:
            return f"nothing heard from the vehicle for {self.stall_s:g} s"
        if not self.started:
            if now - self.since >= self.stall_s:
                mode = MODE_NAMES.get(self.mode, self.mode) if self.mode is not None else "unknown"
                return (
                    f"the vehicle did not fly the mission: not armed in AUTO {self.stall_s:g} s after arming "
                    f"(mode {mode}, {'armed' if self.armed else 'disarmed'}){self._said()}"
                )
            return None
        if now - self.clock_moved >= self.stall_s:
            return (
                f"the vehicle's clock has stood still for {self.stall_s:g} s: the plant is not stepping{self._said()}"
            )
        if self.vehicle_s is not None and self.item_since_s is not None and self.current is not None:
            it = self.items.get(self.current)
            hold = (
                it.param1
                if it is not None
                and it.command in (M.MAV_CMD_NAV_LOITER_TIME, M.MAV_CMD_NAV_WAYPOINT)
                and math.isfinite(it.param1)
                and it.param1 > 0
                else 0.0
            )
            spent = self.vehicle_s - self.item_since_s
            if self.current in self.missing() and spent > self.item_timeout_s + hold:
                return (
                    f"{self._item_text()} not reached after {spent:.0f} s of flight time on it ("
                    f"{self._where()}){self._said()}"
                )
        return None

    def _where(self) -> str:
        parts: list[str] = []
        if self.airspeed_m_s is not None:
            parts.append(f"V {self.airspeed_m_s:.1f} m/s")
        if self.alt_m is not None:
            parts.append(f"h {self.alt_m:.1f} m")
        return ", ".join(parts) or "no telemetry"

    def progress_line(self) -> str:
        t = f"flight time {self.vehicle_s:.1f} s" if self.vehicle_s is not None else "vehicle clock not heard"
        doing = f"flying {self._item_text()}" if self.current is not None else "waiting for the mission to start"
        return f"{doing}: {t}, {self._where()}; {len(self.done)} of {len(self.expected)} items reached"


def fly_mission(
    g: GcsClient,
    items: list[MissionItem],
    timeout_s: float = 600.0,
    log=print,
    *,
    progress_s: float = PROGRESS_S,
    stall_s: float = STALL_S,
    item_timeout_s: float = ITEM_TIMEOUT_S,
) -> FlightSummary:
    """Upload, make item 1 current, AUTO, arm; wait for every item; ``summary.failure`` says why it stopped early.

    A refused upload raises :class:`GcsRefused` with the vehicle's reason; a vehicle lost during the
    flight ends it with the reason in ``summary.failure``; Ctrl-C raises :class:`FlightInterrupted`
    with the summary so far (the vehicle flies on)."""
    if len(items) < 2:
        raise GcsError(f"a mission to fly needs home (item 0) and at least one item; this one has {len(items)}")
    hb = g.last.get("HEARTBEAT")
    was_armed = hb is not None and bool(hb.base_mode & ARMED)
    epoch = g.boot_time_s() if was_armed else None  # an armed vehicle's flight begins now
    g.mission_upload(items)
    log(f"uploaded {len(items)} items")
    g.reached.clear()
    texts_from = len(g.statustexts)  # the vehicle's texts from here on are this flight's (a refusal at arming too)
    g.mission_set_current(1)  # from the start, whatever the vehicle flew before
    g.set_mode("AUTO")
    armed_now = g.arm()
    if armed_now:
        assert g.armed_boot_s is not None  # arm() sets it when it armed the vehicle
        epoch = g.armed_boot_s
    elif epoch is None:
        epoch = g.boot_time_s()
    summary = FlightSummary(flight_epoch_s=epoch)
    flight_time = lambda time_boot_ms: time_boot_ms / 1000.0 - epoch  # noqa: E731
    watch = MissionWatch(
        items,
        [it.seq for it in items[1:] if it.command in NAV_ITEMS],
        stall_s=stall_s,
        item_timeout_s=item_timeout_s,
        flight_time=flight_time,
    )
    watch.texts_read = texts_from
    home_alt = None
    try:  # from here the vehicle flies: Ctrl-C says so (FlightInterrupted)
        log("armed in AUTO" if armed_now else "flying in AUTO from item 1 (the vehicle was armed already)")
        home_alt = _home_alt_m(g)
        _wait(g, items, watch, summary, epoch, timeout_s, progress_s, log)
    except GcsFailed as exc:  # lost before the wait began
        summary.failure = str(exc)
    except KeyboardInterrupt:
        summary.missing = watch.missing()
        raise FlightInterrupted(summary, watch.progress_line()) from None
    summary.missing = watch.missing()
    try:
        hud = g.recv("VFR_HUD", 3.0) or g.last.get("VFR_HUD")
    except GcsFailed:
        hud = g.last.get("VFR_HUD")  # lost: the last values it sent
    watch.read_texts(g.statustexts)  # what came with the last items' announcements
    if summary.failure is None:
        summary.failure = watch.said_failure
    v_target, h_target = final_targets(items, home_alt)
    v_now, h_now = (hud.airspeed, hud.alt) if hud is not None else (math.nan, math.nan)
    summary.final = {
        "airspeed_m_s": v_now,
        "alt_m": h_now,
        "airspeed_target_m_s": v_target,
        "alt_target_m": h_target,
        "airspeed_error_m_s": None if v_target is None else v_now - v_target,
        "alt_error_m": None if h_target is None else h_now - h_target,
    }
    return summary


HOME_REQUESTS = 3  # GET_HOME_POSITION requests after the streamed one did not come (each waits 3 s)


def _home_alt_m(g: GcsClient) -> float:
    home = g.recv("HOME_POSITION", 5.0)
    for _ in range(HOME_REQUESTS):  # a lossy link can drop the answer as well as the stream
        if home is not None:
            break
        if g.command(M.MAV_CMD_GET_HOME_POSITION) == M.MAV_RESULT_ACCEPTED:
            home = g.recv("HOME_POSITION", 3.0)
    if home is None:
        raise GcsFailed("no HOME_POSITION from the vehicle")
    return mm_to_m(home.altitude)


def _wait(
    g: GcsClient,
    items,
    watch: MissionWatch,
    summary: FlightSummary,
    epoch: float,
    timeout_s: float,
    progress_s: float,
    log,
) -> None:
    """Until every item is reached or the watch names why the flight cannot complete (``summary.failure``).

    The vehicle's texts are read from ``watch.texts_read`` on (from the upload's end): those that came while
    the flight was being started (arming, the home position's wait) are the flight's too."""
    wall0 = time.monotonic()
    deadline = wall0 + timeout_s
    next_progress = wall0 + progress_s
    cursor = 0
    asked: set[int] = set()  # items the vehicle was asked about (once each)
    held: dict[int, Reached] = {}  # items heard reached, not yet reported (an earlier one's clocks on the way)

    def record(r: Reached, clock: str = "", boot_s: float | None = None) -> None:
        boot_s = r.boot_s if boot_s is None else boot_s
        t = None if boot_s is None else boot_s - epoch
        watch.reached(r.seq, t)
        name = command_name(next((it.command for it in items if it.seq == r.seq), -1))
        summary.reached.append({"seq": r.seq, "command": name, "flight_time_s": t, "truth_time_s": r.sim_s})
        when = f"at flight time {t:.1f} s" if t is not None else "at a flight time not heard"
        truth = f", truth time {r.sim_s:.1f} s" if r.sim_s is not None else ""
        log(f"reached item {r.seq} ({name}) {when}{truth}{clock}")

    def clocked(r: Reached) -> bool:
        return r.boot_s is not None and (r.sim_s is not None or not g.sends_sim_time)

    def report(todo: dict[int, Reached | None]) -> bool:
        """Report the items of ``todo`` in their order: one heard with its clocks at once; one heard without
        them (None: not heard at all, but the vehicle is past it) after asking the vehicle. True if any was
        reached. Refusals and failures end the flight through the watch."""
        denied, found = [], False
        for seq in sorted(todo):
            heard = todo[seq]
            if seq in watch.done:
                continue
            if heard is not None and clocked(heard):
                record(heard)
                found = True
                continue
            if seq in asked:
                continue
            asked.add(seq)
            try:
                again = g.reached_again(seq)
            except GcsRefused as exc:  # a vehicle that cannot be asked
                if heard is None:
                    watch.unanswered([seq], str(exc))
                    continue
                boot_s = heard.boot_s if heard.boot_s is not None else heard.next_boot_s
                record(heard, " (its clock: the vehicle's next SYSTEM_TIME)", boot_s)
                found = True
                continue
            except GcsFailed as exc:
                watch.unanswered([seq], str(exc))
                continue
            if again is None:
                denied.append(seq)
            else:
                record(again, " (asked again: the announcement was lost on the link)")
                found = True
        watch.not_reached(denied)
        return found

    while watch.missing():
        now = time.monotonic()
        if now >= deadline:
            summary.failure = (
                f"flight timeout: {timeout_s:g} s wall with items {watch.missing()} not reached "
                f"({watch.progress_line()})"
            )
            break
        try:
            msg = g.recv(None, min(0.5, deadline - now))
        except GcsFailed as exc:  # the vehicle was lost: say so with what was flown
            summary.failure = str(exc)
            break
        if msg is not None and msg.get_type() != "STATUSTEXT":
            watch.feed(msg)
        watch.read_texts(g.statustexts)  # whole texts: a long one comes in 50-byte chunks
        watch.announced_meanwhile(r.seq for r in g.reached[cursor:])
        while cursor < len(g.reached) and g.reached[cursor].settled:
            r = g.reached[cursor]
            cursor += 1
            if r.seq not in watch.expected or r.seq in watch.done:
                continue
            before = held.get(r.seq)
            if before is None or (clocked(r) and not clocked(before)):  # a copy with its clocks wins
                held[r.seq] = r
        # in item order, up to the first item whose clocks are still on the way: every item heard, and every
        # item the vehicle is past without having been heard (a skip, or an announcement lost)
        on_the_way = min((r.seq for r in g.reached[cursor:]), default=math.inf)
        todo = {s: held.pop(s, None) for s in {*held, *watch.doubted()} if s < on_the_way}  # report() orders them
        if todo and report(todo):
            next_progress = time.monotonic() + progress_s
        why = watch.failure() if watch.missing() else None
        if why:
            summary.failure = why
            break
        if time.monotonic() >= next_progress:
            log(watch.progress_line())
            next_progress = time.monotonic() + progress_s


def mission_targets(
    items: list[MissionItem],
    reached: list[dict],
    home_alt_m: float,
    start_s: float = 0.0,
    end_s: float | None = None,
    clock: str = "truth_time_s",
) -> dict[str, tuple[list[float], list[float]]]:
    """The airspeed and altitude targets a mission flew, as steps (times, values) for the plots.

    Item k is entered when the item before it was reached (the first at
    ``start_s``); a DO_CHANGE_SPEED sets the airspeed target from then on and a
    NAV_WAYPOINT the altitude target. Items never entered add nothing; the
    last targets hold to ``end_s`` (default: the last item reached). Times are
    on the ``clock`` of the summary's items: the truth log's (``truth_time_s``)
    or the flight time (``flight_time_s``, the vehicle's clock).
    """
    times = {r["seq"]: r[clock] for r in reached if r.get(clock) is not None}
    entered: float | None = start_s
    v_t: list[float] = []
    v: list[float] = []
    h_t: list[float] = []
    h: list[float] = []
    for it in items[1:]:
        if entered is None:
            break
        if it.command == M.MAV_CMD_DO_CHANGE_SPEED and math.isfinite(it.param2) and it.param2 > 0:
            v_t.append(entered)
            v.append(it.param2)
        elif it.command == M.MAV_CMD_NAV_WAYPOINT:
            h_t.append(entered)
            h.append(it.z + (home_alt_m if it.frame in RELATIVE_ALT_FRAMES else 0.0))
        if it.command in NAV_ITEMS:
            entered = times.get(it.seq)
    end = max(times.values(), default=start_s) if end_s is None else end_s
    for t, values in ((v_t, v), (h_t, h)):
        if values:  # hold the last target to the end of the flight
            t.append(max(end, t[-1]))
            values.append(values[-1])
    return {"V_m_s": (v_t, v), "alt_m": (h_t, h)}
