"""A small ground station on pymavlink: what ``morph-gcs`` and the tests use to talk to the vehicle.

Every request retries on a timeout (UDP loses packets) and every wait has a
deadline on the monotonic clock. The client sends a GCS heartbeat each
second while it waits, as a ground station must.

It never reports what did not happen:

- **A vehicle that is gone is said to be gone.** With ``lost_after_s`` set
  (``morph-gcs`` and the Python API set :data:`LOST_AFTER_S`), every wait
  raises :class:`VehicleLost` once the vehicle has sent nothing for that long,
  or no HEARTBEAT for :data:`HEARTBEAT_LOST_S` (MAVSDK's timeout), instead of
  going on with the last values it had.
- **A refusal is an error with the vehicle's reason** (:class:`GcsRefused`,
  the STATUSTEXT that came with it), and its exit code (1) differs from bad
  input or no vehicle at all (2).
- **Signing is named when it is the problem**: a vehicle that signs its frames
  is told apart from one that does not answer (:data:`SIGNING_HINT`).
- **Its listening port is its own**: pymavlink binds ``udpin`` ports with
  SO_REUSEADDR, so a second ground station on the same port would take over
  the vehicle's datagrams and speak with this one's address; here the port
  is bound exclusively and a second client fails to open it.
"""

from __future__ import annotations

import errno
import math
import secrets
import socket
import time
from dataclasses import dataclass

from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from morph_core.errors import MorphError
from morph_core.gcs_wire import MODES, SIM_TIME_NAME, StatustextAssembler
from morph_core.mission_item import MissionItem
from morph_core.signing import clock_ticks
from morph_core.simlink import parse_datagram

M = mavlink
GCS_SYSTEM_ID = 255
GCS_COMPONENT_ID = M.MAV_COMP_ID_MISSIONPLANNER
LOST_AFTER_S = 2.0  # nothing at all from the vehicle this long (it streams ~40 messages/s): lost
HEARTBEAT_LOST_S = 3.0  # no HEARTBEAT this long (1 Hz; MAVSDK's timeout): lost, whatever else comes
SIGNING_HINT = "the vehicle signs its frames: give --signing-key FILE"
#: the answers a request is owed (the client books them, see GcsClient._ask), keyed by the command, the
#: parameter, the mission type or the mission item; ANY_PARAM: any parameter's value
_ANSWERS = ("COMMAND_ACK", "PARAM_VALUE", "MISSION_ACK", "MISSION_COUNT", "MISSION_ITEM_INT")
ANY_PARAM = ("PARAM_VALUE", None)
EXIT_REFUSED = 1


class GcsError(MorphError):
    """No vehicle to talk to: the link cannot be opened, or no vehicle answers on it (exit 2)."""


class GcsFailed(GcsError):
    """The vehicle was reached, and then refused, did not answer, or was lost (exit 1)."""

    exit_code = EXIT_REFUSED


class GcsRefused(GcsFailed):
    """The vehicle answered no (a COMMAND_ACK, MISSION_ACK or parameter echo that refuses)."""


class VehicleLost(GcsFailed):
    """The vehicle stopped sending: no message for LOST_AFTER_S, or no heartbeat for HEARTBEAT_LOST_S."""


class TelemetryStale(GcsFailed):
    """The vehicle's heartbeats come, but the telemetry a command shows does not (or its clock stands still)."""


def _exclusive_udp(host: str, port: int):
    """A UDP socket bound to ``host:port`` without SO_REUSEADDR: nobody else may listen there meanwhile."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind((host, port))
    except OSError:
        sock.close()
        raise
    sock.setblocking(False)
    return sock


def open_connection(url: str):
    """pymavlink's connection for ``url``, or a GcsError saying why it cannot be opened.

    ``udpin`` ports are bound exclusively (pymavlink's own bind sets SO_REUSEADDR, which lets a second
    process share the port, take the vehicle's datagrams and send with this client's address)."""
    scheme, _, rest = url.partition(":")
    host, _, port = rest.rpartition(":")
    if scheme not in ("udpin", "udpout", "tcp") or not host or not port.isdigit() or int(port) > 65535:
        raise GcsError(f"cannot open {url!r}: give udpin:HOST:PORT, udpout:HOST:PORT or tcp:HOST:PORT")
    try:
        own = _exclusive_udp(host, int(port)) if scheme == "udpin" else None
        # retries=0: a refused TCP connection is reported at once, not after pymavlink's sleeps
        extra = {"retries": 0} if scheme == "tcp" else {}
        # a udpin connection is made on a free port, then given the exclusive socket
        conn = mavutil.mavlink_connection(
            f"udpin:{host}:0" if own is not None else url,
            source_system=GCS_SYSTEM_ID,
            source_component=GCS_COMPONENT_ID,
            dialect="ardupilotmega",
            autoreconnect=True,
            **extra,
        )
    except OSError as exc:
        hint = (
            " (another ground station holds it: close it, or take a free port with udpin:127.0.0.1:0 "
            "and --gcs on the autopilot)"
            if exc.errno == errno.EADDRINUSE
            else ""
        )
        raise GcsError(f"cannot open {url}: {exc.strerror or exc}{hint}") from None
    except (ValueError, OverflowError) as exc:
        raise GcsError(f"cannot open {url}: {exc}") from None
    if own is not None:
        conn.port.close()
        conn.port, conn.fd = own, own.fileno()
    if isinstance(conn, mavutil.mavudp):
        conn.recv_msg = _DatagramReader(conn)
    return conn


class _DatagramReader:
    """pymavlink's ``recv_msg`` for a UDP connection, one datagram at a time from a clean parser.

    pymavlink's own keeps the bytes of a frame cut short at a datagram's end and reads the next datagram
    as its rest, so one truncated datagram could swallow the good frame behind it. A frame never spans
    datagrams: each is parsed whole (:func:`morph_core.simlink.parse_datagram`, signing checked as
    before), and its frames are handed out in turn."""

    def __init__(self, conn):
        self.conn = conn
        self.queue: list = []

    def __call__(self):
        conn = self.conn
        if not self.queue:
            data = conn.recv()
            if not data:
                return None
            if conn.first_byte:
                conn.auto_mavlink_version(data)
            self.queue = parse_datagram(conn.mav, data)
            self.queue.reverse()
            if not self.queue:
                return None
        msg = self.queue.pop()
        conn.post_message(msg)
        return msg


@dataclass
class Reached:
    """A MISSION_ITEM_REACHED and the clocks of the messages sent right behind it: the vehicle's boot
    clock at the event (``boot_s``, from the NAMED_VALUE_FLOAT ``SIM_TIME_S``'s time_boot_ms or the
    SYSTEM_TIME) and the plant's simulated time (``sim_s``, the truth log's clock, SIM_TIME_S's value).

    ``settled`` once another message came after them: a clock still None then was lost (or the vehicle
    sends none); ``next_boot_s`` is the first SYSTEM_TIME after the event, however late."""

    seq: int
    boot_s: float | None = None
    sim_s: float | None = None
    settled: bool = False
    next_boot_s: float | None = None


class ClockedSigning(mavlink.MAVLinkSigning):
    """pymavlink's signing state with a timestamp never behind the wall clock.

    Every ``morph-gcs`` command is a new process on the same stream (link id,
    system, component): starting each from the clock, and keeping up with it,
    is what keeps its timestamps newer than any frame the vehicle saw before.
    """

    @property
    def timestamp(self) -> int:
        return max(self._timestamp, clock_ticks())

    @timestamp.setter
    def timestamp(self, value: int) -> None:
        self._timestamp = int(value)


@dataclass(frozen=True)
class ParamValue:
    name: str
    value: float
    type: int
    index: int
    count: int


class GcsClient:
    def __init__(
        self,
        url: str,
        *,
        target_system: int | None = 1,
        target_component: int = 1,
        timeout_s: float = 5.0,
        signing_key: bytes | None = None,
        lost_after_s: float | None = None,
    ):
        """``target_system`` None: the first vehicle whose heartbeat arrives (see :meth:`wait_heartbeat`);
        ``signing_key``: sign every frame and take only frames signed with it (see :meth:`sign_with`);
        ``lost_after_s``: once a heartbeat was heard, raise :class:`VehicleLost` from any wait when the
        vehicle sends nothing for this long (or no heartbeat for :data:`HEARTBEAT_LOST_S`); None: never."""
        self.conn = open_connection(url)
        self.conn.WIRE_PROTOCOL_VERSION = "2.0"
        self.conn.mav = M.MAVLink(self.conn, srcSystem=GCS_SYSTEM_ID, srcComponent=GCS_COMPONENT_ID)
        self.conn.mav.robust_parsing = True
        self.conn.mav.signing = ClockedSigning()
        self.mav = self.conn.mav
        if signing_key is not None:
            self.sign_with(signing_key)
        self.ts, self.tc = target_system, target_component
        self.timeout_s = timeout_s
        self._next_heartbeat = 0.0
        self.statustexts: list[str] = []  # whole texts (chunked STATUSTEXTs put back together)
        self._chunks = StatustextAssembler()
        self._text_cursor = 0
        self.reached: list[Reached] = []  # every MISSION_ITEM_REACHED seen, with its clocks
        self.sends_sim_time = False  # a SIM_TIME_S was heard: its MISSION_ITEM_REACHEDs come with one
        # the vehicle's time_boot_ms (s) when this client last armed it (see arm); None: not armed by us
        self.armed_boot_s: float | None = None
        self.last: dict[str, mavlink.MAVLink_message] = {}  # the newest of each type
        self.lost_after_s = lost_after_s
        self.heard_s: float | None = None  # monotonic time of the vehicle's last message (None: never)
        self.heartbeat_s: float | None = None  # ... and of its last HEARTBEAT
        self.vehicle_signs = False  # a frame of the vehicle carried a signature
        # requests sent and not answered yet, by what answers them: ("COMMAND_ACK", command id),
        # ("PARAM_VALUE", name), ("MISSION_ACK" or "MISSION_COUNT", mission type), ("MISSION_ITEM_INT", seq),
        # and ANY_PARAM after a parameter list asked again (see _fence)
        self._owed: dict[tuple[str, object], int] = {}
        self._awaiting: tuple[str, object] | None = None  # the answer a call waits for
        self.stale_answers = 0  # answers to copies sent by earlier calls, taken as nobody's answer

    def sign_with(self, key: bytes | None, accept_unsigned: bool = False) -> None:
        """Sign every frame with ``key`` from now on and take only frames signed with it (and, with
        ``accept_unsigned``, unsigned ones too); None: neither sign nor check."""
        if key is None:
            self.conn.disable_signing()
            return
        self.conn.setup_signing(
            key,
            sign_outgoing=True,
            initial_timestamp=clock_ticks(),
            allow_unsigned_callback=(lambda mav, msg_id: True) if accept_unsigned else None,
            link_id=secrets.randbelow(256),
        )  # two ground stations rarely share a stream

    @property
    def signing_key(self) -> bytes | None:
        return self.mav.signing.secret_key

    def close(self) -> None:
        self.conn.close()

    def __enter__(self) -> GcsClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def local_port(self) -> int:
        return self.conn.port.getsockname()[1]

    # --- receiving ------------------------------------------------------------
    def _beat(self) -> None:
        now = time.monotonic()
        if now >= self._next_heartbeat:
            self.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE)
            self._next_heartbeat = now + 1.0

    def recv(self, types: str | tuple[str, ...] | None = None, timeout_s: float | None = None, cond=None):
        """The next message of ``types`` from the vehicle (and matching ``cond``), or None at the deadline.

        Raises :class:`VehicleLost` (with ``lost_after_s``) when the vehicle has gone silent."""
        if isinstance(types, str):
            types = (types,)
        deadline = time.monotonic() + (self.timeout_s if timeout_s is None else timeout_s)
        while True:
            self._beat()
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                self.check_alive()
                return None
            msg = self.conn.recv_match(blocking=True, timeout=min(remaining, 0.2))
            if msg is None:
                self.check_alive()  # judged only with nothing waiting: queued frames are read first
                continue
            if msg.get_type() == "BAD_DATA":
                continue
            if self.ts is not None and msg.get_srcSystem() != self.ts:
                continue
            self._note(msg)
            kind = msg.get_type()
            if (types is None or kind in types) and (cond is None or cond(msg)):
                return msg

    def _note(self, msg) -> None:
        """What every message from the vehicle tells: that it lives, whether it signs, texts and events."""
        kind = msg.get_type()
        now = time.monotonic()
        if msg.get_srcComponent() == self.tc:
            self.heard_s = now
            if kind == "HEARTBEAT":
                self.heartbeat_s = now
        if msg.get_header().incompat_flags & M.MAVLINK_IFLAG_SIGNED:
            self.vehicle_signs = True
        self.last[kind] = msg
        if kind in _ANSWERS and self._owed:
            key = (kind, _answer_key(msg, kind))
            owed = self._owed.get(key, 0)
            if owed > 0:
                self._owed[key] = owed - 1
            listed = kind == "PARAM_VALUE" and ANY_PARAM in self._owed
            awaited = self._awaiting == key or (kind == "PARAM_VALUE" and self._awaiting == ANY_PARAM)
            if (owed > 0 or listed) and not awaited:
                self.stale_answers += 1
        if kind == "STATUSTEXT":
            text = self._chunks.add(msg)
            if text is not None:
                self.statustexts.append(text)
        self._clock_reached(msg, kind)

    def _clock_reached(self, msg, kind: str) -> None:
        """The vehicle sends MISSION_ITEM_REACHED, SIM_TIME_S and SYSTEM_TIME back to back: only the
        messages right behind a MISSION_ITEM_REACHED are its clocks (a lossy link may drop them)."""
        last = self.reached[-1] if self.reached else None
        if kind == "NAMED_VALUE_FLOAT" and msg.name == SIM_TIME_NAME:
            self.sends_sim_time = True
        if kind == "SYSTEM_TIME":
            for r in reversed(self.reached):
                if r.next_boot_s is not None:
                    break
                r.next_boot_s = msg.time_boot_ms / 1000.0
        if last is not None and not last.settled:
            if kind == "NAMED_VALUE_FLOAT" and msg.name == SIM_TIME_NAME and math.isfinite(msg.value):
                if last.sim_s is None:
                    last.sim_s, last.boot_s = float(msg.value), msg.time_boot_ms / 1000.0
                    return
                # a second one: an answer to a question (it has no SYSTEM_TIME behind it) followed by an
                # event whose MISSION_ITEM_REACHED was lost; that event's clock is not this item's
                last.settled = True
                return
            if kind == "SYSTEM_TIME":
                if last.boot_s is None:
                    last.boot_s = msg.time_boot_ms / 1000.0
                last.settled = True
                return
            last.settled = True
        if kind == "MISSION_ITEM_REACHED":
            self.reached.append(Reached(msg.seq))

    def check_alive(self) -> None:
        """Raise :class:`VehicleLost` if the vehicle, once heard, has gone silent (with ``lost_after_s``)."""
        if self.lost_after_s is None or self.heartbeat_s is None or self.heard_s is None:
            return  # (a heartbeat heard is a message heard: heard_s is set with heartbeat_s)
        now = time.monotonic()
        silent, no_beat = now - self.heard_s, now - self.heartbeat_s
        if silent >= self.lost_after_s or no_beat >= HEARTBEAT_LOST_S:
            who = f"system {self.ts}" if self.ts is not None else "the vehicle"
            why = (
                f"nothing heard from {who} for {silent:.1f} s"
                if silent >= self.lost_after_s
                else f"no heartbeat from {who} for {no_beat:.1f} s"
            )
            raise VehicleLost(f"vehicle lost: {why} (wall clock)")

    def wall_since_heard_s(self) -> float | None:
        """Wall seconds since the vehicle's last message (None: never heard)."""
        return None if self.heard_s is None else time.monotonic() - self.heard_s

    def wait_statustext(self, fragment: str, timeout_s: float = 5.0) -> str | None:
        """The next STATUSTEXT containing ``fragment`` (texts already received count, once each)."""
        deadline = time.monotonic() + timeout_s
        while True:
            while self._text_cursor < len(self.statustexts):
                text = self.statustexts[self._text_cursor]
                self._text_cursor += 1
                if fragment in text:
                    return text
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return None
            self.recv("STATUSTEXT", remaining)

    def wait_ready(self, timeout_s: float = 10.0) -> None:
        """Heartbeat, then a position (sent only once the vehicle has plant data)."""
        self.wait_heartbeat(timeout_s)
        if self.recv("GLOBAL_POSITION_INT", timeout_s) is None:
            raise GcsError("the vehicle reports no position: is the plant running?")

    def wait_heartbeat(self, timeout_s: float = 10.0):
        """The vehicle's next HEARTBEAT; without a target system, the first vehicle heard becomes it."""
        if self.ts is None:
            hb = self.recv(
                "HEARTBEAT", timeout_s, cond=lambda m: m.type != M.MAV_TYPE_GCS and m.get_srcComponent() == self.tc
            )
            if hb is not None:
                self.ts = hb.get_srcSystem()
        else:
            hb = self.recv("HEARTBEAT", timeout_s)
        if hb is None:
            raise GcsError(self._no_heartbeat(timeout_s))
        self._next_heartbeat = 0.0  # a listening socket knows the vehicle now: announce ourselves
        self._beat()
        return hb

    def _no_heartbeat(self, timeout_s: float) -> str:
        """Why no heartbeat came: nobody there, frames signed with another key or not signed, other systems."""
        who = "a vehicle" if self.ts is None else f"system {self.ts}"
        signing = self.mav.signing
        if self.signing_key is not None and signing.badsig_count:
            return (
                f"no heartbeat from {who} within {timeout_s:g} s: its frames are signed with another key "
                f"than --signing-key gives ({signing.badsig_count} refused)"
            )
        if self.signing_key is not None and signing.reject_count:
            return (
                f"no heartbeat from {who} within {timeout_s:g} s: its frames are not signed "
                f"({signing.reject_count} refused); drop --signing-key, or set the key on the vehicle "
                f"(morph-gcs signing setup)"
            )
        others = sorted(self._other_systems())
        if others:
            return (
                f"no heartbeat from {who} within {timeout_s:g} s; heard vehicles: "
                f"{', '.join(f'system {n}' for n in others)} (--sysid N picks one)"
            )
        return f"no heartbeat from {who} within {timeout_s:g} s"

    def _other_systems(self) -> set[int]:
        """System ids of the vehicles whose heartbeats arrived while waiting for another."""
        seen = set()
        while True:
            msg = self.conn.recv_match(type="HEARTBEAT", blocking=False)
            if msg is None:
                break
            if msg.type != M.MAV_TYPE_GCS:
                seen.add(msg.get_srcSystem())
        return seen | {
            sysid
            for sysid, hb in self.conn.sysid_state.items()
            if sysid not in (self.ts, GCS_SYSTEM_ID, 0)
            and "HEARTBEAT" in hb.messages
            and hb.messages["HEARTBEAT"].type != M.MAV_TYPE_GCS
        }

    def _may_request(self) -> None:
        """Before sending a request: a signing vehicle refuses an unsigned one, so say so instead of waiting."""
        if self.signing_key is None and self.vehicle_signs:
            raise GcsError(SIGNING_HINT)

    # --- commands -------------------------------------------------------------
    def command(self, command: int, *params: float, retries: int = 3, timeout_s: float = 1.5) -> int:
        """COMMAND_LONG with up to 7 params (NaN for the rest); returns the MAV_RESULT.

        A COMMAND_ACK names the command, not the copy it answers: when an earlier call re-sent this
        command, the answers to its other copies may still be on the way, and the first would pass for
        this call's answer (an earlier ACCEPTED arm read as the answer to a disarm). So the call first
        fences them off (:meth:`_fence`)."""
        self._may_request()
        p = list(params) + [math.nan] * (7 - len(params))
        send = lambda attempt: self.mav.command_long_send(self.ts, self.tc, command, attempt, *p)
        ack = self._ask(("COMMAND_ACK", command), send, retries, timeout_s, lambda m: m.command == command)
        if ack is not None:
            return ack.result
        raise GcsFailed(
            f"no COMMAND_ACK for {command_name(command)} from the vehicle (it answers every "
            f"command: is the link one way?)"
        )

    def _ask(self, key: tuple[str, object], send, retries: int, timeout_s: float, cond):
        """``send(attempt)`` up to ``retries`` + 1 times, ``timeout_s`` apart, until an answer of type key[0]
        matching ``cond`` arrives (returned; None: none came). Each copy is booked as owed an answer under
        ``key``; one still owed from an earlier call is fenced off first (:meth:`_fence`)."""
        if self._owed.get(key, 0) > 0 or (key[0] == "PARAM_VALUE" and self._owed.get(ANY_PARAM, 0) > 0):
            self._fence(key, timeout_s)
        self._awaiting = key
        try:
            for attempt in range(retries + 1):
                self._owed[key] = self._owed.get(key, 0) + 1
                send(attempt)
                answer = self.recv(key[0], timeout_s, cond=cond)
                if answer is not None:
                    return answer
        finally:
            self._awaiting = None
        return None

    def _fence(self, key: tuple[str, object], timeout_s: float) -> None:
        """Drop the answers still owed to earlier requests of ``key``: send a TIMESYNC request (its ts1 our
        clock, by convention, which the answer echoes), which the vehicle answers in turn, after every
        request that reached it before; each answer of ``key`` heard until the echo, or until every request
        is answered, is stale (:attr:`stale_answers`). A request whose answer the link lost, or a vehicle
        that does not answer TIMESYNC, ends the wait at ``timeout_s``; a link that reorders may still
        deliver a stale answer after the echo."""
        token = time.monotonic_ns()
        self.mav.timesync_send(0, token)
        any_param = key[0] == "PARAM_VALUE" and self._owed.get(ANY_PARAM, 0) > 0
        self.recv(
            None,
            timeout_s,
            cond=lambda m: (
                (self._owed.get(key, 0) == 0 and not any_param)
                or (m.get_type() == "TIMESYNC" and m.tc1 != 0 and m.ts1 == token)
            ),
        )
        self._owed[key] = 0
        if key[0] == "PARAM_VALUE":
            self._owed.pop(ANY_PARAM, None)

    def _require(self, result: int, what: str, texts_before: int, hint: str = "") -> None:
        """Raise :class:`GcsRefused` unless ``result`` is ACCEPTED, with the vehicle's reason (its STATUSTEXT
        since ``texts_before``) and ``hint`` (what to do about it from here)."""
        if result != M.MAV_RESULT_ACCEPTED:
            reason = self.statustexts[-1] if len(self.statustexts) > texts_before else ""
            name = M.enums["MAV_RESULT"][result].name if result in M.enums["MAV_RESULT"] else str(result)
            raise GcsRefused(f"{what} refused: {name}" + (f": {reason}" if reason else "") + hint)

    def arm(self, force: bool = False, retries: int = 3) -> bool:
        """Arm; True if this call armed it (False: the last heartbeat said it was armed already). The
        vehicle answers a real arming with a SYSTEM_TIME ahead of its ACK, which sets
        :attr:`armed_boot_s` (the clock :meth:`flight_time_s` counts from). ``retries``: copies re-sent
        when no answer comes (as :meth:`command`; a lossy link wants more)."""
        before, hb, n = self.last.get("SYSTEM_TIME"), self.last.get("HEARTBEAT"), len(self.statustexts)
        was_armed = hb is not None and bool(hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
        self._require(
            self.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196 if force else 0, retries=retries),
            "arm",
            n,
            "" if force else " (--force skips the pre-arm checks)",
        )
        if was_armed:
            return False
        st = self.last.get("SYSTEM_TIME")
        if st is None or st is before:
            # Sent just ahead of the ACK, but a reordering link may deliver it after, and a lossy one lose
            # it: then the next of the 5 Hz stream (flight time counts from up to 0.2 s wall after arming).
            st = self.recv("SYSTEM_TIME", 1.0)
        self.armed_boot_s = st.time_boot_ms / 1000.0 if st is not None else self.boot_time_s(retries + 1)
        return True

    def reached_again(self, seq: int, timeout_s: float = 1.5, attempts: int = 3) -> Reached | None:
        """Ask the vehicle whether it reached mission item ``seq`` in the mission's current run, and when
        (MAV_CMD_REQUEST_MESSAGE for MISSION_ITEM_REACHED, param2 = seq): the :class:`Reached` it sends
        again, with the clocks of the event, or None if it says the run has not reached the item.

        Raises :class:`GcsRefused` if the vehicle cannot be asked (it answers UNSUPPORTED), and
        :class:`GcsFailed` if its answer does not arrive in ``attempts`` tries."""
        for _ in range(attempts):
            n = len(self.reached)
            result = self.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_MISSION_ITEM_REACHED, seq)
            if result == M.MAV_RESULT_DENIED:
                return None
            self._require(result, f"MISSION_ITEM_REACHED request for item {seq}", len(self.statustexts))
            deadline = time.monotonic() + timeout_s
            while (answer := self._answer(seq, n)) is None and time.monotonic() < deadline:
                self.recv(None, min(0.2, max(deadline - time.monotonic(), 0.0)))
            if answer is not None:
                return answer
        raise GcsFailed(
            f"the vehicle accepted {attempts} requests for item {seq}'s MISSION_ITEM_REACHED, "
            "but none of its answers arrived whole"
        )

    def _answer(self, seq: int, since: int) -> Reached | None:
        """Item ``seq``'s announcement sent again, among those heard since ``self.reached[since]``: whole
        (MISSION_ITEM_REACHED and SIM_TIME_S; without the second it has no clock), or None."""
        return next((r for r in self.reached[since:] if r.seq == seq and r.settled and r.sim_s is not None), None)

    def boot_time_s(self, attempts: int = 3) -> float:
        """The vehicle's clock now (time_boot_ms of a SYSTEM_TIME it sends on request, or of its stream's
        next one), in s. A lossy link may lose the answer after its ACK: the request is made up to
        ``attempts`` times, each waiting up to 3 s."""
        attempts = max(1, attempts)
        for _ in range(attempts):
            n = len(self.statustexts)
            self._require(
                self.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_SYSTEM_TIME), "SYSTEM_TIME request", n
            )
            st = self.recv("SYSTEM_TIME", 3.0)
            if st is not None:
                return st.time_boot_ms / 1000.0
        raise GcsFailed(f"no SYSTEM_TIME from the vehicle after it accepted {attempts} request(s) for one")

    def flight_time_s(self, time_boot_ms: int) -> float:
        """Simulated seconds since this client armed the vehicle, from a message's ``time_boot_ms``.

        While disarmed and held, the vehicle's boot clock runs on the wall clock; armed, it follows
        simulated time step for step. So time_boot_ms minus its value at the arming is the flight
        time; on a freshly started SITL it is the plant's (truth log's) time. Not armed by this
        client: the boot time itself.
        """
        return time_boot_ms / 1000.0 - (self.armed_boot_s or 0.0)

    def disarm(self, force: bool = False) -> None:
        n = len(self.statustexts)
        result = self.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196 if force else 0)
        if result != M.MAV_RESULT_ACCEPTED and not force and "in flight" in " ".join(self.statustexts[n:]):
            # the vehicle's text speaks MAVLink (param2 = 21196); this command's switch for it is --force
            raise GcsRefused("disarm refused: the vehicle is flying; give --force to disarm in flight")
        self._require(result, "disarm", n)

    def set_mode(self, name: str, retries: int = 3) -> None:
        """DO_SET_MODE to ``name`` (MODES); GcsRefused with the vehicle's reason. ``retries`` as :meth:`arm`."""
        name = name.upper()
        if name not in MODES:
            raise GcsError(f"unknown mode {name!r}; modes: {', '.join(MODES)}")
        n = len(self.statustexts)
        self._require(
            self.command(M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MODES[name], retries=retries),
            f"mode {name}",
            n,
        )

    # --- parameters ------------------------------------------------------------
    @staticmethod
    def _pv(msg) -> ParamValue:
        return ParamValue(msg.param_id, msg.param_value, msg.param_type, msg.param_index, msg.param_count)

    def param_list(self, timeout_s: float = 10.0) -> dict[str, ParamValue]:
        """All parameters; missing indices are re-requested one by one."""
        self._may_request()
        self.mav.param_request_list_send(self.ts, self.tc)
        self._awaiting = ANY_PARAM  # every value that comes is the list's
        try:
            return self._list(time.monotonic() + timeout_s)
        finally:
            self._awaiting = None

    def _list(self, deadline: float) -> dict[str, ParamValue]:
        got: dict[int, ParamValue] = {}
        count = None
        while time.monotonic() < deadline:
            msg = self.recv("PARAM_VALUE", 0.5)
            if msg is not None:
                pv = self._pv(msg)
                count = pv.count
                if 0 <= pv.index < pv.count:
                    got[pv.index] = pv
            if count is not None and len(got) >= count:
                return {pv.name: pv for pv in sorted(got.values(), key=lambda p: p.index)}
            if msg is None:
                self._owed[ANY_PARAM] = 1  # asked again: a late value of the list may pass for a later answer
                if count is None:
                    self.mav.param_request_list_send(self.ts, self.tc)
                else:
                    for i in range(count):
                        if i not in got:
                            self.mav.param_request_read_send(self.ts, self.tc, b"", i)
        raise GcsFailed(f"parameter list incomplete: {len(got)} of {count}")

    def param_get(self, name: str, retries: int = 3) -> ParamValue:
        """The vehicle's value of ``name`` (an answer still owed to an earlier request is not taken for it)."""
        self._may_request()
        send = lambda _: self.mav.param_request_read_send(self.ts, self.tc, name.encode(), -1)
        msg = self._ask(("PARAM_VALUE", name), send, retries, 1.0, lambda m: m.param_id == name)
        if msg is None:
            raise GcsFailed(f"no value for parameter {name!r} (unknown to the vehicle?)")
        return self._pv(msg)

    def param_set(self, name: str, value: float, retries: int = 3) -> ParamValue:
        """Set and return the echoed value (unchanged if the vehicle refused it). The echo is this request's:
        a value still owed to an earlier request of ``name`` (the old one) would read as a refusal."""
        ptype = self.param_get(name).type
        send = lambda _: self.mav.param_set_send(self.ts, self.tc, name.encode(), float(value), ptype)
        msg = self._ask(("PARAM_VALUE", name), send, retries, 1.0, lambda m: m.param_id == name)
        if msg is None:
            raise GcsFailed(f"no echo for parameter {name!r}")
        return self._pv(msg)

    # --- missions --------------------------------------------------------------
    def mission_upload(self, items: list[MissionItem], timeout_s: float = 30.0) -> None:
        """Upload ``items``; a refusal raises :class:`GcsRefused` with the MISSION_ACK error and the vehicle's
        reason (the STATUSTEXT it sends just before, e.g. a target outside its limits). A MISSION_ACK still
        owed to a clear that was re-sent is fenced off first (:meth:`_fence`)."""
        self._may_request()
        key = ("MISSION_ACK", M.MAV_MISSION_TYPE_MISSION)
        if self._owed.get(key, 0) > 0:
            self._fence(key, 1.5)
        self._awaiting = key
        try:
            self._upload(items, timeout_s)
        finally:
            self._awaiting = None

    def _upload(self, items: list[MissionItem], timeout_s: float) -> None:
        n = len(items)
        texts_before = len(self.statustexts)
        deadline = time.monotonic() + timeout_s
        self.mav.mission_count_send(self.ts, self.tc, n, M.MAV_MISSION_TYPE_MISSION)
        last_sent = -1
        while time.monotonic() < deadline:
            msg = self.recv(("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"), 1.5)
            if msg is None:
                if last_sent < 0:
                    self.mav.mission_count_send(self.ts, self.tc, n, M.MAV_MISSION_TYPE_MISSION)
                elif last_sent == n - 1:
                    self._send_item(items[last_sent], False)  # the ACK may be lost: offer the last again
                continue
            if msg.get_type() == "MISSION_ACK":
                if msg.type == M.MAV_MISSION_ACCEPTED and (last_sent == n - 1 or n == 0):
                    return
                if msg.type != M.MAV_MISSION_ACCEPTED:
                    self._mission_refused("mission upload", msg, texts_before)
                continue
            if 0 <= msg.seq < n:
                self._send_item(items[msg.seq], msg.get_type() == "MISSION_REQUEST")
                last_sent = max(last_sent, msg.seq)
        raise GcsFailed("mission upload timed out")

    def _mission_refused(self, what: str, ack, texts_before: int) -> None:
        """Raise :class:`GcsRefused` for a MISSION_ACK that is not ACCEPTED, with the vehicle's reason (its
        STATUSTEXT since ``texts_before``)."""
        result = M.enums["MAV_MISSION_RESULT"].get(ack.type)
        self.recv("STATUSTEXT", 0.2)  # its reason, if the two crossed on the way
        said = [t for t in self.statustexts[texts_before:] if t.startswith("Mission")]
        raise GcsRefused(f"{what} refused: {result.name if result else ack.type}" + (f" ({said[-1]})" if said else ""))

    def _send_item(self, it: MissionItem, legacy: bool) -> None:
        assert self.ts is not None  # the upload's MISSION_COUNT went to it first
        self.mav.send(it.to_message(self.ts, self.tc, legacy))

    def mission_download(self, timeout_s: float = 30.0) -> list[MissionItem]:
        """The vehicle's mission. Its MISSION_COUNT and items are this download's: one still owed to an
        earlier request that was re-sent (the mission before an upload) is fenced off first (:meth:`_fence`)."""
        self._may_request()
        deadline = time.monotonic() + timeout_s
        mission = M.MAV_MISSION_TYPE_MISSION
        tries = lambda: max(0, math.ceil((deadline - time.monotonic()) / 1.5) - 1)  # re-sends left
        send = lambda _: self.mav.mission_request_list_send(self.ts, self.tc, mission)
        msg = self._ask(("MISSION_COUNT", mission), send, tries(), 1.5, lambda m: m.mission_type == mission)
        if msg is None:
            raise GcsFailed("no MISSION_COUNT from the vehicle")
        count, items = msg.count, []
        for seq in range(count):
            ask = lambda _, s=seq: self.mav.mission_request_int_send(self.ts, self.tc, s, mission)
            msg = self._ask(("MISSION_ITEM_INT", seq), ask, tries(), 1.5, lambda m, s=seq: m.seq == s)
            if msg is None:
                raise GcsFailed(f"mission download timed out at item {seq}")
            items.append(MissionItem.from_item_int(msg))
        self.mav.mission_ack_send(self.ts, self.tc, M.MAV_MISSION_ACCEPTED, mission)
        return items

    def mission_clear(self, retries: int = 3) -> None:
        """MISSION_CLEAR_ALL; raises :class:`GcsRefused` with the vehicle's reason when its MISSION_ACK is not
        ACCEPTED (the mission was not cleared: it could not store the empty one)."""
        self._may_request()
        texts_before = len(self.statustexts)
        mission = M.MAV_MISSION_TYPE_MISSION
        send = lambda _: self.mav.mission_clear_all_send(self.ts, self.tc, mission)
        ack = self._ask(("MISSION_ACK", mission), send, retries, 1.5, lambda m: m.mission_type == mission)
        if ack is None:
            raise GcsFailed("no MISSION_ACK for MISSION_CLEAR_ALL")
        if ack.type != M.MAV_MISSION_ACCEPTED:
            self._mission_refused("mission clear", ack, texts_before)

    def mission_set_current(self, seq: int, retries: int = 3) -> None:
        """MISSION_SET_CURRENT; the vehicle answers with MISSION_CURRENT showing ``seq``."""
        self._may_request()
        for _ in range(retries + 1):
            self.mav.mission_set_current_send(self.ts, self.tc, seq)
            if self.recv("MISSION_CURRENT", 1.5, cond=lambda m: m.seq == seq) is not None:
                return
        raise GcsFailed(f"the vehicle did not make mission item {seq} current")


def _answer_key(msg, kind: str):
    """What an answer of ``kind`` answers: the command, the parameter, the item or (MISSION_ACK,
    MISSION_COUNT) the mission type."""
    if kind == "COMMAND_ACK":
        return msg.command
    if kind == "PARAM_VALUE":
        return msg.param_id
    if kind == "MISSION_ITEM_INT":
        return msg.seq
    return msg.mission_type


def command_name(command: int) -> str:
    entry = M.enums["MAV_CMD"].get(command)
    return entry.name.replace("MAV_CMD_", "") if entry is not None else str(command)
