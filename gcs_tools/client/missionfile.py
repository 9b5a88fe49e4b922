"""Mission files as QGroundControl writes them: "QGC WPL 110" text and ``.plan`` JSON.

Both load into :class:`~morph_core.mission_item.MissionItem` lists numbered
from 0, where item 0 is the home position (the ArduPilot convention), so a
list loaded here uploads as-is.

NaN rule.  A NaN in param1..param4 means "unused" (MAVLink's convention).
It is written as ``nan`` in WPL files (what MAVProxy writes, and what
``float()`` reads back) and as ``null`` in ``.plan`` files (what QGC writes);
both load back as NaN.  NaN is never allowed in z (altitude) or x/y.  Floats
are written with ``repr`` and lat/lon as ``x / 1e7`` degrees, so
``load_mission(save_mission(items))`` gives back equal items.  What a
``.plan`` cannot hold, and so does not survive a round trip through one:
the ``current`` flags (loaded as 0) and item 0's params and flags (home is
stored only as ``plannedHomePosition``; it loads as a NAV_WAYPOINT in
MAV_FRAME_GLOBAL with zero params).
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from morph_core.atomic import write_atomic
from morph_core.errors import MorphError
from morph_core.mission_item import GLOBAL_FRAMES, MissionItem

WPL_HEADER = "QGC WPL 110"
WPL_FIELDS = 12
# MAV_FRAME values a mission item may use: every named frame but the
# reserved placeholders and the enum's end marker.
VALID_FRAMES = frozenset(
    v for v, e in mavlink.enums["MAV_FRAME"].items() if not e.name.endswith("_ENUM_END") and "RESERVED" not in e.name
)
PLAN_FIRMWARE_ARDUPILOT = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA  # 3
PLAN_VEHICLE_FIXED_WING = mavlink.MAV_TYPE_FIXED_WING  # 1
DEFAULT_CRUISE_SPEED_M_S = 35.0  # the airframe's trim airspeed (paper Sec. V)
DEFAULT_HOVER_SPEED_M_S = 5.0  # QGC's default; unused by a fixed wing


class MissionFileError(MorphError):
    """A mission file cannot be read or written; the message says where and why."""


# ---------------------------------------------------------------- loading


def load_mission(path: str | Path) -> list[MissionItem]:
    """Read a QGC WPL 110 or ``.plan`` file; the format is told by content, not name."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise MissionFileError(f"cannot read mission file {path}: {e.strerror or e}") from e
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise MissionFileError(
            f"{path}: not a text file (byte {e.start} is not UTF-8); expected a QGC WPL 110 or .plan mission"
        ) from e
    head = text.lstrip()
    if head.startswith("QGC WPL"):
        return _parse_wpl(text, path)
    if head.startswith("{"):
        return _parse_plan(text, path)
    raise MissionFileError(
        f"{path}: not a mission file: expected a first line {WPL_HEADER!r} or QGroundControl .plan JSON"
    )


def _check_frame(frame: int, where: str) -> None:
    if frame not in VALID_FRAMES:
        raise MissionFileError(
            f"{where}: frame {frame} is not a MAV_FRAME value "
            f"(valid: {', '.join(str(f) for f in sorted(VALID_FRAMES))})"
        )


def _check_command(command: int, where: str) -> None:
    if not 0 <= command <= 0xFFFF:
        raise MissionFileError(f"{where}: command {command} is outside 0..65535 (MAV_CMD is uint16)")


def _check_position(frame: int, x: float, y: float, z: float, where: str) -> None:
    if not math.isfinite(z):
        raise MissionFileError(f"{where}: altitude/z is {z}; it must be a finite number")
    if not (math.isfinite(x) and math.isfinite(y)):
        raise MissionFileError(f"{where}: x/y ({x}, {y}) must be finite numbers")
    if frame in GLOBAL_FRAMES and not (-90.0 <= x <= 90.0 and -180.0 <= y <= 180.0):
        raise MissionFileError(
            f"{where}: latitude {x} / longitude {y} out of range (latitude -90..90, longitude -180..180 degrees)"
        )


def _parse_wpl(text: str, path: Path) -> list[MissionItem]:
    lines = text.splitlines()
    first = next(i for i, ln in enumerate(lines) if ln.strip())
    header = lines[first].strip()
    if header.split() != WPL_HEADER.split():
        raise MissionFileError(f"{path} line {first + 1}: header {header!r} is not supported; only {WPL_HEADER!r} is")
    items: list[MissionItem] = []
    for lineno, line in enumerate(lines[first + 1 :], start=first + 2):
        fields = line.split()
        if not fields:
            continue  # blank lines (e.g. a trailing newline) carry nothing
        where = f"{path} line {lineno}"
        if len(fields) != WPL_FIELDS:
            raise MissionFileError(
                f"{where}: {len(fields)} fields, expected {WPL_FIELDS} (INDEX CURRENT FRAME "
                "COMMAND P1 P2 P3 P4 X/LAT Y/LON Z/ALT AUTOCONTINUE)"
            )
        try:
            index, current, frame, command = (int(f) for f in fields[0:4])
            autocontinue = int(fields[11])
        except ValueError as e:
            raise MissionFileError(
                f"{where}: INDEX, CURRENT, FRAME, COMMAND and AUTOCONTINUE must be integers ({e})"
            ) from e
        try:
            p1, p2, p3, p4, x, y, z = (float(f) for f in fields[4:11])
        except ValueError as e:
            raise MissionFileError(f"{where}: params, x, y and z must be numbers ({e})") from e
        if index != len(items):
            raise MissionFileError(
                f"{where}: index {index}, expected {len(items)}; items must be numbered 0, 1, 2, ... in file order"
            )
        for name, flag in (("CURRENT", current), ("AUTOCONTINUE", autocontinue)):
            if flag not in (0, 1):
                raise MissionFileError(f"{where}: {name} is {flag}; it must be 0 or 1")
        _check_frame(frame, where)
        _check_command(command, where)
        _check_position(frame, x, y, z, where)
        items.append(
            MissionItem.from_float_position(
                index, frame, command, (p1, p2, p3, p4), x, y, z, current=current, autocontinue=autocontinue
            )
        )
    return items


def _number(value, what: str, *, allow_null: bool = False) -> float:
    """A JSON number as float; ``null`` -> NaN when allowed.  Booleans are not numbers."""
    if value is None and allow_null:
        return math.nan
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise MissionFileError(f"{what} is {value!r}; expected a number")
    return float(value)


def _integer(value, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise MissionFileError(f"{what} is {value!r}; expected an integer")
    return value


def _parse_plan(text: str, path: Path) -> list[MissionItem]:
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise MissionFileError(f"{path} line {e.lineno} column {e.colno}: not valid JSON ({e.msg})") from e
    if not isinstance(doc, dict) or doc.get("fileType") != "Plan":
        raise MissionFileError(f'{path}: JSON but not a QGroundControl plan (fileType must be "Plan")')
    mission = doc.get("mission")
    if not isinstance(mission, dict):
        raise MissionFileError(f'{path}: plan has no "mission" object')
    if mission.get("version") != 2:
        raise MissionFileError(
            f"{path}: mission version {mission.get('version')!r} is not "
            "supported; re-save the plan with a current QGroundControl "
            "(mission version 2)"
        )
    home = mission.get("plannedHomePosition")
    if not isinstance(home, list) or len(home) != 3:
        raise MissionFileError(f"{path}: mission.plannedHomePosition must be [lat, lon, alt]; it becomes item 0 (home)")
    where = f"{path}: mission.plannedHomePosition"
    lat, lon, alt = (_number(v, where) for v in home)
    _check_position(mavlink.MAV_FRAME_GLOBAL, lat, lon, alt, where)
    items = [
        MissionItem.from_float_position(
            0, mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_CMD_NAV_WAYPOINT, (0.0, 0.0, 0.0, 0.0), lat, lon, alt
        )
    ]
    raw_items = mission.get("items", [])
    if not isinstance(raw_items, list):
        raise MissionFileError(f"{path}: mission.items must be a list")
    jump_ids: dict[int, int] = {}  # doJumpId -> seq, to re-aim DO_JUMPs
    for i, raw in enumerate(raw_items):
        where = f"{path}: mission.items[{i}]"
        if not isinstance(raw, dict):
            raise MissionFileError(f"{where} is not an object")
        kind = raw.get("type")
        if kind == "ComplexItem":
            raise MissionFileError(
                f"{where} is a ComplexItem ({raw.get('complexItemType', 'unknown type')!r}); "
                "only SimpleItem is supported: in QGroundControl, save the mission as a "
                "WPL (.waypoints) file, which expands surveys and patterns into waypoints"
            )
        if kind != "SimpleItem":
            raise MissionFileError(f'{where} has type {kind!r}; expected "SimpleItem"')
        command = _integer(raw.get("command"), f"{where}.command")
        frame = _integer(raw.get("frame"), f"{where}.frame")
        params = raw.get("params")
        if not isinstance(params, list) or len(params) != 7:
            raise MissionFileError(f"{where}.params must be a list of 7 values (null = unused)")
        p4 = [_number(v, f"{where}.params[{k}]", allow_null=True) for k, v in enumerate(params[:4])]
        x = 0.0 if params[4] is None else _number(params[4], f"{where}.params[4]")
        y = 0.0 if params[5] is None else _number(params[5], f"{where}.params[5]")
        if params[6] is None:
            raise MissionFileError(f"{where}.params[6] (altitude/z) is null; it must be a number")
        z = _number(params[6], f"{where}.params[6]")
        auto = raw.get("autoContinue", True)
        if auto not in (True, False, 0, 1):
            raise MissionFileError(f"{where}.autoContinue is {auto!r}; expected true or false")
        _check_frame(frame, where)
        _check_command(command, where)
        _check_position(frame, x, y, z, where)
        seq = len(items)
        if "doJumpId" in raw:
            jump_ids[_integer(raw["doJumpId"], f"{where}.doJumpId")] = seq
        items.append(MissionItem.from_float_position(seq, frame, command, p4, x, y, z, autocontinue=int(auto)))
    return _reaim_jumps(items, jump_ids)


def _reaim_jumps(items: list[MissionItem], jump_ids: dict[int, int]) -> list[MissionItem]:
    """In a .plan a DO_JUMP's param1 names a doJumpId; on the wire it is a sequence number.

    QGroundControl translates the same way when it loads a plan.  A target that
    no item carries is left as written (the vehicle will reject it on upload).
    """
    out = []
    for item in items:
        target = item.param1
        if (
            item.command == mavlink.MAV_CMD_DO_JUMP
            and math.isfinite(target)
            and target == int(target)
            and int(target) in jump_ids
        ):
            item = replace(item, param1=float(jump_ids[int(target)]))
        out.append(item)
    return out


# ---------------------------------------------------------------- saving


def save_mission(
    items: list[MissionItem],
    path: str | Path,
    *,
    cruise_speed_m_s: float = DEFAULT_CRUISE_SPEED_M_S,
    hover_speed_m_s: float = DEFAULT_HOVER_SPEED_M_S,
) -> Path:
    """Write ``.plan`` JSON for a ``.plan`` suffix, else QGC WPL 110; atomically.

    Items are written in list order and numbered from 0 whatever their seq.
    The speeds only fill the .plan header fields QGroundControl expects.
    """
    path = Path(path)
    items = list(items)
    for i, item in enumerate(items):
        if item.mission_type != mavlink.MAV_MISSION_TYPE_MISSION:
            raise MissionFileError(
                f"item {i} has mission_type {item.mission_type}; mission "
                "files hold only mission items (not fence or rally points)"
            )
        if not math.isfinite(item.z):
            raise MissionFileError(f"item {i}: altitude/z is {item.z}; it must be finite")
    if path.suffix.lower() == ".plan":
        text = _format_plan(items, cruise_speed_m_s, hover_speed_m_s)
    else:
        text = _format_wpl(items)
    write_atomic(path, text.encode("utf-8"))
    return path


def _format_wpl(items: list[MissionItem]) -> str:
    lines = [WPL_HEADER]
    for i, it in enumerate(items):
        x, y = it.float_position()
        fields = [
            str(i),
            str(it.current),
            str(it.frame),
            str(it.command),
            *(repr(float(p)) for p in (it.param1, it.param2, it.param3, it.param4)),
            repr(x),
            repr(y),
            repr(float(it.z)),
            str(it.autocontinue),
        ]
        lines.append("\t".join(fields))
    return "\n".join(lines) + "\n"


def _plan_param(value: float, what: str):
    if math.isnan(value):
        return None
    if not math.isfinite(value):
        raise MissionFileError(f"{what} is {value}; a .plan (JSON) cannot hold infinity")
    return float(value)


def _format_plan(items: list[MissionItem], cruise_speed_m_s: float, hover_speed_m_s: float) -> str:
    if not items:
        raise MissionFileError("a .plan needs at least item 0, the home position")
    home = items[0]
    # GLOBAL and GLOBAL_INT say the same (absolute altitude); only the wire encoding differs.
    if home.command != mavlink.MAV_CMD_NAV_WAYPOINT or home.frame not in (
        mavlink.MAV_FRAME_GLOBAL,
        mavlink.MAV_FRAME_GLOBAL_INT,
    ):
        raise MissionFileError(
            f"item 0 (command {home.command}, frame {home.frame}) must be the home position, "
            "a MAV_CMD_NAV_WAYPOINT (16) in MAV_FRAME_GLOBAL (0): a .plan stores home only as "
            "plannedHomePosition; insert a home item or save as WPL instead"
        )
    plan_items = []
    for seq, it in enumerate(items[1:], start=1):
        x, y = it.float_position()
        params = [
            _plan_param(p, f"item {seq} param{k + 1}")
            for k, p in enumerate((it.param1, it.param2, it.param3, it.param4))
        ]
        plan_items.append(
            {
                "autoContinue": bool(it.autocontinue),
                "command": it.command,
                "doJumpId": seq,
                "frame": it.frame,
                "params": params + [x, y, float(it.z)],
                "type": "SimpleItem",
            }
        )
    lat, lon = home.float_position()
    doc = {
        "fileType": "Plan",
        "geoFence": {"circles": [], "polygons": [], "version": 2},
        "groundStation": "morph-gcs",
        "mission": {
            "cruiseSpeed": float(cruise_speed_m_s),
            "firmwareType": PLAN_FIRMWARE_ARDUPILOT,
            "hoverSpeed": float(hover_speed_m_s),
            "items": plan_items,
            "plannedHomePosition": [lat, lon, float(home.z)],
            "vehicleType": PLAN_VEHICLE_FIXED_WING,
            "version": 2,
        },
        "rallyPoints": {"points": [], "version": 2},
        "version": 1,
    }
    return json.dumps(doc, indent=4, allow_nan=False) + "\n"
