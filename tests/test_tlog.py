"""Telemetry logs: a synthetic .tlog read back into plot_flight's columns on the ATTITUDE clock."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from gcs_tools.client.tlog import FLIGHT_COLUMNS, LogError, load_flight_columns, load_tlog_columns
from gcs_tools.plots import plot_flight
from morph_core.gcs_wire import pwm_to_elevator
from sitl_plant.recorder import COLUMNS

EPOCH_US = 1_700_000_000_000_000  # tlog stamps are Unix-epoch microseconds
N_ATT = 20

# Send times (us after EPOCH_US), one schedule per stream.  Some coincide with an
# ATTITUDE on purpose: a value stamped at the same instant counts as "at or before".
ATT_US = [50_000 + 100_000 * i for i in range(N_ATT)]  # 10 Hz from 0.05 s
HUD_US = [250_000 * k for k in range(9)]  # 4 Hz from 0 s (first message)
GPI_US = [100_000 + 200_000 * k for k in range(10)]  # 5 Hz from 0.1 s
AOA_US = [300_000 + 1_000_000 * k for k in range(2)]  # 1 Hz from 0.3 s
SRV_US = [450_000 + 500_000 * k for k in range(4)]  # 2 Hz from 0.45 s


class TlogWriter:
    """Records as a ground station logs them: '>Q' microsecond stamp, then the packet."""

    def __init__(self, path):
        self.fh = open(path, "wb")  # noqa: SIM115 (the writer owns it; close() closes it)
        self.links = {}

    def write(self, t_us: int, msg, sysid: int = 1) -> None:
        mav = self.links.setdefault(sysid, mavlink.MAVLink(None, srcSystem=sysid, srcComponent=1))
        buf = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        self.fh.write(struct.pack(">Q", EPOCH_US + t_us) + buf)

    def close(self):
        self.fh.close()


def write_tlog(path, *, with_aoa=True, with_attitude=True):
    m = mavlink.MAVLink(None)
    events = []
    if with_attitude:
        events += [
            (t, m.attitude_encode(t // 1000, 0.01, 0.01 * i, 1.5, 0.0, -0.02 * i, 0.0), 1) for i, t in enumerate(ATT_US)
        ]
    events += [(t, m.vfr_hud_encode(30.0 + k, 29.0, 90, 55, 100.0, 0.5), 1) for k, t in enumerate(HUD_US)]
    events += [
        (t, m.global_position_int_encode(t // 1000, -353632620, 1491652370, 100_000 + 1000 * k, 5000, 0, 0, 0, 9000), 1)
        for k, t in enumerate(GPI_US)
    ]
    if with_aoa:
        events += [(t, m.aoa_ssa_encode(t, 2.0 + k, 0.0), 1) for k, t in enumerate(AOA_US)]
    events += [
        (t, m.servo_output_raw_encode(t, 0, 1500, 1500 + 50 * k, 1600 + 100 * k, 1500, 1250 + 250 * k, 0, 0, 0), 1)
        for k, t in enumerate(SRV_US)
    ]
    # Traffic that must be ignored: servos 9-16 (port 1), another vehicle, the GCS itself.
    events += [
        (460_000, m.servo_output_raw_encode(460_000, 1, *[1900] * 8), 1),
        (600_000, m.vfr_hud_encode(999.0, 0, 0, 0, 0, 0), 7),
        (0, m.heartbeat_encode(6, 8, 0, 0, 0, 3), 255),
    ]
    w = TlogWriter(path)
    for t, msg, sysid in sorted(events, key=lambda e: e[0]):
        w.write(t, msg, sysid)
    w.close()
    return path


def last_at_or_before(times_us, t_us):
    """Index of the last send time <= t_us, or None."""
    ks = [k for k, s in enumerate(times_us) if s <= t_us]
    return ks[-1] if ks else None


def test_columns_are_resampled_onto_attitude_by_zero_order_hold(tmp_path):
    c = load_tlog_columns(write_tlog(tmp_path / "flight.tlog"))
    assert set(c) == set(FLIGHT_COLUMNS) | {"vehicle_time_s"}
    assert all(v.shape == (N_ATT,) for v in c.values())
    # the vehicle's clock comes from ATTITUDE.time_boot_ms (ms, so to 1 ms)
    np.testing.assert_allclose(c["vehicle_time_s"], np.array(ATT_US) // 1000 / 1000.0, atol=1e-9)
    # time counts from the first message used (VFR_HUD at 0 s), not the first ATTITUDE
    np.testing.assert_allclose(c["time_s"], np.array(ATT_US) / 1e6, atol=1e-6)
    np.testing.assert_allclose(c["theta_rad"], 0.01 * np.arange(N_ATT), rtol=1e-6)
    np.testing.assert_allclose(c["q_rad_s"], -0.02 * np.arange(N_ATT), rtol=1e-6)
    for i, t in enumerate(ATT_US):
        k = last_at_or_before(HUD_US, t)
        assert c["V_m_s"][i] == 30.0 + k
        k = last_at_or_before(GPI_US, t)
        if k is None:
            assert math.isnan(c["alt_m"][i])
        else:
            assert c["alt_m"][i] == pytest.approx(100.0 + k)  # mm -> m
        k = last_at_or_before(AOA_US, t)
        if k is None:
            assert math.isnan(c["alpha_rad"][i])
        else:
            assert c["alpha_rad"][i] == pytest.approx(math.radians(2.0 + k))  # deg -> rad
        k = last_at_or_before(SRV_US, t)
        if k is None:
            assert all(math.isnan(c[n][i]) for n in ("elevator_rad", "throttle_pct", "span"))
        else:
            assert c["elevator_rad"][i] == pytest.approx(pwm_to_elevator(1500 + 50 * k))
            assert c["throttle_pct"][i] == pytest.approx(60.0 + 10.0 * k)
            assert c["span"][i] == pytest.approx(0.25 + 0.25 * k)


def test_spot_values_and_units(tmp_path):
    c = load_tlog_columns(write_tlog(tmp_path / "flight.tlog"))
    i = ATT_US.index(450_000)  # same instant as the first SERVO_OUTPUT_RAW
    assert c["V_m_s"][i] == 31.0  # HUD from 0.25 s held; 0.5 s not yet
    assert c["alt_m"][i] == pytest.approx(101.0)
    assert c["alpha_rad"][i] == pytest.approx(math.radians(2.0))
    assert (c["elevator_rad"][i], c["throttle_pct"][i], c["span"][i]) == (0.0, 60.0, 0.25)
    assert math.isnan(c["elevator_rad"][i - 1])
    assert c["V_m_s"][ATT_US.index(250_000)] == 31.0  # stamped at the same microsecond


def test_missing_aoa_gives_a_nan_column(tmp_path):
    c = load_tlog_columns(write_tlog(tmp_path / "flight.tlog", with_aoa=False))
    assert np.isnan(c["alpha_rad"]).all()
    assert np.isfinite(c["V_m_s"]).all()


def test_no_attitude_or_not_a_tlog_is_a_clear_error(tmp_path):
    with pytest.raises(LogError, match="no ATTITUDE"):
        load_tlog_columns(write_tlog(tmp_path / "quiet.tlog", with_attitude=False))
    text = tmp_path / "notes.tlog"
    text.write_text("this is not telemetry\n" * 50)
    with pytest.raises(LogError, match="not a MAVLink telemetry log"):
        load_tlog_columns(text)
    with pytest.raises(LogError, match="does not exist"):
        load_tlog_columns(tmp_path / "missing.tlog")
    dataflash = tmp_path / "00000001.BIN"
    dataflash.write_bytes(b"\xa3\x95\x80\x80" * 16)
    with pytest.raises(LogError, match="DataFlash"):
        load_tlog_columns(dataflash)


def test_plot_flight_draws_the_tlog(tmp_path):
    c = load_tlog_columns(write_tlog(tmp_path / "flight.tlog"))
    png = plot_flight(c, tmp_path / "plots" / "flight.png", "synthetic tlog")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_load_flight_columns_picks_the_reader_by_suffix(tmp_path):
    from_tlog = load_flight_columns(write_tlog(tmp_path / "flight.tlog"))
    assert from_tlog["time_s"].shape == (N_ATT,)
    truth = tmp_path / "truth.csv"
    rows = np.arange(3 * len(COLUMNS), dtype=float).reshape(3, len(COLUMNS))
    np.savetxt(truth, rows, delimiter=",", header=",".join(COLUMNS), comments="")
    from_truth = load_flight_columns(truth)
    np.testing.assert_array_equal(from_truth["time_s"], rows[:, 0])
    assert set(FLIGHT_COLUMNS) <= set(from_truth)
    with pytest.raises(LogError, match="unknown log type"):
        load_flight_columns(tmp_path / "flight.ulg")


def write_armed_tlog(path, acks=False):
    """ATTITUDE and servos at 10 Hz for 2 s; heartbeats say armed from 0.6 s to 1.4 s; item 3 reached at 0.7 s.
    ``acks``: the arm and disarm were acknowledged at 0.45 s and 1.55 s (heartbeats come only at 5 Hz)."""
    m = mavlink.MAVLink(None)
    events = []
    for i in range(20):
        t = 100_000 * i
        events.append((t, m.attitude_encode(t // 1000, 0, 0.1, 0, 0, 0, 0), 1))
        events.append((t + 1, m.servo_output_raw_encode(t, 0, 1500, 1500, 1000, 1500, 1500, 0, 0, 0), 1))
    for k, armed in enumerate([0, 0, 0, 1, 1, 1, 1, 1, 0, 0]):  # 5 Hz heartbeats
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        events.append((200_000 * k + 2, m.heartbeat_encode(1, 3, base, 10, 4), 1))
    if acks:
        events += [
            (450_000, m.command_ack_encode(400, 0), 1),
            (1_550_000, m.command_ack_encode(400, 0), 1),
            (1_000_000, m.command_ack_encode(400, 4), 1),
        ]  # a refused one changes nothing
    events.append((700_003, m.mission_item_reached_encode(3), 1))
    events.append((710_000, m.system_time_encode(0, 12_345), 1))
    w = TlogWriter(path)
    for t, msg, sysid in sorted(events, key=lambda e: e[0]):
        w.write(t, msg, sysid)
    w.close()
    return path


@pytest.mark.parametrize("acks,first,last", [(False, 0.8, 1.7), (True, 0.6, 1.6)])
def test_servo_values_of_a_disarmed_vehicle_are_not_flight_data(tmp_path, acks, first, last):
    """A disarmed vehicle reports idle outputs (elevator centred, throttle 0): the plot must not draw them,
    nor hold the last idle value into the flight. Each servo sample is judged at the time it was sent (just
    after its ATTITUDE), by the heartbeats, or by the arm/disarm acknowledgement when the log has it."""
    c = load_tlog_columns(write_armed_tlog(tmp_path / "armed.tlog", acks))
    t = np.round(c["time_s"], 3)
    armed = (t >= first) & (t <= last)
    for name in ("elevator_rad", "throttle_pct", "span"):
        assert np.isfinite(c[name][armed]).all() and np.isnan(c[name][~armed]).all(), (name, t[np.isfinite(c[name])])
    assert np.isfinite(c["theta_rad"]).all()  # states are flight data armed or not


def test_reached_items_are_marked_at_the_vehicle_time_that_follows_them(tmp_path):
    from gcs_tools.client.tlog import load_tlog_marks, marks_from_summary

    assert load_tlog_marks(write_armed_tlog(tmp_path / "armed.tlog")) == [(12.345, "item 3")]
    summary = tmp_path / "summary.json"
    summary.write_text('{"reached": [{"seq": 2, "sim_time_s": 4.5}, {"seq": 3, "sim_time_s": null}]}')
    assert marks_from_summary(summary) == [(4.5, "item 2")]
    for bad in ('{"reached": 3}', "[]", "not json", '{"reached": [{"seq": "x", "sim_time_s": 1}]}'):
        summary.write_text(bad)
        with pytest.raises(LogError, match="not a fly --json summary"):
            marks_from_summary(summary)


def test_vehicle_time_counts_from_the_arming(tmp_path):
    """Held before arming, the vehicle's boot clock ran on the wall clock; from the arming it follows
    simulated time. The SYSTEM_TIME the vehicle sends just ahead of the accepted arm ACK dates the
    arming, so the tlog's vehicle time (and its item marks) are flight time, like the truth log's."""
    from gcs_tools.client.tlog import load_tlog_marks

    path = write_armed_tlog(tmp_path / "armed.tlog", acks=False)
    m = mavlink.MAVLink(None)
    w = TlogWriter(tmp_path / "epoch.tlog")
    events = []
    for i in range(20):
        t = 100_000 * i
        events.append((t, m.attitude_encode(5_000 + t // 1000, 0, 0.1, 0, 0, 0, 0), 1))
    for k, armed in enumerate([0, 0, 0, 1, 1, 1, 1, 1, 1, 1]):
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
        events.append((200_000 * k + 2, m.heartbeat_encode(1, 3, base, 10, 4), 1))
    events += [
        (449_999, m.system_time_encode(0, 5_450), 1),
        (450_000, m.command_ack_encode(400, 0), 1),
        (300_000, m.system_time_encode(0, 5_300), 1),  # streamed before: not the arming
        (700_003, m.mission_item_reached_encode(3), 1),
        (710_000, m.system_time_encode(0, 5_700), 1),
    ]
    for t, msg, sysid in sorted(events, key=lambda e: e[0]):
        w.write(t, msg, sysid)
    w.close()
    c = load_tlog_columns(tmp_path / "epoch.tlog")
    np.testing.assert_allclose(c["vehicle_time_s"], np.arange(20) * 0.1 - 0.45, atol=1e-9)
    assert load_tlog_marks(tmp_path / "epoch.tlog") == [(pytest.approx(0.25), "item 3")]
    # no arm acknowledgement in the log: the boot clock as it is
    assert load_tlog_marks(path) == [(12.345, "item 3")]


def test_series_keep_each_stream_at_its_own_samples_on_the_vehicle_clock(tmp_path):
    """No staircase: telemetry paced by the wall clock is drawn at the vehicle times it describes, each stream
    with its own samples (its own time_boot_ms / time_usec, or VFR_HUD's arrival mapped through ATTITUDE's),
    instead of held onto the ATTITUDE instants."""
    from gcs_tools.client.tlog import load_flight_series, load_tlog_series

    s = load_tlog_series(write_tlog(tmp_path / "flight.tlog"))
    assert s.clock == "vehicle time since arming (s)"
    t_alt, alt = s.series["alt_m"]
    np.testing.assert_allclose(t_alt, np.array(GPI_US) / 1e6)  # GLOBAL_POSITION_INT's own clock
    np.testing.assert_allclose(alt, 100.0 + np.arange(len(GPI_US)))
    t_alpha, _ = s.series["alpha_rad"]
    np.testing.assert_allclose(t_alpha, np.array(AOA_US) / 1e6)  # AOA_SSA's time_usec
    t_v, v = s.series["V_m_s"]
    assert len(v) == len(HUD_US), "VFR_HUD held onto another stream's instants"
    att_boot = np.array(ATT_US) // 1000 / 1000.0
    inside = (np.array(HUD_US) >= ATT_US[0]) & (np.array(HUD_US) <= ATT_US[-1])
    np.testing.assert_allclose(t_v[inside], np.interp(np.array(HUD_US)[inside], ATT_US, att_boot), atol=1e-6)
    assert load_flight_series(tmp_path / "flight.tlog").clock == s.clock
