"""Flight columns from a MAVLink telemetry log (.tlog), shaped like the plant's truth log.

So one plotting path (:func:`gcs_tools.plots.plot_flight`) serves both what the
plant says happened and what the ground station heard.

- :func:`load_tlog_series` (what ``morph-gcs plot`` draws): every quantity at
  its own samples, on the vehicle's clock (time_boot_ms) since the first
  arming. Telemetry is paced by the wall clock while lockstep runs many times
  faster, so a sample is seconds of flight apart: each one is placed at the
  vehicle time it describes (its own time_boot_ms / time_usec, or for
  VFR_HUD and SERVO_OUTPUT_RAW the vehicle time interpolated at its arrival
  from the ATTITUDE stream), never held onto another stream's instants
  (which drew a staircase).
- :func:`load_tlog_columns`: every column on the ATTITUDE time base by
  zero-order hold, which is what a ground station display shows at that
  instant.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from pymavlink import mavutil

from morph_core.errors import MorphError
from morph_core.gcs_wire import pwm_to_elevator, pwm_to_span, pwm_to_throttle
from morph_core.wire_units import mm_to_m
from sitl_plant.recorder import load_truth_log

FLIGHT_COLUMNS = (
    "time_s",
    "V_m_s",
    "alpha_rad",
    "theta_rad",
    "q_rad_s",
    "alt_m",
    "elevator_rad",
    "throttle_pct",
    "span",
)
# The messages read, and how many values each gives (see _values).
_MESSAGE_WIDTHS = {
    "ATTITUDE": 3,
    "VFR_HUD": 1,
    "GLOBAL_POSITION_INT": 2,
    "AOA_SSA": 2,
    "SERVO_OUTPUT_RAW": 3,
    "HEARTBEAT": 1,
    "MISSION_ITEM_REACHED": 1,
    "SYSTEM_TIME": 1,
    "COMMAND_ACK": 2,
}
_ARMED = 128  # MAV_MODE_FLAG_SAFETY_ARMED
_ARM_DISARM = 400  # MAV_CMD_COMPONENT_ARM_DISARM
_MESSAGE_TYPES = tuple(_MESSAGE_WIDTHS)
# Suffixes pymavlink would hand to a DataFlash reader instead of the tlog reader.
_DATAFLASH_SUFFIXES = (".bin", ".px4log")
_TRUTH_SUFFIXES = (".csv", ".npz")


class LogError(MorphError):
    """A flight log cannot be read as the columns a plot needs."""


def _pwm(decode, pwm_us: int) -> float:
    """A servo value in SI; 0 us means the channel is not output, so it is unknown."""
    return math.nan if pwm_us == 0 else decode(pwm_us)


def _values(msg) -> tuple[float, ...]:
    """The fields of one message this module uses, already in SI units."""
    kind = msg.get_type()
    if kind == "ATTITUDE":
        return (msg.pitch, msg.pitchspeed, msg.time_boot_ms / 1000.0)
    if kind == "VFR_HUD":
        return (msg.airspeed,)
    if kind == "GLOBAL_POSITION_INT":
        return (mm_to_m(msg.alt), msg.time_boot_ms / 1000.0)  # mm AMSL -> m; its vehicle time
    if kind == "AOA_SSA":
        return (math.radians(msg.AOA), msg.time_usec / 1e6)  # degrees -> rad; its vehicle time
    if kind == "HEARTBEAT":
        return (1.0 if msg.base_mode & _ARMED else 0.0,)
    if kind == "MISSION_ITEM_REACHED":
        return (float(msg.seq),)
    if kind == "SYSTEM_TIME":
        return (msg.time_boot_ms / 1000.0,)
    if kind == "COMMAND_ACK":
        return (float(msg.command), float(msg.result))
    return (
        _pwm(pwm_to_elevator, msg.servo2_raw),
        _pwm(pwm_to_throttle, msg.servo3_raw),
        _pwm(pwm_to_span, msg.servo5_raw),
    )


def _read(path: Path) -> dict[str, list[tuple]]:
    """(timestamp_s, sysid, values) per message type, in file order."""
    name = str(path)
    if path.suffix.lower() in _DATAFLASH_SUFFIXES:
        raise LogError(
            f"{path} looks like a DataFlash log (on-board {path.suffix}), not a "
            "MAVLink telemetry log; give the ground station's .tlog"
        )
    if ":" in name and path.suffix.lower() not in (".tlog", ".mavlink", ".raw", ".log"):
        # pymavlink would take "host:port"-like names for a UDP address.
        raise LogError(
            f"{path}: a ':' in the name makes pymavlink treat it as a network address; rename the file to end in .tlog"
        )
    conn = mavutil.mavlink_connection(name, dialect="ardupilotmega")
    try:
        if not isinstance(conn, mavutil.mavlogfile):
            raise LogError(f"{path} is not a MAVLink telemetry log (.tlog)")
        out: dict[str, list[tuple]] = {t: [] for t in _MESSAGE_TYPES}
        while True:
            msg = conn.recv_match(type=list(_MESSAGE_TYPES))
            if msg is None:
                break
            kind = msg.get_type()
            if kind == "SERVO_OUTPUT_RAW" and msg.port != 0:
                continue  # port 1 carries servos 9-16; ours are on port 0
            if kind == "HEARTBEAT" and msg.type == 6:
                continue  # MAV_TYPE_GCS: a ground station's own heartbeat
            out[kind].append((msg._timestamp, msg.get_srcSystem(), _values(msg)))
        return out
    finally:
        conn.close()


def _hold(t_src: np.ndarray, v_src: np.ndarray, t_out: np.ndarray) -> np.ndarray:
    """Zero-order hold: the last value at or before each output time; NaN before the first."""
    out = np.full(t_out.shape, np.nan)
    if t_src.size == 0:
        return out
    order = np.argsort(t_src, kind="stable")
    t_src, v_src = t_src[order], v_src[order]
    idx = np.searchsorted(t_src, t_out, side="right") - 1
    known = idx >= 0
    out[known] = v_src[idx[known]]
    return out


def _samples(path: Path) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], int]:
    """(timestamps, values) per message type of the vehicle that sent the first ATTITUDE, and its sysid."""
    if not path.is_file():
        raise LogError(f"telemetry log {path} does not exist or is not a file")
    try:
        samples = _read(path)
    except LogError:
        raise
    except OSError as e:
        raise LogError(f"cannot read telemetry log {path}: {e.strerror or e}") from e
    if not samples["ATTITUDE"]:
        raise LogError(
            f"{path} has no ATTITUDE messages: it is not a MAVLink telemetry log "
            "(.tlog), or the vehicle did not stream ATTITUDE (SR*_EXTRA1 rate 0)"
        )
    sysid = samples["ATTITUDE"][0][1]
    series = {}
    for kind, rows in samples.items():
        rows = [r for r in rows if r[1] == sysid]
        t = np.array([r[0] for r in rows], dtype=float)
        v = np.array([r[2] for r in rows], dtype=float).reshape(len(rows), _MESSAGE_WIDTHS[kind])
        series[kind] = (t, v)
    return series, sysid


def _armed_at(series, t: np.ndarray) -> np.ndarray:
    """Whether the vehicle was armed at each time ``t``, from its heartbeats (1 Hz).

    A heartbeat reports a change up to a second late, and in lockstep a second
    of wall time is many of flight: a change is dated to the accepted
    ARM_DISARM acknowledgement between the two heartbeats that show it, when
    the log has one. Before the first heartbeat the state is unknown: not armed.
    """
    t_hb, hb = series["HEARTBEAT"]
    order = np.argsort(t_hb, kind="stable")
    t_hb, armed = t_hb[order], hb[order, 0] == 1.0
    t_ack, ack = series["COMMAND_ACK"]
    arm_acks = np.sort(t_ack[(ack[:, 0] == _ARM_DISARM) & (ack[:, 1] == 0)]) if t_ack.size else t_ack
    change_t, change_to = [t_hb[0]], [armed[0]]
    for k in np.flatnonzero(armed[1:] != armed[:-1]) + 1:
        between = arm_acks[(arm_acks > t_hb[k - 1]) & (arm_acks <= t_hb[k])]
        change_t.append(between[-1] if between.size else t_hb[k])
        change_to.append(armed[k])
    idx = np.searchsorted(np.array(change_t), t, side="right") - 1
    return (idx >= 0) & np.array(change_to)[np.clip(idx, 0, None)]


def _arm_epoch_s(series) -> float:
    """The vehicle's boot time (s) at the log's first arming, else 0.

    The vehicle answers an arming with a SYSTEM_TIME just ahead of the accepted
    ARM_DISARM acknowledgement, and from then its boot clock follows simulated
    time step for step (before, while held, it ran on the wall clock): boot
    time minus this is the flight time, the truth log's time on a fresh SITL.
    """
    t_ack, ack = series["COMMAND_ACK"]
    t_st, st = series["SYSTEM_TIME"]
    if not t_ack.size or not t_st.size or not series["HEARTBEAT"][0].size:
        return 0.0
    acks = np.sort(t_ack[(ack[:, 0] == _ARM_DISARM) & (ack[:, 1] == 0)])
    armed = _armed_at(series, np.concatenate([acks - 1e-6, acks])).reshape(2, -1)
    for t, was, now in zip(acks, armed[0], armed[1]):
        before = np.flatnonzero(t_st <= t)
        if before.size and not was and now:
            return float(st[before[-1], 0])
    return 0.0


def load_tlog_columns(path: str | Path) -> dict[str, np.ndarray]:
    """A .tlog as the columns of :func:`gcs_tools.plots.plot_flight`, on the ATTITUDE time base.

    Only the vehicle that sent the first ATTITUDE is used (a tlog may also hold
    the ground station's own traffic).  ``time_s`` counts from the first message
    used.  A column whose message the log lacks (e.g. AOA_SSA) is all NaN, and
    the servo columns are NaN while the vehicle is disarmed (a disarmed
    vehicle reports its idle outputs, which are not flight data).
    """
    series, _ = _samples(Path(path))
    t_att, att = series["ATTITUDE"]
    order = np.argsort(t_att, kind="stable")
    t_att, att = t_att[order], att[order]
    t0 = min(t[0] for t, _ in series.values() if t.size)

    def held(kind: str, col: int = 0) -> np.ndarray:
        t, v = series[kind]
        return _hold(t, v[:, col], t_att)

    t_srv, srv = series["SERVO_OUTPUT_RAW"]
    if series["HEARTBEAT"][0].size:  # blank what was sent while disarmed, then hold
        srv = srv.copy()
        srv[~_armed_at(series, t_srv)] = np.nan
    servos = [_hold(t_srv, srv[:, k], t_att) for k in range(3)]
    return {
        "time_s": t_att - t0,
        # the vehicle's own clock from the first arming: simulated time (lockstep runs faster than the wall)
        "vehicle_time_s": att[:, 2] - _arm_epoch_s(series),
        "V_m_s": held("VFR_HUD"),
        "alpha_rad": held("AOA_SSA"),
        "theta_rad": att[:, 0].copy(),
        "q_rad_s": att[:, 1].copy(),
        "alt_m": held("GLOBAL_POSITION_INT"),
        "elevator_rad": servos[0],
        "throttle_pct": servos[1],
        "span": servos[2],
    }


def load_tlog_series(path: str | Path):
    """A .tlog as :class:`gcs_tools.plots.FlightSeries` on the vehicle's clock since the first arming.

    Each quantity keeps its own samples (see the module's docstring); the servo samples sent while
    disarmed are left out (idle outputs are not flight data)."""
    from ..plots import VEHICLE_CLOCK, FlightSeries

    series, _ = _samples(Path(path))
    epoch = _arm_epoch_s(series)
    t_att, att = series["ATTITUDE"]
    order = np.argsort(t_att, kind="stable")
    t_att, att = t_att[order], att[order]
    boot_att = att[:, 2]

    def at_arrival(t_wall: np.ndarray) -> np.ndarray:
        """The vehicle time at these tlog (wall) stamps, from the ATTITUDE stream around them."""
        return np.interp(t_wall, t_att, boot_att) if t_att.size > 1 else np.full(t_wall.shape, boot_att[0])

    out = {"theta_rad": (boot_att - epoch, att[:, 0]), "q_rad_s": (boot_att - epoch, att[:, 1])}
    t, v = series["GLOBAL_POSITION_INT"]
    out["alt_m"] = (v[:, 1] - epoch, v[:, 0])
    t, v = series["AOA_SSA"]
    out["alpha_rad"] = (v[:, 1] - epoch, v[:, 0])
    t, v = series["VFR_HUD"]
    out["V_m_s"] = (at_arrival(t) - epoch, v[:, 0])
    t, v = series["SERVO_OUTPUT_RAW"]
    keep = _armed_at(series, t) if series["HEARTBEAT"][0].size else np.ones(t.shape, bool)
    for k, key in enumerate(("elevator_rad", "throttle_pct", "span")):
        out[key] = (at_arrival(t[keep]) - epoch, v[keep, k])
    for key, (tt, vv) in out.items():  # in time order (streams interleave in a tlog)
        order = np.argsort(tt, kind="stable")
        out[key] = (tt[order], vv[order])
    return FlightSeries(out, VEHICLE_CLOCK)


def load_tlog_marks(path: str | Path) -> list[tuple[float, str]]:
    """(vehicle time s, label) of every MISSION_ITEM_REACHED in a .tlog, timed by the SYSTEM_TIME after it."""
    series, _ = _samples(Path(path))
    t_r, seqs = series["MISSION_ITEM_REACHED"]
    t_s, clock = series["SYSTEM_TIME"]
    epoch = _arm_epoch_s(series)
    marks = []
    for t, seq in zip(t_r, seqs[:, 0]):
        after = np.flatnonzero(t_s >= t)
        if after.size:
            marks.append((float(clock[after[0], 0]) - epoch, f"item {int(seq)}"))
    return marks


def marks_from_summary(path: str | Path) -> list[tuple[float, str]]:
    """(truth time s, label) of the items a ``morph-gcs fly --json`` summary reached: on the truth log's
    clock (``truth_time_s``; a summary of an older version has ``sim_time_s``, its flight time since the
    arming, which is the truth log's on a SITL that had not flown before)."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
        reached = doc["reached"]
        marks = []
        for r in reached:
            t = r.get("truth_time_s", r.get("sim_time_s"))
            if t is not None and math.isfinite(float(t)):
                marks.append((float(t), f"item {int(r['seq'])}"))
        return marks
    except OSError as e:
        raise LogError(f"cannot read summary {path}: {e.strerror or e}") from None
    except (ValueError, KeyError, TypeError, AttributeError):
        raise LogError(f'{path} is not a fly --json summary (needs a "reached" list of seq and truth_time_s)') from None


def load_flight_series(path: str | Path):
    """What ``morph-gcs plot`` draws: a .tlog on the vehicle's clock, a truth log on its own (truth time)."""
    from ..plots import TRUTH_CLOCK, FlightSeries

    path = Path(path)
    if path.suffix.lower() == ".tlog":
        return load_tlog_series(path)
    return FlightSeries.from_columns(load_flight_columns(path), TRUTH_CLOCK)


def load_flight_columns(path: str | Path) -> dict[str, np.ndarray]:
    """Columns from a ground-station .tlog or the plant's truth log (.csv/.npz), by suffix."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".tlog":
        return load_tlog_columns(path)
    if suffix in _TRUTH_SUFFIXES:
        if not path.is_file():
            raise LogError(f"truth log {path} does not exist or is not a file")
        try:
            cols = load_truth_log(path)
        except OSError as e:
            raise LogError(f"cannot read truth log {path}: {e.strerror or e}") from None
        except Exception as e:  # numpy's CSV and npz readers raise many kinds on a file that is not one
            raise LogError(f"{path} is not a plant truth log ({type(e).__name__}: {e})") from None
        lengths = {len(v) for v in cols.values()}
        if len(lengths) != 1 or lengths == {0} or not all(np.issubdtype(v.dtype, np.number) for v in cols.values()):
            raise LogError(f"{path} is not a plant truth log (no rows, or columns of unequal length)")
        return cols
    raise LogError(
        f"{path}: unknown log type {path.suffix!r}; give a telemetry log (.tlog) or a plant truth log (.csv or .npz)"
    )
