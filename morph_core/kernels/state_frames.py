"""The sim link's three state frames of one plant step, derived and packed in one compiled call.

Byte for byte what ``b"".join(encode_state(mav, plant.sample()))`` gives on the precompiled codec
(:mod:`morph_core.fastlink`): the same values (the sensors of :func:`.physics.sensors`, the noise
added, the wire units of :mod:`morph_core.wire_units`), the same float32 and integer fields, the same
trailing-zero truncation, header and CRC. ``tests/test_state_frames.py`` compares the two on flights and
on hostile values. Why each step is written the way it is:

- the layouts (each field's struct code and offset, the message id, the CRC extra, the payload size)
  are read from pymavlink's message classes through :func:`morph_core.fastlink.spec`, never typed in;
- a float field is the C cast of the double to float32, which is what ``struct.pack("<f")`` stores
  (NaN payloads included); where ``struct`` refuses a value that rounds beyond float32, the Python
  path packs :func:`morph_core.simlink.f32`'s infinity, which is what the cast gives;
- an integer field is the double rounded half to even (``np.rint``, Python's ``round``), clamped to
  the field's bounds in floating point (exact for these integers), 0 when it is not finite:
  :func:`morph_core.wire_units.clamp_int`;
- the payload is packed in an aligned scratch array through typed views of it (MAVLink orders a
  message's fields by size, so every field is aligned), then copied behind its header;
- the CRC is MAVLink's CRC-16/MCRF4XX (X.25), over the header after the magic byte and the payload,
  then the message's CRC extra.

Frames carry the sequence number the caller passes (the codec's, 0 on the sim link).
"""

from __future__ import annotations

import math
import struct

import numpy as np
from numba import njit

from .. import fastlink
from ..simlink import (
    ACTIVE_MASK,
    ELEVATOR,
    ELEVATOR_FULL_SCALE_RAD,
    MILLI_G_PER_M_S2,
    SPAN,
    STANDARD_GRAVITY_M_S2,
    STATE_INT_HIGHS,
    STATE_INT_LOWS,
    THROTTLE,
    THROTTLE_FULL_SCALE_PCT,
    PlantIdentity,
    SimState,
    actuator_command,
)
from ..wire_units import DEG_E7
from . import Preload
from .physics import IO_HEADING, sensors

#: the three state messages, in wire order (HIL_STATE_QUATERNION last, as encode_state sends them)
MESSAGES = ("AOA_SSA", "ACTUATOR_OUTPUT_STATUS", "HIL_STATE_QUATERNION")
_CODES = {"Q": 0, "I": 1, "i": 2, "h": 3, "H": 4, "f": 5, "B": 6}
_Q, _I, _i, _h, _H, _f, _B = range(7)
MAX_SLOTS = 64
# per message: its id, CRC extra, payload size and number of slots
_ID, _EXTRA, _SIZE, _NSLOTS = range(4)
HEADER_LEN = fastlink.HEADER_LEN
CRC_LEN = fastlink.CRC_LEN
_MAGIC = fastlink.MAGIC_V2


def _layout(name: str) -> tuple[list[tuple[int, int]], tuple[int, int, int]]:
    """(code, byte offset) of every value in wire order (arrays flattened), and (id, CRC extra, size)."""
    s = fastlink.spec(name)
    fmt = s.struct.format
    assert fmt[0] == "<", fmt  # little endian, no padding: offsets are the running sum of the sizes
    slots, at, count = [], 0, ""
    for ch in fmt[1:]:
        if ch.isdigit():
            count += ch
            continue
        for _ in range(int(count or 1)):
            slots.append((_CODES[ch], at))
            at += struct.calcsize("<" + ch)
        count = ""
    assert at == s.size, (name, at, s.size)
    return slots, (s.id, s.crc_extra, s.size)


def layouts() -> tuple[np.ndarray, np.ndarray]:
    """The three messages' slots (3 x MAX_SLOTS x 2: code, offset) and heads (3 x 4: id, CRC extra,
    payload size, slots)."""
    slots = np.zeros((len(MESSAGES), MAX_SLOTS, 2), dtype=np.int64)
    heads = np.zeros((len(MESSAGES), 4), dtype=np.int64)
    for m, name in enumerate(MESSAGES):
        rows, (mid, extra, size) = _layout(name)
        assert len(rows) <= MAX_SLOTS
        slots[m, : len(rows)] = rows
        heads[m] = (mid, extra, size, len(rows))
    return slots, heads


SCRATCH_BYTES = 256
# the integer fields of HIL_STATE_QUATERNION (lat .. zacc): their bounds (lows, highs)
_INT_BOUNDS = np.array([STATE_INT_LOWS, STATE_INT_HIGHS], dtype=np.float64)


def new_work() -> dict[str, np.ndarray]:
    """The arrays one encoder reuses: the output datagram, the aligned payload scratch, the value
    buffer, the layouts and the integer bounds."""
    slots, heads = layouts()
    return {
        "out": np.zeros(3 * (HEADER_LEN + SCRATCH_BYTES + CRC_LEN), dtype=np.uint8),
        "pay": np.zeros(SCRATCH_BYTES, dtype=np.uint8),
        "values": np.zeros(MAX_SLOTS, dtype=np.float64),
        "slots": slots,
        "heads": heads,
        "bounds": _INT_BOUNDS.copy(),
    }


@njit(cache=True)
def _crc_byte(crc, byte):
    """MAVLink's X.25 CRC accumulated over one byte."""
    tmp = (byte ^ (crc & 0xFF)) & 0xFF
    tmp = (tmp ^ (tmp << 4)) & 0xFF
    return ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF


@njit(cache=True)
def _crc(buf, start, stop, extra):
    """A frame's CRC: over buf[start:stop] (the header after the magic byte, the payload), then the CRC extra."""
    crc = 0xFFFF
    for k in range(start, stop):
        crc = _crc_byte(crc, np.int64(buf[k]))
    return _crc_byte(crc, extra)


@njit(cache=True)
def _frame(out, at, pay, m, values, t_us, slots, heads, seq, sys_id, comp_id):
    """Pack message ``m`` (its u64 fields ``t_us``, the rest ``values`` in wire order) at out[at:];
    the frame's end."""
    size, n = heads[m, _SIZE], heads[m, _NSLOTS]
    pay[:size] = 0
    p64, p32u, p32i = pay.view(np.uint64), pay.view(np.uint32), pay.view(np.int32)
    p16i, p16u, pf = pay.view(np.int16), pay.view(np.uint16), pay.view(np.float32)
    for k in range(n):
        code, off = slots[m, k, 0], slots[m, k, 1]
        v = values[k]
        if code == _Q:
            p64[off // 8] = np.uint64(t_us)
        elif code == _f:
            pf[off // 4] = np.float32(v)
        elif code == _I:
            p32u[off // 4] = np.uint32(np.int64(v))
        elif code == _i:
            p32i[off // 4] = np.int32(np.int64(v))
        elif code == _h:
            p16i[off // 2] = np.int16(np.int64(v))
        elif code == _H:
            p16u[off // 2] = np.uint16(np.int64(v))
        else:
            pay[off] = np.uint8(np.int64(v))
    length = size
    while length > 1 and pay[length - 1] == 0:  # MAVLink 2's trailing zeros, one byte kept
        length -= 1
    mid = heads[m, _ID]
    out[at] = _MAGIC
    out[at + 1] = length
    out[at + 2] = 0
    out[at + 3] = 0
    out[at + 4] = seq
    out[at + 5] = sys_id
    out[at + 6] = comp_id
    out[at + 7] = mid & 0xFF
    out[at + 8] = (mid >> 8) & 0xFF
    out[at + 9] = (mid >> 16) & 0xFF
    out[at + HEADER_LEN : at + HEADER_LEN + length] = pay[:length]
    stop = at + HEADER_LEN + length
    crc = _crc(out, at + 1, stop, heads[m, _EXTRA])
    out[stop] = crc & 0xFF
    out[stop + 1] = crc >> 8
    return stop + CRC_LEN


@njit(cache=True)
def _wire_int(v, lo, hi):
    """clamp_int: rounded half to even within [lo, hi], 0 when not finite (as a double)."""
    if not math.isfinite(v):
        return 0.0
    r = np.rint(v)
    return lo if r < lo else hi if r > hi else r


@njit(cache=True)
def pack_state(
    out, pay, values, slots, heads, bounds, seq, sys_id, comp_id, t_us,
    airspeed, alpha, theta, q, alt, heading, lat, lon, vn, ve, vd, ax, ay, az, ias, de, thr, xi,
):  # fmt: skip
    """The three frames of a SimState with these fields (``de``, ``thr``, ``xi``: its actuators) into
    ``out``; their length. ``values`` holds each message's values in its wire order (slot 0, the time,
    is ``t_us``): those of ``simlink._fast_state_frames`` and ``_state_ints``, term by term."""
    values[1] = math.degrees(alpha)  # AOA_SSA: time, AOA (deg), SSA
    values[2] = 0.0
    at = _frame(out, 0, pay, 0, values, t_us, slots, heads, seq, sys_id, comp_id)
    values[:] = 0.0  # ACTUATOR_OUTPUT_STATUS: time, active mask, actuator[32] (the unused ones 0)
    values[1] = ACTIVE_MASK
    values[2] = de / ELEVATOR_FULL_SCALE_RAD
    values[3] = thr / THROTTLE_FULL_SCALE_PCT
    values[4] = xi
    at = _frame(out, at, pay, 1, values, t_us, slots, heads, seq, sys_id, comp_id)
    # HIL_STATE_QUATERNION: time, quaternion (simlink.pitch_heading_quaternion), body rates, then the
    # integers lat .. zacc through the wire units
    if math.isfinite(theta) and math.isfinite(heading):
        ct, st = math.cos(theta / 2), math.sin(theta / 2)
        cp, sp = math.cos(heading / 2), math.sin(heading / 2)
        values[1], values[2], values[3], values[4] = ct * cp, -st * sp, st * cp, ct * sp
    else:
        values[1] = values[2] = values[3] = values[4] = math.nan
    values[5], values[6], values[7] = 0.0, q, 0.0
    g = MILLI_G_PER_M_S2
    raw = (lat * DEG_E7, lon * DEG_E7, alt * 1000.0, vn * 100.0, ve * 100.0, vd * 100.0, ias * 100.0,
           airspeed * 100.0, ax * g, ay * g, az * g)  # fmt: skip
    for k in range(11):
        values[8 + k] = _wire_int(raw[k], bounds[0, k], bounds[1, k])
    return _frame(out, at, pay, 2, values, t_us, slots, heads, seq, sys_id, comp_id)


@njit(cache=True)
def plant_state(
    out, pay, values, slots, heads, bounds, seq, sys_id, comp_id, c, io, t_us,
    V, alpha, theta, q, h, V_k, alpha_k, track, nV, na, nt, nq, nh, de, thr, xi,
):  # fmt: skip
    """``Plant.sample`` and :func:`pack_state` in one call: the sensors of the air-relative state
    (V .. h), the inertial V_k, alpha_k and the applied inputs (``de``, ``thr`` not finite: 0, as
    sample() reports them), the noise added; the frames' length."""
    de = de if math.isfinite(de) else 0.0
    thr = thr if math.isfinite(thr) else 0.0
    sensors(c, io, V, alpha, theta, q, h, V_k, alpha_k, track, de, thr, xi)
    return pack_state(
        out, pay, values, slots, heads, bounds, seq, sys_id, comp_id, t_us,
        V + nV, alpha + na, theta + nt, q + nq, h + nh, io[IO_HEADING],
        io[3], io[4], io[5], io[6], io[7], io[8], io[9], io[10], io[11], de, thr, xi,
    )  # fmt: skip


# --------------------------------------------------------------------------- the autopilot's side


def _slot(name: str, field: str) -> int:
    """The wire slot (index in the unpacked tuple) of a field, from pymavlink's layout."""
    s = fastlink.spec(name)
    return s.slots[s.fieldnames.index(field)][0]


#: the slots decode_state reads, in the order of :data:`DECODED` (arrays by their first slot)
_READ = np.array(
    [
        (0, _slot("AOA_SSA", "AOA")),
        *((1, _slot("ACTUATOR_OUTPUT_STATUS", "actuator") + k) for k in (ELEVATOR, THROTTLE, SPAN)),
        *((2, _slot("HIL_STATE_QUATERNION", "attitude_quaternion") + k) for k in range(4)),
        *(
            (2, _slot("HIL_STATE_QUATERNION", f))
            for f in (
                "pitchspeed",
                "lat",
                "lon",
                "alt",
                "vx",
                "vy",
                "vz",
                "xacc",
                "yacc",
                "zacc",
                "ind_airspeed",
                "true_airspeed",
            )
        ),  # fmt: skip
    ],
    dtype=np.int64,
)
#: what :func:`parse_state` writes into its output, in this order (SI units, as decode_state gives them)
DECODED = (
    "airspeed_m_s", "alpha_rad", "theta_rad", "q_rad_s", "alt_m", "heading_rad", "lat_deg", "lon_deg",
    "vn", "ve", "vd", "ax", "ay", "az", "ind_airspeed_m_s", "elevator_rad", "throttle_pct", "xi",
)  # fmt: skip
_TIME_EXACT = 2.0**53  # a time beyond this is left to the Python decoder (a double holds it no longer)


def new_decoder() -> dict[str, np.ndarray]:
    """The arrays one decoder reuses: the layouts, the slots it reads, a payload scratch, its output."""
    slots, heads = layouts()
    return {
        "slots": slots,
        "heads": heads,
        "read": _READ.copy(),
        "pay": np.zeros(SCRATCH_BYTES, dtype=np.uint8),
        "raw": np.zeros(len(_READ), dtype=np.float64),
        "out": np.zeros(1 + len(DECODED), dtype=np.float64),
    }


@njit(cache=True)
def _value(pay, code, off):
    """The field at ``off`` of type ``code`` in an aligned payload, as a double."""
    if code == _f:
        return np.float64(pay[off : off + 4].view(np.float32)[0])
    if code == _i:
        return np.float64(pay[off : off + 4].view(np.int32)[0])
    if code == _h:
        return np.float64(pay[off : off + 2].view(np.int16)[0])
    if code == _H:
        return np.float64(pay[off : off + 2].view(np.uint16)[0])
    if code == _I:
        return np.float64(pay[off : off + 4].view(np.uint32)[0])
    if code == _Q:
        return np.float64(pay[off : off + 8].view(np.uint64)[0])
    return np.float64(pay[off])


@njit(cache=True)
def parse_state(data, src_sys, src_comp, slots, heads, read, pay, raw, out):
    """A datagram of exactly the three state frames (AOA_SSA, ACTUATOR_OUTPUT_STATUS,
    HIL_STATE_QUATERNION, in that order: unsigned MAVLink 2, good CRCs, from ``src_sys``/``src_comp``)
    decoded as decode_state does into ``out`` (the time, then :data:`DECODED`): True; anything else
    (another layout, a HEARTBEAT in front, a bad byte, a time beyond 2^53): False, nothing decided."""
    at, end, r = 0, len(data), 0
    time_us = 0.0
    for m in range(3):
        if end - at < HEADER_LEN + CRC_LEN or data[at] != _MAGIC or data[at + 2] != 0:
            return False
        n = int(data[at + 1])
        stop = at + HEADER_LEN + n
        if stop + CRC_LEN > end:
            return False
        mid = np.int64(data[at + 7]) | (np.int64(data[at + 8]) << 8) | (np.int64(data[at + 9]) << 16)
        if mid != heads[m, _ID] or data[at + 5] != src_sys or data[at + 6] != src_comp:
            return False
        crc = _crc(data, at + 1, stop, heads[m, _EXTRA])
        if crc != (np.int64(data[stop]) | (np.int64(data[stop + 1]) << 8)):
            return False
        size = heads[m, _SIZE]
        pay[:size] = 0  # a truncated payload is zero-padded, a longer one cut to the type's size
        k = min(n, size)
        pay[:k] = data[at + HEADER_LEN : at + HEADER_LEN + k]
        while r < len(read) and read[r, 0] == m:
            s = read[r, 1]
            raw[r] = _value(pay, slots[m, s, 0], slots[m, s, 1])
            r += 1
        if m == 2:
            time_us = _value(pay, slots[m, 0, 0], slots[m, 0, 1])
        at = stop + CRC_LEN
    if at != end or time_us >= _TIME_EXACT:
        return False
    aoa, e, t, x = raw[0], raw[1], raw[2], raw[3]
    qw, qx, qy, qz = raw[4], raw[5], raw[6], raw[7]
    pitchspeed, lat, lon, alt, vx, vy, vz, xacc, yacc, zacc, ias, tas = (
        raw[8], raw[9], raw[10], raw[11], raw[12], raw[13], raw[14], raw[15], raw[16], raw[17], raw[18], raw[19],
    )  # fmt: skip
    # quaternion_pitch_heading, with Python's min/max (the first argument wins a tie or a NaN)
    v = 2.0 * (qw * qy - qz * qx)
    v = v if v < 1.0 else 1.0
    v = v if v > -1.0 else -1.0
    g_per_milli = STANDARD_GRAVITY_M_S2 / 1000.0
    out[0] = time_us
    out[1] = tas / 100.0
    out[2] = math.radians(aoa)
    out[3] = math.asin(v)
    out[4] = pitchspeed
    out[5] = alt / 1000.0
    out[6] = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    out[7] = lat / DEG_E7
    out[8] = lon / DEG_E7
    out[9], out[10], out[11] = vx / 100.0, vy / 100.0, vz / 100.0
    out[12], out[13], out[14] = xacc * g_per_milli, yacc * g_per_milli, zacc * g_per_milli
    out[15] = ias / 100.0
    out[16], out[17], out[18] = e * ELEVATOR_FULL_SCALE_RAD, t * THROTTLE_FULL_SCALE_PCT, x
    return True


class StateDecoder:
    """The autopilot's side: a datagram of the three state frames from ``source`` (system, component)
    to the SimState ``decode_state`` gives for it, or None for any other datagram (the caller's parser
    then judges it, and counts what it drops)."""

    def __init__(self, source: tuple[int, int]):
        self.source = source
        w = self.work = new_decoder()
        self._args = (w["slots"], w["heads"], w["read"], w["pay"], w["raw"], w["out"])
        self._out = w["out"]
        spare = tuple(a.copy() for a in self._args)  # loaded on a thread now (kernels.Preload says why)
        self._loading: Preload | None = Preload(
            (lambda: parse_state(np.frombuffer(bytes(64), dtype=np.uint8), 0, 0, *spare), ())
        )

    def decode(self, data: bytes, plant: PlantIdentity | None) -> SimState | None:
        if self._loading is not None:
            self._loading.wait()
            self._loading = None
        if not parse_state(np.frombuffer(data, dtype=np.uint8), self.source[0], self.source[1], *self._args):
            return None
        t, V, alpha, theta, q, h, heading, lat, lon, vn, ve, vd, ax, ay, az, ias, e, thr, xi = self._out.tolist()
        state = object.__new__(SimState)  # as decode_state fills it
        state.__dict__.update(
            time_us=int(t),
            airspeed_m_s=V,
            alpha_rad=alpha,
            theta_rad=theta,
            q_rad_s=q,
            alt_m=h,
            heading_rad=heading,
            lat_deg=lat,
            lon_deg=lon,
            vel_ned_m_s=(vn, ve, vd),
            accel_body_m_s2=(ax, ay, az),
            ind_airspeed_m_s=ias,
            actuators=actuator_command(e, thr, xi),
            plant=plant,
        )
        return state
