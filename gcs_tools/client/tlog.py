"""Flight columns from a MAVLink telemetry log (.tlog), shaped like the plant's truth log.

So one plotting path (:func:`gcs_tools.plots.plot_flight`) serves both what the
plant says happened and what the ground station heard.  Telemetry streams
arrive at different rates; every column is put on the ATTITUDE time base by
zero-order hold, which is what a ground station display shows at that instant.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from pymavlink import mavutil

from morph_core.errors import MorphError
from morph_core.gcs_wire import pwm_to_elevator, pwm_to_span, pwm_to_throttle
from sitl_plant.recorder import load_truth_log

FLIGHT_COLUMNS = ("time_s", "V_m_s", "alpha_rad", "theta_rad", "q_rad_s", "alt_m",
                  "elevator_rad", "throttle_pct", "span")
# The messages read, and how many values each gives (see _values).
_MESSAGE_WIDTHS = {"ATTITUDE": 3, "VFR_HUD": 1, "GLOBAL_POSITION_INT": 1, "AOA_SSA": 1,
                   "SERVO_OUTPUT_RAW": 3}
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
        return (msg.alt / 1000.0,)                      # mm AMSL -> m
    if kind == "AOA_SSA":
        return (math.radians(msg.AOA),)                 # degrees -> rad
    return (_pwm(pwm_to_elevator, msg.servo2_raw), _pwm(pwm_to_throttle, msg.servo3_raw),
            _pwm(pwm_to_span, msg.servo5_raw))


def _read(path: Path) -> dict[str, list[tuple]]:
    """(timestamp_s, sysid, values) per message type, in file order."""
    name = str(path)
    if path.suffix.lower() in _DATAFLASH_SUFFIXES:
        raise LogError(f"{path} looks like a DataFlash log (on-board {path.suffix}), not a "
                       "MAVLink telemetry log; give the ground station's .tlog")
    if ":" in name and path.suffix.lower() not in (".tlog", ".mavlink", ".raw", ".log"):
        # pymavlink would take "host:port"-like names for a UDP address.
        raise LogError(f"{path}: a ':' in the name makes pymavlink treat it as a network "
                       "address; rename the file to end in .tlog")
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


def load_tlog_columns(path: str | Path) -> dict[str, np.ndarray]:
    """A .tlog as the columns of :func:`gcs_tools.plots.plot_flight`, on the ATTITUDE time base.

    Only the vehicle that sent the first ATTITUDE is used (a tlog may also hold
    the ground station's own traffic).  ``time_s`` counts from the first message
    used.  A column whose message the log lacks (e.g. AOA_SSA) is all NaN.
    """
    path = Path(path)
    if not path.is_file():
        raise LogError(f"telemetry log {path} does not exist or is not a file")
    try:
        samples = _read(path)
    except LogError:
        raise
    except OSError as e:
        raise LogError(f"cannot read telemetry log {path}: {e.strerror or e}") from e
    if not samples["ATTITUDE"]:
        raise LogError(f"{path} has no ATTITUDE messages: it is not a MAVLink telemetry log "
                       "(.tlog), or the vehicle did not stream ATTITUDE (SR*_EXTRA1 rate 0)")
    sysid = samples["ATTITUDE"][0][1]
    series = {}
    for kind, rows in samples.items():
        rows = [r for r in rows if r[1] == sysid]
        t = np.array([r[0] for r in rows], dtype=float)
        v = np.array([r[2] for r in rows], dtype=float).reshape(len(rows), _MESSAGE_WIDTHS[kind])
        series[kind] = (t, v)
    t_att, att = series["ATTITUDE"]
    order = np.argsort(t_att, kind="stable")
    t_att, att = t_att[order], att[order]
    t0 = min(t[0] for t, _ in series.values() if t.size)

    def held(kind: str, col: int = 0) -> np.ndarray:
        t, v = series[kind]
        return _hold(t, v[:, col], t_att)

    return {
        "time_s": t_att - t0,
        # the vehicle's own clock; in this SITL it is simulated time (lockstep runs faster than the wall)
        "vehicle_time_s": att[:, 2].copy(),
        "V_m_s": held("VFR_HUD"),
        "alpha_rad": held("AOA_SSA"),
        "theta_rad": att[:, 0].copy(),
        "q_rad_s": att[:, 1].copy(),
        "alt_m": held("GLOBAL_POSITION_INT"),
        "elevator_rad": held("SERVO_OUTPUT_RAW", 0),
        "throttle_pct": held("SERVO_OUTPUT_RAW", 1),
        "span": held("SERVO_OUTPUT_RAW", 2),
    }


def load_flight_columns(path: str | Path) -> dict[str, np.ndarray]:
    """Columns from a ground-station .tlog or the plant's truth log (.csv/.npz), by suffix."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".tlog":
        return load_tlog_columns(path)
    if suffix in _TRUTH_SUFFIXES:
        if not path.is_file():
            raise LogError(f"truth log {path} does not exist or is not a file")
        return load_truth_log(path)
    raise LogError(f"{path}: unknown log type {path.suffix!r}; give a telemetry log (.tlog) "
                   "or a plant truth log (.csv or .npz)")
