"""Hostile datagrams for the vehicle's links: what the fuzz tests and the reliability benchmark send.

Three kinds, mixed by :meth:`HostileGcs.datagram`:

- valid-CRC frames of every message type the vehicle handles, each with at
  least one field hostile for it: NaN, +-inf, +-1e38, out of range, the wrong
  integer where a float is meant, a name that is not a parameter. They are
  built so that none is a legitimate request to change a parameter, the stored
  mission, the arming state, the mode, a target, the span or the stream rates:
  after any number of them the vehicle must still fly with its parameters and
  mission unchanged;
- damaged frames: truncated, one byte flipped (bad CRC), MAVLink 1, unknown ids;
- junk: random bytes, and datagrams packed with hundreds of frames.

SETUP_SIGNING is among the hostile types (hostile keys and timestamps; from a
link that is not secure it must be refused). :class:`SignedGcs` makes what a
key holder sends to change the vehicle (arming, modes, targets, parameters,
mission edits), signed with the key, and the forms an attacker has of it:
unsigned, signed with another key, and replays of frames the vehicle took.

:class:`HostilePlant` does the same for the sim link, from a plant's side
(steps with non-finite or absurd fields, incomplete steps, replays) and from
an autopilot's side (commands with bad channels or times).
"""

from __future__ import annotations

import math
import random
import struct

from pymavlink.dialects.v20 import ardupilotmega as M

from autopilot.gcs.telemetry import STREAM_GROUPS
from autopilot.params import INT32, SPECS
from morph_core.gcs_wire import MODE_NAMES, PWM_MAX_US, PWM_MIN_US, SPAN_SERVO
from morph_core.signing import clock_ticks
from morph_core.simlink import (
    N_CONTROLS,
    PLANT_COMPONENT_ID,
    PLANT_SYSTEM_ID,
    ActuatorCommand,
    PlantIdentity,
    SimState,
    encode_command,
    encode_identity,
    encode_state,
    new_mavlink,
)

HOSTILE_FLOATS = (math.nan, math.inf, -math.inf, 1e38, -1e38, 3.4e38, -1.0, 0.5, 1e-45, -0.0, 7.5, 12345.678)
INT_EXTREMES = {
    "uint8_t": (0, 1, 127, 128, 255),
    "int8_t": (-128, -1, 0, 127),
    "uint16_t": (0, 1, 65534, 65535),
    "int16_t": (-32768, -1, 0, 32767),
    "uint32_t": (0, 1, 2**31, 2**32 - 1),
    "int32_t": (-(2**31), -1, 0, 2**31 - 1),
    "uint64_t": (0, 1, 2**63, 2**64 - 1),
    "int64_t": (-(2**63), -1, 0, 2**63 - 1),
}
HANDLED_COMMANDS = (
    M.MAV_CMD_COMPONENT_ARM_DISARM,
    M.MAV_CMD_DO_SET_MODE,
    M.MAV_CMD_DO_CHANGE_SPEED,
    M.MAV_CMD_DO_CHANGE_ALTITUDE,
    M.MAV_CMD_MISSION_START,
    M.MAV_CMD_DO_SET_ACTUATOR,
    M.MAV_CMD_NAV_RETURN_TO_LAUNCH,
    M.MAV_CMD_NAV_LOITER_UNLIM,
    M.MAV_CMD_REQUEST_MESSAGE,
    M.MAV_CMD_SET_MESSAGE_INTERVAL,
    M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
    M.MAV_CMD_GET_HOME_POSITION,
    M.MAV_CMD_DO_SET_SERVO,
    M.MAV_CMD_DO_REPOSITION,
    M.MAV_CMD_GET_MESSAGE_INTERVAL,
)
# Message types the GCS side handles (the fuzz sends at least this many valid-CRC frames of each).
GCS_TYPES = (
    "HEARTBEAT",
    "COMMAND_LONG",
    "COMMAND_INT",
    "SET_MODE",
    "MANUAL_CONTROL",
    "RC_CHANNELS_OVERRIDE",
    "TIMESYNC",
    "FILE_TRANSFER_PROTOCOL",
    "REQUEST_DATA_STREAM",
    "PARAM_REQUEST_LIST",
    "PARAM_REQUEST_READ",
    "PARAM_SET",
    "MISSION_COUNT",
    "MISSION_ITEM_INT",
    "MISSION_ITEM",
    "MISSION_REQUEST_LIST",
    "MISSION_REQUEST_INT",
    "MISSION_REQUEST",
    "MISSION_CLEAR_ALL",
    "MISSION_SET_CURRENT",
    "MISSION_ACK",
    "SETUP_SIGNING",
)
_STREAM_IDS_UNUSED = tuple(i for i in range(256) if not STREAM_GROUPS.get(i))  # requests that change no rate
_NOT_A_MODE = tuple(float(m) for m in (1, 2, 3, 4, 5, 6, 7, 8, 9, 13, 14, 16, 17, 99, 255)) + (
    math.nan,
    math.inf,
    -1.0,
    10.5,
    1e38,
)
_PARAMS = {s.name: s for s in SPECS}


def _random_bytes(rng: random.Random, n: int) -> bytes:
    return rng.randbytes(n)


class _FieldFuzzer:
    def __init__(self, rng: random.Random):
        self.rng = rng

    def value(self, ftype: str, length: int):
        r = self.rng
        if ftype == "float":
            one = lambda: r.choice(HOSTILE_FLOATS) if r.random() < 0.7 else r.gauss(0.0, 1e3)
            return [one() for _ in range(length)] if length > 1 else one()
        if ftype == "char":
            return (
                _random_bytes(r, r.randrange(0, length + 1)) if r.random() < 0.5 else r.choice(list(_PARAMS)).encode()
            )
        lo_hi = INT_EXTREMES.get(ftype, (0, 1))
        one = lambda: r.choice(lo_hi) if r.random() < 0.6 else r.randint(min(lo_hi), max(lo_hi))
        return [one() for _ in range(length)] if length > 1 else one()

    def fields(self, cls) -> dict:
        lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths))
        return {
            name: self.value(ftype, lengths.get(name, 0) or 1) for name, ftype in zip(cls.fieldnames, cls.fieldtypes)
        }


class HostileGcs:
    """Hostile frames for a vehicle with system id ``sysid`` (see the module docstring)."""

    def __init__(self, seed: int = 0, sysid: int = 1):
        self.rng = random.Random(seed)
        self.sysid = sysid
        self.fuzz = _FieldFuzzer(self.rng)
        self.mav = M.MAVLink(None, srcSystem=255, srcComponent=190)
        self.mav1 = M.MAVLink(None, srcSystem=255, srcComponent=190)
        self.mav1.WIRE_PROTOCOL_VERSION = "1.0"

    # --- one valid-CRC hostile frame of a handled type ------------------------------------
    def message(self, kind: str):
        cls = getattr(M, f"MAVLink_{kind.lower()}_message")
        f = self.fuzz.fields(cls)
        r = self.rng
        for key in ("target_system", "target"):
            if key in f:  # mostly for us (so the handlers run), sometimes broadcast or another system
                f[key] = r.choice((self.sysid,) * 6 + (0, r.randrange(256)))
        if "target_component" in f:
            f["target_component"] = r.choice((1, 1, 1, 0, r.randrange(256)))
        fix = getattr(self, f"_fix_{kind.lower()}", None)
        if fix is not None:
            fix(f)
        return cls(**f)

    def frame(self, kind: str) -> bytes:
        return self._pack(self.message(kind))

    def _pack(self, msg, mav=None) -> bytes:
        mav = mav or self.mav
        try:
            return msg.pack(mav)
        except (struct.error, OverflowError, ValueError, TypeError):
            return b""

    # Per type: keep at least one field hostile, never a legitimate change (module docstring).
    def _fix_heartbeat(self, f) -> None:
        f["mavlink_version"] = 3

    def _fix_command_long(self, f) -> None:
        self._fix_command(f, ("param5", "param6", "param7"))

    def _fix_command_int(self, f) -> None:
        self._fix_command(f, ("x", "y", "z"))

    def _fix_command(self, f, xyz) -> None:
        r = self.rng
        f["command"] = r.choice(HANDLED_COMMANDS + (r.randrange(65536),))
        c = f["command"]
        bad = lambda: r.choice(HOSTILE_FLOATS)
        if c == M.MAV_CMD_COMPONENT_ARM_DISARM:
            while f["param1"] in (0.0, 1.0):
                f["param1"] = bad()
        elif c == M.MAV_CMD_DO_SET_MODE:
            f["param2"] = r.choice(_NOT_A_MODE)
        elif c == M.MAV_CMD_DO_CHANGE_ALTITUDE:
            # out of ALT_MIN..ALT_MAX in an absolute frame and in a relative one (home added) alike
            f["param1"] = r.choice((math.nan, math.inf, -math.inf, 1e38, -1e38, -20000.0, 20000.0))
        elif c == M.MAV_CMD_DO_CHANGE_SPEED:
            f["param2"] = r.choice((math.nan, math.inf, -1.0, 1e38, -1e38, 0.0, 5.0, 500.0))
        elif c == M.MAV_CMD_MISSION_START:
            f["param1"] = r.choice((math.nan, math.inf, -5.0, 1e38, 0.5, 600.0))
        elif c == M.MAV_CMD_DO_SET_ACTUATOR:
            while isinstance(f["param1"], float) and -1.0 <= f["param1"] <= 1.0:
                f["param1"] = bad()
        elif c == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            f["param2"] = r.choice((math.nan, math.inf, -math.inf, -5.0, -1e38))
        elif c in (M.MAV_CMD_NAV_RETURN_TO_LAUNCH, M.MAV_CMD_NAV_LOITER_UNLIM):
            f["command"] = M.MAV_CMD_REQUEST_MESSAGE  # mode changes are legitimate: not ours to send here
        elif c == M.MAV_CMD_REQUEST_MESSAGE and r.random() < 0.5:
            f["param1"] = float(M.MAVLINK_MSG_ID_MISSION_ITEM_REACHED)  # param2: the item, hostile here
            f["param2"] = r.choice((math.nan, math.inf, -math.inf, -1.0, 0.5, 1e38, 65536.0, 2.0, 7.0))
        elif c == M.MAV_CMD_DO_SET_SERVO:
            self._fix_set_servo(f)
        elif c == M.MAV_CMD_DO_REPOSITION:
            self._fix_reposition(f, *xyz)

    def _fix_set_servo(self, f) -> None:
        """Another servo, or the span servo with a value in neither of its ranges (-1..1, PWM)."""
        r = self.rng
        if f["param1"] == SPAN_SERVO or r.random() < 0.5:
            f["param1"] = float(SPAN_SERVO)
            f["param2"] = r.choice(
                (
                    math.nan,
                    math.inf,
                    -math.inf,
                    -1.5,
                    1.5,
                    1e38,
                    -1e38,
                    500.0,
                    PWM_MIN_US - 1.0,
                    PWM_MAX_US + 0.5,
                    65535.0,
                )
            )

    def _fix_reposition(self, f, x: str, y: str, z: str) -> None:
        """One of position, frame or altitude is always hostile (so no target and no mode change)."""
        r = self.rng
        which = r.randrange(3 if x == "x" else 2)
        if which == 0:  # the position: NaN, infinite or out of range (degrees, or degE7 integers)
            if x == "x":
                f[r.choice((x, y))] = r.choice((2**31 - 1, -(2**31), 1_800_000_001, -900_000_001))
                if abs(f[x]) <= 900_000_000 and abs(f[y]) <= 1_800_000_000:
                    f[x] = 900_000_001
            else:
                f[r.choice((x, y))] = r.choice((math.nan, math.inf, -math.inf, 1e38, -1e38, 200.0, -200.0))
        elif which == 1:  # the altitude: infinite, or out of ALT_MIN..ALT_MAX
            f[z] = r.choice((math.inf, -math.inf, 1e38, -1e38, 20000.0, -20000.0))  # relative: still out
        else:  # COMMAND_INT: a frame that is not global
            f["frame"] = r.choice((M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_MISSION, M.MAV_FRAME_BODY_FRD, 99, 255))

    def _fix_set_mode(self, f) -> None:
        while f["custom_mode"] in MODE_NAMES:
            f["custom_mode"] = self.rng.choice(INT_EXTREMES["uint32_t"] + (7, 13, 99))

    def _fix_request_data_stream(self, f) -> None:
        f["req_stream_id"] = self.rng.choice(_STREAM_IDS_UNUSED)

    def _fix_param_set(self, f) -> None:
        name = f["param_id"].split(b"\x00", 1)[0].decode(errors="replace")
        spec = _PARAMS.get(name)
        v = f["param_value"]
        if spec is None:
            return
        legal = math.isfinite(v) and spec.minimum <= v <= spec.maximum and (spec.type != INT32 or v == int(v))
        if legal:
            # out of range by at least the bound's own size, so float32 on the wire cannot round it back in
            f["param_value"] = self.rng.choice(
                (
                    math.nan,
                    math.inf,
                    -math.inf,
                    spec.maximum + max(1.0, abs(spec.maximum)) + abs(v),
                    spec.minimum - max(1.0, abs(spec.minimum)) - abs(v),
                )
            )

    def _fix_mission_count(self, f) -> None:
        f["count"] = max(1, f["count"])  # 0 would be a legitimate clear

    def _fix_mission_item_int(self, f) -> None:
        self._fix_item(f)

    def _fix_mission_item(self, f) -> None:
        self._fix_item(f)

    def _fix_item(self, f) -> None:
        r = self.rng
        # one of the fields the vehicle checks is always hostile, so no upload completes
        which = r.randrange(3)
        if which == 0:
            f["z"] = r.choice((math.nan, math.inf, -math.inf))
        elif which == 1:
            f["frame"] = r.choice((22, 50, 99, 200, 255))
        elif isinstance(f["x"], float):
            f["x"] = r.choice((math.nan, math.inf, -math.inf, 1e38))
        else:
            f["z"] = math.nan

    def _fix_mission_clear_all(self, f) -> None:
        while f["mission_type"] in (M.MAV_MISSION_TYPE_MISSION, M.MAV_MISSION_TYPE_ALL):
            f["mission_type"] = self.rng.randrange(256)

    def _fix_mission_set_current(self, f) -> None:
        f["seq"] = self.rng.choice((600, 1000, 65534, 65535))  # past any mission: setting an item is legitimate

    def _fix_file_transfer_protocol(self, f) -> None:
        f["payload"] = list(self.rng.randbytes(251))

    def _fix_setup_signing(self, f) -> None:
        r = self.rng
        f["secret_key"] = r.choice(([0] * 32, [255] * 32, list(r.randbytes(32))))
        f["initial_timestamp"] = r.choice(INT_EXTREMES["uint64_t"] + (clock_ticks(), 1 << 48))

    # --- damaged frames and junk ------------------------------------------------------------
    def damaged(self) -> bytes:
        r = self.rng
        good = self.frame(r.choice(GCS_TYPES)) or b"\xfd"
        kind = r.randrange(5)
        if kind == 0:
            return good[: r.randrange(1, len(good))] if len(good) > 1 else good
        if kind == 1:
            b = bytearray(good)
            b[r.randrange(len(b))] ^= 1 << r.randrange(8)
            return bytes(b)
        if kind == 2:
            return self._pack(self.message(r.choice(GCS_TYPES)), self.mav1) or good
        if kind == 3:  # an unknown message id with a plausible header
            return bytes([0xFD, 9, 0, 0, r.randrange(256), 255, 190]) + r.randbytes(3) + r.randbytes(11)
        return good + r.randbytes(r.randrange(1, 40))

    def junk(self) -> bytes:
        r = self.rng
        if r.random() < 0.2:  # a datagram packed with hundreds of frames
            return b"".join(self.frame(r.choice(GCS_TYPES)) for _ in range(r.randrange(50, 400)))
        return r.randbytes(r.randrange(1, 1200))

    def datagram(self, valid_share: float = 0.6) -> tuple[bytes, str]:
        """(datagram, what it is): a hostile valid frame of some type, a damaged frame, or junk."""
        r = self.rng.random()
        if r < valid_share:
            kind = self.rng.choice(GCS_TYPES)
            return self.frame(kind), kind
        if r < valid_share + (1 - valid_share) / 2:
            return self.damaged(), "damaged"
        return self.junk(), "junk"


# What a key holder sends to change the vehicle: every one of these has an effect when admitted.
EFFECTIVE_KINDS = (
    "COMMAND_LONG",
    "COMMAND_INT",
    "PARAM_SET",
    "MISSION_COUNT",
    "MISSION_CLEAR_ALL",
    "MISSION_SET_CURRENT",
    "MISSION_ITEM_INT",
)
_EFFECTIVE_MODES = (0.0, 10.0, 11.0, 12.0, 15.0)


class SignedGcs:
    """Frames of a ground station that holds ``key`` (or an attacker who has seen them).

    ``request(kind)`` is a legitimate request that changes the vehicle (arm or
    disarm with force, a mode, a speed, an altitude or span target, a parameter
    within its range, a mission count, clear or current item); ``signed``,
    ``unsigned`` and ``wrong_key`` pack it as the key holder, a keyless sender
    and a holder of another key would. ``taken`` holds every signed frame made,
    for replays. Timestamps start at the wall clock's and rise by one per frame,
    as a ground station's do.
    """

    def __init__(
        self,
        key: bytes,
        seed: int = 0,
        sysid: int = 1,
        link_id: int = 0,
        source: tuple[int, int] = (255, 190),
        other_key: bytes | None = None,
    ):
        self.rng = random.Random(seed)
        self.sysid = sysid
        self.key = key
        self.mav = self._codec(source, key, link_id)
        self.other = self._codec(source, other_key or bytes(self.rng.randbytes(32)), link_id)
        self.plain = M.MAVLink(None, srcSystem=source[0], srcComponent=source[1])
        self.taken: list[bytes] = []

    @staticmethod
    def _codec(source, key: bytes, link_id: int):
        mav = M.MAVLink(None, srcSystem=source[0], srcComponent=source[1])
        mav.signing.secret_key, mav.signing.sign_outgoing = key, True
        mav.signing.link_id, mav.signing.timestamp = link_id, clock_ticks()
        return mav

    def request(self, kind: str):
        r, ts = self.rng, self.sysid
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            command, params = r.choice(
                (
                    (M.MAV_CMD_COMPONENT_ARM_DISARM, (1.0, 21196.0)),
                    (M.MAV_CMD_COMPONENT_ARM_DISARM, (0.0, 21196.0)),
                    (M.MAV_CMD_DO_SET_MODE, (float(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), r.choice(_EFFECTIVE_MODES))),
                    (M.MAV_CMD_DO_CHANGE_SPEED, (0.0, r.uniform(31.0, 60.0), -1.0)),
                    (M.MAV_CMD_DO_CHANGE_ALTITUDE, (r.uniform(4000.0, 6000.0), float(M.MAV_FRAME_GLOBAL))),
                    (M.MAV_CMD_DO_SET_ACTUATOR, (r.uniform(-1.0, 1.0),)),
                    (M.MAV_CMD_NAV_RETURN_TO_LAUNCH, ()),
                    (M.MAV_CMD_MISSION_START, (0.0, 0.0)),
                )
            )
            p = list(params) + [0.0] * (7 - len(params))
            if kind == "COMMAND_LONG":
                return M.MAVLink_command_long_message(ts, 1, command, 0, *p)
            frame = M.MAV_FRAME_GLOBAL if command == M.MAV_CMD_DO_CHANGE_ALTITUDE else 0
            if command == M.MAV_CMD_DO_CHANGE_ALTITUDE:
                p[1] = 0.0
            return M.MAVLink_command_int_message(ts, 1, frame, command, 0, 0, *p[:4], 0, 0, 0.0)
        if kind == "PARAM_SET":
            spec = r.choice(SPECS)
            value = (
                float(r.randint(int(spec.minimum), int(spec.maximum)))
                if spec.type == INT32
                else r.uniform(spec.minimum, spec.maximum)
            )
            return M.MAVLink_param_set_message(ts, 1, spec.name.encode(), value, spec.type)
        if kind == "MISSION_COUNT":
            return M.MAVLink_mission_count_message(ts, 1, r.randrange(1, 6), M.MAV_MISSION_TYPE_MISSION)
        if kind == "MISSION_CLEAR_ALL":
            return M.MAVLink_mission_clear_all_message(ts, 1, M.MAV_MISSION_TYPE_MISSION)
        if kind == "MISSION_SET_CURRENT":
            return M.MAVLink_mission_set_current_message(ts, 1, r.randrange(1, 3))
        if kind == "MISSION_ITEM_INT":
            return M.MAVLink_mission_item_int_message(
                ts,
                1,
                0,
                M.MAV_FRAME_GLOBAL_INT,
                M.MAV_CMD_NAV_WAYPOINT,
                1,
                1,
                0.0,
                0.0,
                0.0,
                0.0,
                0,
                0,
                5000.0,
                M.MAV_MISSION_TYPE_MISSION,
            )
        raise ValueError(f"no effective request of kind {kind!r}")

    def signed(self, msg) -> bytes:
        frame = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.taken.append(frame)
        return frame

    def unsigned(self, msg) -> bytes:
        return msg.pack(self.plain)

    def wrong_key(self, msg) -> bytes:
        return msg.pack(self.other)

    def replay(self) -> bytes:
        """A frame the key holder sent before (the vehicle saw it already, or a newer one of its stream)."""
        return self.rng.choice(self.taken)

    def forged_future(self, msg) -> bytes:
        """Signed with another key and a timestamp a year ahead: must not move the stream's clock."""
        mav = self.other
        saved = mav.signing.timestamp
        mav.signing.timestamp = saved + 365 * 86400 * 100_000
        try:
            return msg.pack(mav)
        finally:
            mav.signing.timestamp = saved


class HostilePlant:
    """Hostile sim-link traffic: steps as a broken plant would send them, commands as a broken autopilot."""

    def __init__(self, seed: int = 0):
        self.rng = random.Random(seed)
        self.mav = new_mavlink(PLANT_SYSTEM_ID, PLANT_COMPONENT_ID)
        self.identity = PlantIdentity(self.rng.randrange(1 << 31), True)

    def _float(self) -> float:
        r = self.rng
        return r.choice(HOSTILE_FLOATS) if r.random() < 0.6 else r.gauss(0.0, 100.0)

    def step(self, time_us: int, identity: PlantIdentity | None = None) -> bytes:
        """One step datagram whose state fields are hostile (NaN, inf, absurd), valid CRC."""
        f = self._float
        state = SimState(
            time_us=time_us,
            airspeed_m_s=f(),
            alpha_rad=f(),
            theta_rad=f(),
            q_rad_s=f(),
            alt_m=f(),
            heading_rad=f(),
            lat_deg=f(),
            lon_deg=f(),
            vel_ned_m_s=(f(), f(), f()),
            accel_body_m_s2=(f(), f(), f()),
            ind_airspeed_m_s=f(),
            actuators=ActuatorCommand(f(), f(), f()),
        )
        r = self.rng
        # half the steps carry the identity HEARTBEAT (the plant's first steps), half not (all the others)
        head = encode_identity(self.mav, identity or self.identity) if r.random() < 0.5 else b""
        frames = encode_state(self.mav, state, head)
        if r.random() < 0.2:  # an incomplete step: a piece left out
            del frames[r.randrange(len(frames) - 1)]
        return b"".join(frames)

    def command(self, mav, time_us: int) -> bytes:
        """A HIL_ACTUATOR_CONTROLS with hostile channels, flags and mode (valid CRC)."""
        r = self.rng
        controls = [self._float() for _ in range(N_CONTROLS)]
        t = r.choice((time_us, time_us, time_us + 10_000, max(0, time_us - 10_000), 0, 2**64 - 1))
        return mav.hil_actuator_controls_encode(t, controls, r.randrange(256), r.randrange(2**64)).pack(mav)

    def valid_command(self, mav, time_us: int) -> bytes:
        return encode_command(mav, time_us, ActuatorCommand(-0.289, 42.62, 0.2), armed=True, lockstep=True)

    def junk(self) -> bytes:
        r = self.rng
        return r.randbytes(r.randrange(1, 600))
