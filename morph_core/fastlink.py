"""Precompiled MAVLink 2 packing and parsing of the sim link's few fixed messages.

The sim link exchanges six message types (:data:`MESSAGES`) every physics step. pymavlink
packs and parses any message through generic Python (a header object, the payload
truncation byte by byte, a message object per frame): about 28 us to encode a step and 26
us to parse it here, with fastcrc. This module does the same work with one precompiled
``struct.Struct`` per type, taken from pymavlink's own message classes (wire order, array
lengths and CRC extra are read from them, never typed in a second time), and fastcrc's
CRC-16/MCRF4XX, which pymavlink itself uses.

The wire contract does not change:

- :func:`pack` gives byte for byte what ``msg.pack(mav)`` gives for an unsigned MAVLink 2
  codec (the same field order, the same trailing-zero truncation of the payload, the same
  header, the same CRC), and raises what pymavlink raises for a value its struct cannot
  hold (``struct.error``, ``OverflowError``). ``tests/test_fastlink.py`` checks both ways.
- :func:`parse` accepts a datagram only if it is nothing but well-formed, unsigned MAVLink 2
  frames of these types with good CRCs (at most ``max_frames``): it then returns what
  pymavlink would have parsed (:class:`FastMessage` tuples with the same field values, the
  same ``get_type()``, ``get_srcSystem()``, ``get_srcComponent()``). Anything else (MAVLink 1,
  signing, other types, a bad CRC, garbage, a truncated frame) returns None, and the caller
  hands the datagram to pymavlink, so hostile bytes are judged exactly as before.

Frames carry sequence number 0, as the sim link's ``pack`` calls always have (nothing there
calls ``mav.send``, which is what advances pymavlink's counter).
"""

from __future__ import annotations

import collections
import struct
from collections.abc import Callable
from operator import itemgetter

from pymavlink.dialects.v20 import ardupilotmega as mavlink

_crc16: Callable[[bytes, int | None], int] | None
try:
    from fastcrc.crc16 import mcrf4xx

    _crc16 = mcrf4xx
except Exception:  # pragma: no cover - fastcrc is a dependency; without it pymavlink does the work
    _crc16 = None

MESSAGES = (
    "HEARTBEAT",
    "AOA_SSA",
    "ACTUATOR_OUTPUT_STATUS",
    "SERVO_OUTPUT_RAW",
    "HIL_STATE_QUATERNION",
    "HIL_ACTUATOR_CONTROLS",
)
MAGIC_V2 = 0xFD
_MAGIC = bytes((MAGIC_V2,))
HEADER_LEN = 10
CRC_LEN = 2
_HEADER = struct.Struct("<BBBBBBBHB")  # magic, len, incompat, compat, seq, sys, comp, msgid (24 bit)
_CRC = struct.Struct("<H")


class _FastBase(tuple):
    """What the sim link's code asks of a parsed message (pymavlink's names)."""

    __slots__ = ()
    msgname = "UNKNOWN"

    def get_type(self) -> str:
        return self.msgname

    def get_srcSystem(self) -> int:
        return self[0]

    def get_srcComponent(self) -> int:
        return self[1]


def _tuple_of(indices: list[int]):
    """f -> (f[i] for i in indices) as a tuple, in one C call (itemgetter gives a bare value for one)."""
    if not indices:
        return lambda f: ()
    if len(indices) == 1:
        (i,) = indices
        return lambda f: (f[i],)
    return itemgetter(*indices)


def _flattener(pack_order: list[tuple[int, int]]):
    """fields (constructor order, arrays as sequences) -> the flat wire-order tuple, without a loop
    per frame: the values before the type's array, its first n values (what pymavlink's ``pack``
    takes), the values after it. The sim link's types have at most one array each."""
    arrays = [k for k, (_, n) in enumerate(pack_order) if n]
    if not arrays:
        return _tuple_of([i for i, _ in pack_order])
    if len(arrays) > 1:
        raise ValueError("fastlink packs message types with at most one array field")
    (k,) = arrays
    head, (i, n), tail = (
        _tuple_of([j for j, _ in pack_order[:k]]),
        pack_order[k],
        _tuple_of([j for j, _ in pack_order[k + 1 :]]),
    )
    return lambda f: (*head(f), *f[i][:n], *tail(f))


class _Spec:
    """One message type: its pymavlink class, payload struct, wire layout and message tuple."""

    def __init__(self, cls):
        self.cls = cls
        self.name = cls.msgname
        self.id = cls.id
        self.crc_extra = cls.crc_extra
        self.struct: struct.Struct = cls.unpacker
        self.size = self.struct.size
        self.fieldnames = list(cls.fieldnames)
        ordered = list(cls.ordered_fieldnames)
        lengths = list(cls.array_lengths)  # per ordered field; 0: scalar
        # wire slot of every value in the unpacked tuple, per field in constructor order
        starts, at = {}, 0
        for name, n in zip(ordered, lengths):
            starts[name] = (at, n)
            at += max(n, 1)
        self.slots = [starts[name] for name in self.fieldnames]
        # unpacked tuple -> field values in constructor order, arrays as tuples, in one C call
        self._fields = itemgetter(*[start if n == 0 else slice(start, start + n) for start, n in self.slots])
        # constructor order -> wire order of the flattened values, for packing
        self.pack_order = []
        for name, n in zip(ordered, lengths):
            self.pack_order.append((self.fieldnames.index(name), n))
        self.flatten = _flattener(self.pack_order)
        # a type named at run time, one per message: mypy types namedtuple() only with a literal name
        make: Callable[..., type] = collections.namedtuple
        base = make(f"Fast_{self.name}", ["src_system", "src_component", *self.fieldnames])
        self.tuple = type(
            f"Fast{self.name.title().replace('_', '')}", (_FastBase, base), {"__slots__": (), "msgname": self.name}
        )
        self.header_tail = bytes((self.id & 0xFF, (self.id >> 8) & 0xFF, (self.id >> 16) & 0xFF))
        self.extra_byte = bytes((self.crc_extra,))

    def values(self, payload: bytes) -> tuple:
        """Field values in constructor order (arrays as tuples) from a payload, zero-padded or
        truncated to the type's size as pymavlink does."""
        n = len(payload)
        if n < self.size:
            payload = payload + bytes(self.size - n)
        elif n > self.size:
            payload = payload[: self.size]
        return self._fields(self.struct.unpack(payload))


_SPECS = {}
for _name in MESSAGES:
    _cls = getattr(mavlink, "MAVLink_" + _name.lower() + "_message")
    _SPECS[_name] = _Spec(_cls)
_BY_ID = {s.id: s for s in _SPECS.values()}
FastMessage = _FastBase


def available() -> bool:
    """The fast codec can work (fastcrc imports); otherwise callers use pymavlink for everything."""
    return _crc16 is not None


def spec(name: str) -> _Spec:
    return _SPECS[name]


def _frame(s: _Spec, system_id: int, component_id: int, payload_values, seq: int) -> bytes:
    # MAVLink 2 strips the payload's trailing zeros, keeping one byte (pymavlink does it byte by byte)
    payload = s.struct.pack(*payload_values).rstrip(b"\0") or b"\0"
    assert _crc16 is not None  # callers check available() first
    body = bytes((len(payload), 0, 0, seq, system_id, component_id)) + s.header_tail + payload
    return _MAGIC + body + _CRC.pack(_crc16(s.extra_byte, _crc16(body, 0xFFFF)))


def frame(name: str, system_id: int, component_id: int, payload_values: tuple, seq: int = 0) -> bytes:
    """One unsigned MAVLink 2 frame of ``name`` from its payload values in pymavlink's pack order
    (the order of the pymavlink class's ``unpacker.pack`` arguments: wire order, arrays flattened)."""
    return _frame(_SPECS[name], system_id, component_id, payload_values, seq)


def pack(name: str, system_id: int, component_id: int, fields: tuple, seq: int = 0) -> bytes:
    """:func:`frame` from field values in the pymavlink constructor's order (arrays as sequences)."""
    s = _SPECS[name]
    return _frame(s, system_id, component_id, s.flatten(fields), seq)


def parse(data: bytes, max_frames: int) -> list | None:
    """The messages of a datagram of clean sim-link frames, or None (then pymavlink must judge it)."""
    out: list[tuple] = []
    at, end = 0, len(data)
    crc16, by_id, new = _crc16, _BY_ID, tuple.__new__
    assert crc16 is not None  # callers check available() first
    while at < end:
        if end - at < HEADER_LEN + CRC_LEN or data[at] != MAGIC_V2 or data[at + 2] != 0:
            return None  # MAVLink 1, signed (or unknown incompat flags), garbage, truncated
        n = data[at + 1]
        stop = at + HEADER_LEN + n
        if stop + CRC_LEN > end:
            return None
        s = by_id.get(data[at + 7] | (data[at + 8] << 8) | (data[at + 9] << 16))
        if s is None:
            return None
        if crc16(s.extra_byte, crc16(data[at + 1 : stop], 0xFFFF)) != data[stop] | (data[stop + 1] << 8):
            return None
        if len(out) >= max_frames:
            return None  # pymavlink's path counts and reports what is dropped
        out.append(new(s.tuple, (data[at + 5], data[at + 6], *s.values(data[at + HEADER_LEN : stop]))))
        at = stop + CRC_LEN
    return out if out else None
