"""Mission files: QGC WPL 110 and .plan, read, written and round-tripped bit for bit."""

from __future__ import annotations

import json
import math
import struct
from dataclasses import astuple, replace

import pytest

from gcs_tools.client.missionfile import MissionFileError, load_mission, save_mission
from morph_core.errors import MorphError
from morph_core.mission_item import MissionItem

WAYPOINT, LOITER_TIME, RTL, DO_JUMP, DO_CHANGE_SPEED = 16, 19, 20, 177, 178
GLOBAL, MISSION, RELATIVE_ALT = 0, 2, 3

# As QGroundControl exports an ArduPlane mission (SITL's CMAC field): home first,
# with current=1; tab-separated.  One line mixes tabs and spaces on purpose.
SAMPLE_WPL = (
    "QGC WPL 110\n"
    "0\t1\t0\t16\t0\t0\t0\t0\t-35.363262\t149.165237\t584.090027\t1\n"
    "1\t0\t3\t16\t0.00000000\t0.00000000\t0.00000000\t0.00000000\t-35.35945400\t149.16479600\t100.000000\t1\n"
    "2\t0\t2\t178\t0.00000000\t20.00000000\t-1.00000000\t0.00000000\t0.00000000\t0.00000000\t0.000000\t1\n"
    "3 0\t3  19\t30.00000000\t0.00000000\t50.00000000\t1.00000000\t-35.36150700\t149.16120100\t120.000000\t1\n"
    "4\t0\t2\t20\t0\t0\t0\t0\t0\t0\t0\t1\n"
)
SAMPLE_ITEMS = [
    MissionItem(0, GLOBAL, WAYPOINT, current=1, x=-353632620, y=1491652370, z=584.090027),
    MissionItem(1, RELATIVE_ALT, WAYPOINT, x=-353594540, y=1491647960, z=100.0),
    MissionItem(2, MISSION, DO_CHANGE_SPEED, param2=20.0, param3=-1.0),
    MissionItem(
        3, RELATIVE_ALT, LOITER_TIME, param1=30.0, param3=50.0, param4=1.0, x=-353615070, y=1491612010, z=120.0
    ),
    MissionItem(4, MISSION, RTL),
]


def bits(item: MissionItem) -> tuple:
    """Every field, floats as their IEEE bytes: equality here is bit-for-bit (NaN included)."""
    return tuple(struct.pack("<d", v) if isinstance(v, float) else v for v in astuple(item))


def realistic_mission() -> list[MissionItem]:
    """Home, then a survey-like leg of waypoints with speed changes and timed loiters."""
    items = [MissionItem.from_float_position(0, GLOBAL, WAYPOINT, (0, 0, 0, 0), -35.3632621, 149.1652374, 584.09)]
    for k in range(1, 40):
        seq = len(items)
        if k % 7 == 0:
            items.append(MissionItem(seq, MISSION, DO_CHANGE_SPEED, param1=0.0, param2=30.0 + k / 3, param3=-1.0))
        elif k % 11 == 0:
            items.append(
                MissionItem.from_float_position(
                    seq,
                    RELATIVE_ALT,
                    LOITER_TIME,
                    (45.0, 0.0, -80.0, 1.0),
                    -35.3632621 + k * 1.234567e-4,
                    149.1652374 - k * 7.654321e-5,
                    150.0 + k * 0.1,
                )
            )
        else:
            items.append(
                MissionItem.from_float_position(
                    seq,
                    RELATIVE_ALT,
                    WAYPOINT,
                    (0.0, 0.0, 0.0, 0.0),
                    -35.3632621 + k * 1.234567e-4,
                    149.1652374 - k * 7.654321e-5,
                    100.0 + k / 7,
                )
            )
    return items


def test_sample_wpl_parses_to_expected_items(tmp_path):
    p = tmp_path / "cmac.waypoints"
    p.write_text(SAMPLE_WPL)
    assert load_mission(p) == SAMPLE_ITEMS


@pytest.mark.parametrize("name", ["m.waypoints", "m.txt", "m.mission"])
def test_wpl_round_trip_is_bit_exact(tmp_path, name):
    items = realistic_mission() + SAMPLE_ITEMS[1:]
    items = [it.renumbered(i) for i, it in enumerate(items)]
    p = save_mission(items, tmp_path / name)
    assert p.read_text().splitlines()[0] == "QGC WPL 110"
    back = load_mission(p)
    assert [bits(a) for a in back] == [bits(b) for b in items]


def test_plan_round_trip_is_bit_exact(tmp_path):
    items = realistic_mission()
    p = save_mission(items, tmp_path / "m.plan")
    back = load_mission(p)
    assert [bits(a) for a in back] == [bits(b) for b in items]


def test_plan_is_qgc_shaped(tmp_path):
    items = realistic_mission()
    doc = json.loads(save_mission(items, tmp_path / "m.plan", cruise_speed_m_s=33.0).read_text())
    assert doc["fileType"] == "Plan" and doc["version"] == 1 and "groundStation" in doc
    m = doc["mission"]
    assert (m["version"], m["firmwareType"], m["vehicleType"]) == (2, 3, 1)
    assert m["cruiseSpeed"] == 33.0 and "hoverSpeed" in m
    assert m["plannedHomePosition"] == [-35.3632621, 149.1652374, 584.09]
    assert len(m["items"]) == len(items) - 1
    assert [it["doJumpId"] for it in m["items"]] == list(range(1, len(items)))
    first = m["items"][0]
    assert first["type"] == "SimpleItem" and first["autoContinue"] is True
    assert first["params"][6] == pytest.approx(100 + 1 / 7)
    assert doc["geoFence"] == {"version": 2, "polygons": [], "circles": []}
    assert doc["rallyPoints"] == {"version": 2, "points": []}


def test_nan_params_survive_both_formats(tmp_path):
    items = [
        MissionItem(0, GLOBAL, WAYPOINT, x=-353632620, y=1491652370, z=584.0),
        MissionItem(1, RELATIVE_ALT, WAYPOINT, param1=math.nan, param4=math.nan, x=-353594540, y=1491647960, z=100.0),
    ]
    wpl = save_mission(items, tmp_path / "m.waypoints")
    assert "\tnan\t" in wpl.read_text()
    plan = save_mission(items, tmp_path / "m.plan")
    assert json.loads(plan.read_text())["mission"]["items"][0]["params"][:4] == [None, 0.0, 0.0, None]
    for p in (wpl, plan):
        assert [bits(a) for a in load_mission(p)] == [bits(b) for b in items]


def test_format_is_told_by_content(tmp_path):
    items = realistic_mission()
    plan_text = save_mission(items, tmp_path / "m.plan").read_text()
    disguised = tmp_path / "really_a_plan.waypoints"
    disguised.write_text(plan_text)
    assert load_mission(disguised) == items
    wpl_text = save_mission(items, tmp_path / "m.txt").read_text()
    disguised = tmp_path / "really_wpl.plan"
    disguised.write_text(wpl_text)
    assert load_mission(disguised) == items


PLAN = {
    "fileType": "Plan",
    "version": 1,
    "groundStation": "QGroundControl",
    "geoFence": {"circles": [], "polygons": [], "version": 2},
    "rallyPoints": {"points": [], "version": 2},
    "mission": {
        "cruiseSpeed": 15,
        "firmwareType": 3,
        "hoverSpeed": 5,
        "vehicleType": 1,
        "version": 2,
        "plannedHomePosition": [-35.363262, 149.165237, 584.09],
        "items": [
            {
                "autoContinue": True,
                "command": 16,
                "doJumpId": 5,
                "frame": 3,
                "type": "SimpleItem",
                "params": [0, 0, 0, None, -35.359454, 149.164796, 100],
                "AMSLAltAboveTerrain": None,
                "Altitude": 100,
                "AltitudeMode": 1,
            },
            {
                "autoContinue": True,
                "command": 178,
                "doJumpId": 6,
                "frame": 2,
                "type": "SimpleItem",
                "params": [1, 22.5, -1, 0, None, None, 0],
            },
            {
                "autoContinue": False,
                "command": 19,
                "doJumpId": 7,
                "frame": 3,
                "type": "SimpleItem",
                "params": [30, 0, 50, 1, -35.361507, 149.161201, 120],
            },
            {
                "autoContinue": True,
                "command": 177,
                "doJumpId": 8,
                "frame": 2,
                "type": "SimpleItem",
                "params": [5, 3, 0, 0, 0, 0, 0],
            },
        ],
    },
}


def write_plan(tmp_path, doc, name="m.plan"):
    p = tmp_path / name
    p.write_text(json.dumps(doc, indent=4))
    return p


def test_plan_home_becomes_item_0_and_items_follow_from_1(tmp_path):
    items = load_mission(write_plan(tmp_path, PLAN))
    assert [it.seq for it in items] == [0, 1, 2, 3, 4]
    home = items[0]
    assert (home.command, home.frame, home.x, home.y, home.z) == (WAYPOINT, GLOBAL, -353632620, 1491652370, 584.09)
    assert (home.param1, home.param2, home.param3, home.param4) == (0.0, 0.0, 0.0, 0.0)
    wp = items[1]
    assert (wp.frame, wp.x, wp.y, wp.z) == (RELATIVE_ALT, -353594540, 1491647960, 100.0)
    assert math.isnan(wp.param4) and wp.param1 == 0.0  # null param -> NaN
    speed = items[2]
    assert (speed.param1, speed.param2, speed.x, speed.y) == (1.0, 22.5, 0, 0)  # null x/y -> 0
    assert items[3].autocontinue == 0 and items[3].param1 == 30.0
    assert items[4].param1 == 1.0  # DO_JUMP to doJumpId 5 re-aimed at seq 1


def test_plan_complex_item_is_rejected_by_name(tmp_path):
    doc = json.loads(json.dumps(PLAN))
    doc["mission"]["items"].insert(1, {"type": "ComplexItem", "complexItemType": "survey", "version": 5})
    with pytest.raises(MissionFileError, match=r"mission\.items\[1\].*ComplexItem.*survey"):
        load_mission(write_plan(tmp_path, doc))


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda d: d["mission"].pop("plannedHomePosition"), "plannedHomePosition"),
        (lambda d: d["mission"]["items"][0]["params"].__setitem__(6, None), r"items\[0\].*params\[6\]"),
        (lambda d: d["mission"]["items"][2].__setitem__("frame", 42), r"items\[2\].*frame 42"),
        (lambda d: d["mission"]["items"][1]["params"].pop(), r"items\[1\]\.params.*7"),
        (lambda d: d["mission"].__setitem__("version", 1), "mission version 1"),
        (lambda d: d.__setitem__("fileType", "GeoFence"), "fileType"),
    ],
)
def test_bad_plans_are_rejected(tmp_path, mutate, match):
    doc = json.loads(json.dumps(PLAN))
    mutate(doc)
    with pytest.raises(MissionFileError, match=match):
        load_mission(write_plan(tmp_path, doc))


def test_broken_json_names_its_line(tmp_path):
    p = tmp_path / "m.plan"
    p.write_text('{\n  "fileType": "Plan",\n  "mission": {,\n}\n')
    with pytest.raises(MissionFileError, match="line 3"):
        load_mission(p)


def wpl_with(tmp_path, bad_line: str, at: int = 2):
    """The sample with its line number `at` (1-based, header is 1) replaced."""
    lines = SAMPLE_WPL.splitlines()
    lines[at - 1] = bad_line
    p = tmp_path / "bad.waypoints"
    p.write_text("\n".join(lines) + "\n")
    return p


@pytest.mark.parametrize(
    "at, bad, match",
    [
        (3, "1\t0\t3\t16\t0\t0\t0\t0\t-35.3\t149.1\t100", r"line 3: 11 fields, expected 12"),
        (4, "2\t0\t2\t178\t0\t20\t-1\t0\t0\t0\t0\t1\t7", r"line 4: 13 fields"),
        (3, "1\t0\t3\t16\t0\t0\t0\t0\t-35.3\t149.1\tnan\t1", r"line 3: altitude/z is nan"),
        (3, "1\t0\t3\t16\t0\t0\t0\t0\t-35.3\t149.1\tinf\t1", r"line 3: altitude/z is inf"),
        (3, "1\t0\t99\t16\t0\t0\t0\t0\t-35.3\t149.1\t100\t1", r"line 3: frame 99 is not a MAV_FRAME"),
        (3, "1\t0\t13\t16\t0\t0\t0\t0\t-35.3\t149.1\t100\t1", r"line 3: frame 13 is not a MAV_FRAME"),
        (3, "2\t0\t3\t16\t0\t0\t0\t0\t-35.3\t149.1\t100\t1", r"line 3: index 2, expected 1"),
        (2, "1\t1\t0\t16\t0\t0\t0\t0\t-35.3\t149.1\t584\t1", r"line 2: index 1, expected 0"),
        (3, "1\t0\t3\tsixteen\t0\t0\t0\t0\t-35.3\t149.1\t100\t1", r"line 3: .*integers"),
        (3, "1\t0\t3\t16\t0\t0\t0\t0\t-95.3\t149.1\t100\t1", r"line 3: latitude -95.3"),
        (1, "QGC WPL 120", r"line 1: header 'QGC WPL 120' is not supported"),
    ],
)
def test_bad_wpl_lines_name_their_line(tmp_path, at, bad, match):
    with pytest.raises(MissionFileError, match=match):
        load_mission(wpl_with(tmp_path, bad, at))


def test_not_a_mission_file(tmp_path):
    p = tmp_path / "notes.txt"
    p.write_text("lat,lon,alt\n1,2,3\n")
    with pytest.raises(MissionFileError, match="QGC WPL 110") as e:
        load_mission(p)
    assert isinstance(e.value, MorphError)
    with pytest.raises(MissionFileError, match="cannot read"):
        load_mission(tmp_path / "missing.waypoints")


def test_empty_wpl_is_an_empty_mission(tmp_path):
    p = tmp_path / "empty.waypoints"
    p.write_text("QGC WPL 110\n")
    assert load_mission(p) == []
    assert save_mission([], tmp_path / "again.waypoints").read_text() == "QGC WPL 110\n"


def test_plan_needs_a_home_item_0(tmp_path):
    items = realistic_mission()
    with pytest.raises(MissionFileError, match="item 0 .* home"):
        save_mission(items[1:], tmp_path / "m.plan")
    with pytest.raises(MissionFileError, match="at least item 0"):
        save_mission([], tmp_path / "m.plan")


def test_save_is_atomic_and_leaves_no_temp_files(tmp_path):
    items = realistic_mission()
    p = save_mission(items, tmp_path / "m.waypoints")
    before = p.read_text()
    bad = items[:3] + [replace(items[3], z=math.nan)]
    with pytest.raises(MissionFileError, match="item 3: altitude"):
        save_mission(bad, p)
    assert p.read_text() == before
    save_mission(items[:5], p)
    assert len(load_mission(p)) == 5
    assert sorted(f.name for f in tmp_path.iterdir()) == ["m.waypoints"]


def test_save_renumbers_in_list_order(tmp_path):
    items = [it.renumbered(10 + it.seq) for it in SAMPLE_ITEMS]
    back = load_mission(save_mission(items, tmp_path / "m.waypoints"))
    assert [it.seq for it in back] == [0, 1, 2, 3, 4]
    assert back == SAMPLE_ITEMS


def test_an_item_goes_on_the_wire_and_comes_back_bit_for_bit():
    """MissionItem.to_message and from_item_int, through pymavlink's packing: the vehicle's download answer
    and the client's upload are the one message."""
    from pymavlink.dialects.v20 import ardupilotmega as M

    mav, parser = M.MAVLink(None, 1, 1), M.MAVLink(None)
    for item in SAMPLE_ITEMS:
        msg = parser.parse_char(item.to_message(255, 190).pack(mav))
        assert msg.get_type() == "MISSION_ITEM_INT" and (msg.target_system, msg.target_component) == (255, 190)
        assert bits(replace(MissionItem.from_item_int(msg), z=item.z)) == bits(item)
        assert struct.pack("<f", msg.z) == struct.pack("<f", item.z)  # z travels as a float32
        legacy = parser.parse_char(item.to_message(255, 190, legacy=True).pack(mav))
        assert legacy.get_type() == "MISSION_ITEM" and legacy.mission_type == M.MAV_MISSION_TYPE_MISSION
        f32 = struct.Struct("<ff")
        assert f32.pack(legacy.x, legacy.y) == f32.pack(*item.float_position()), "degrees, as float32"
