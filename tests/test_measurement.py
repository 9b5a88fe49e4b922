"""The measured drift y: from the body specific force (V', alpha') and the derivative, against the truth;
flight logs and datasets that keep (or predate) the specific-force columns; hostile dataset files."""

import io
import json
import math
from dataclasses import replace

import numpy as np
import pytest

from autopilot import DEFAULT_AIRFRAME, data_path
from autopilot.controllers import FlightTarget
from autopilot.controllers.lqr import LqrFixedSpan
from autopilot.flightlog import COLUMNS, REQUIRED_COLUMNS, FlightLog, flight_row, load_flight_log
from autopilot.learning.dataset import (
    DatasetError,
    derivative_from_specific_force,
    load_dataset,
    measurement_notice,
    measurement_of,
    samples_from_flight,
    save_span,
)
from autopilot.trim_cache import TrimCache
from gcs_tools.cli import main as gcs
from morph_core.airframe import load_airframe
from morph_core.longitudinal import derivatives, drift, specific_force_body
from morph_core.simlink import ActuatorCommand, decode_state, encode_state, new_mavlink, parse_datagram
from sitl_plant.plant import Plant
from sitl_plant.settings import load_settings

XI = 0.4
SENSOR_NOISE = dict(airspeed_m_s=0.1, alpha_rad=0.002, theta_rad=0.001, q_rad_s=0.002, alt_m=0.2)


@pytest.fixture(scope="module")
def design():
    return load_airframe(data_path(DEFAULT_AIRFRAME))


def test_specific_force_identities_give_the_equations_of_motion(airframe):
    """Body axes, z down: the two rows recovered from (a_x, a_z) are eq. (1)'s V' and alpha'."""
    rng = np.random.default_rng(0)
    for _ in range(50):
        x = (
            rng.uniform(30, 55),
            rng.uniform(-0.1, 0.2),
            rng.uniform(-0.2, 0.3),
            rng.uniform(-0.2, 0.2),
            rng.uniform(4800, 5200),
        )
        de, dt, xi = rng.uniform(-0.7, 0.7), rng.uniform(0, 100), rng.uniform(0, 1)
        ax, _, az = specific_force_body(airframe, x, de, dt, xi)
        got = derivative_from_specific_force(airframe, np.array([x]), np.array([[ax, az]]))[0]
        want = derivatives(airframe, x, de, dt, xi)[:2]
        assert got == pytest.approx(want, rel=1e-12, abs=1e-12)


def recorded_flight(airframe, design, sensor_noise=None, steps=3000, seed=3, log=None):
    """An excited fixed-span flight, every step through the sim link's MAVLink encoding (its quanta
    included), as flight-log columns, plus the plant's true state at each row."""
    settings = load_settings()
    if sensor_noise:
        settings = settings.with_changes(noise=replace(settings.noise, **sensor_noise))
    plant = Plant(airframe, settings.with_changes(xi_fixed=XI, seed=seed))
    ctl = LqrFixedSpan(TrimCache(design), xi=XI)
    ctl.set_target(FlightTarget(40.0, 5000.0, XI))
    tx, rx = new_mavlink(1, 1), new_mavlink(1, 1)
    rng = np.random.default_rng(seed)
    rows, truth, offset = [], [], (0.0, 0.0)
    for k in range(steps):
        msgs = {m.get_type(): m for m in parse_datagram(rx, b"".join(encode_state(tx, plant.sample())))}
        step = decode_state(msgs["HIL_STATE_QUATERNION"], msgs["AOA_SSA"], msgs["ACTUATOR_OUTPUT_STATUS"])
        if k % 50 == 0:
            offset = (rng.normal(0, 0.02), rng.normal(0, 5.0))
        if k % 1000 == 0:
            ctl.set_target(FlightTarget(rng.uniform(36, 48), rng.uniform(4950, 5050), XI))
        c = ctl.command(step.state)
        cmd = ActuatorCommand(c.elevator_rad + offset[0], c.throttle_pct + offset[1], XI)
        if k:  # the first sample has no actuator position yet
            rows.append(flight_row(step, cmd))
            if log is not None:
                log.record(step, cmd)
            truth.append(plant.state)
        plant.set_demand(cmd)
        plant.step()
    data = np.array(rows)
    return {c: data[:, i] for i, c in enumerate(COLUMNS)}, np.array(truth)


def errors(airframe, cols, truth, measurement):
    s = samples_from_flight(cols, airframe, measurement=measurement)
    idx = np.searchsorted(cols["time_s"], s["t"])
    f = np.array([drift(airframe, truth[i], XI) for i in idx])
    return np.sqrt(((s["y"] - f) ** 2).mean(0)) / f.std(0)


def test_y_from_the_specific_force_matches_the_truth_drift(airframe, design):
    cols, truth = recorded_flight(airframe, design)
    assert measurement_of(cols) == "specific_force"
    sf, deriv = errors(airframe, cols, truth, "specific_force"), errors(airframe, cols, truth, "derivative")
    # the 1 mG accelerometer quantum against the 1 cm/s airspeed quantum through the derivative
    assert sf[0] < 0.006 and sf[0] < deriv[0] / 5, (sf, deriv)
    assert sf[1] < 0.003 and sf[3] < 0.002 and sf[2] < 1e-3 and sf[4] < 1e-3, sf
    assert np.array_equal(sf[2:], deriv[2:])  # theta', q', h' come from the derivative either way


def test_with_sensor_noise_the_specific_force_still_measures_v_and_alpha(airframe, design):
    cols, truth = recorded_flight(airframe, design, SENSOR_NOISE)
    sf, deriv = errors(airframe, cols, truth, "specific_force"), errors(airframe, cols, truth, "derivative")
    # the accelerometer itself is noise-free here; the noisy alpha, V, q enter only through the identities
    assert sf[0] < 0.03 and sf[1] < 0.04, sf
    assert sf[0] < deriv[0] / 10 and sf[1] < deriv[1] / 4, (sf, deriv)  # differentiated noise: why not
    assert sf[3] < 0.06, sf  # q' from the derivative of a noisy gyro


def test_flight_logs_keep_the_specific_force_and_older_logs_still_load(airframe, design, tmp_path):
    for suffix in ("csv", "npz"):
        log = FlightLog(tmp_path / f"f.{suffix}")
        cols, _ = recorded_flight(airframe, design, steps=200, log=log)
        log.close()
        back = load_flight_log(tmp_path / f"f.{suffix}")
        assert set(back) == set(COLUMNS) and np.allclose(back["accel_z_m_s2"], cols["accel_z_m_s2"])
    old = tmp_path / "old.csv"
    np.savetxt(
        old,
        np.column_stack([cols[c] for c in REQUIRED_COLUMNS]),
        delimiter=",",
        header=",".join(REQUIRED_COLUMNS),
        comments="",
    )
    back = load_flight_log(old)
    assert set(back) == set(REQUIRED_COLUMNS) and measurement_of(back) == "derivative"
    assert samples_from_flight(back, airframe)["y"].shape[1] == 5
    with pytest.raises(DatasetError, match="no specific-force columns"):
        samples_from_flight(back, airframe, measurement="specific_force")
    (tmp_path / "junk.csv").write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="not a flight log"):
        load_flight_log(tmp_path / "junk.csv")


def test_segments_that_keep_no_sample_are_skipped(airframe, design):
    """A flight batch whose first segment loses every sample to input steps (the learner's
    'einstein sum subscripts' failure) still gives the samples of the other segments."""
    cols, _ = recorded_flight(airframe, design, steps=400)
    cols = {k: v.copy() for k, v in cols.items()}
    cols["elevator_rad"][:150] += np.where(np.arange(150) % 4 < 2, 0.05, -0.05)  # a step every 2 samples
    cols["time_s"][150:] += 5.0  # a gap: two segments
    s = samples_from_flight(cols, airframe)
    assert len(s["t"]) > 100 and s["t"].min() > 5.0
    one = {k: v[300 : 300 + 23].copy() for k, v in cols.items()}  # the shortest usable segment (window + 2)
    one["elevator_rad"][:] = one["elevator_rad"][0]
    one["throttle_pct"][:] = one["throttle_pct"][0]
    assert len(samples_from_flight(one, airframe)["t"]) == 2
    nan = {k: v.copy() for k, v in cols.items()}
    nan["accel_x_m_s2"][200:210] = np.nan
    assert np.all(np.isfinite(samples_from_flight(nan, airframe)["y"]))
    with pytest.raises(DatasetError):
        samples_from_flight({k: v[:150] for k, v in cols.items()}, airframe)


def write_dataset(directory, airframe, design, fmt=2):
    cols, _ = recorded_flight(airframe, design, steps=600)
    meas = "specific_force" if fmt == 2 else "derivative"
    s = samples_from_flight(cols, airframe, measurement=meas)
    if fmt == 1:
        s.pop("specific_force", None)
    save_span(directory, XI, s, {"minutes": 0.1, "seed": 3}, meas)
    if fmt == 1:  # what a campaign recorded before the accelerometer columns looks like
        meta = json.loads((directory / "dataset.json").read_text())
        meta["format"] = 1
        for e in meta["spans"].values():
            e.pop("measurement")
        meta.pop("measurements")
        (directory / "dataset.json").write_text(json.dumps(meta))
    return directory


def test_datasets_record_their_measurement_and_older_ones_are_handled(airframe, design, tmp_path):
    new = load_dataset(write_dataset(tmp_path / "new", airframe, design))
    assert new[0]["measurement"] == "specific_force" and new[0]["specific_force"].shape == (len(new[0]["t"]), 2)
    assert measurement_notice(new) is None
    meta = json.loads((tmp_path / "new" / "dataset.json").read_text())
    assert meta["format"] == 2 and "accelerometer" in meta["measurements"]["specific_force"]
    old = load_dataset(write_dataset(tmp_path / "old", airframe, design, fmt=1))
    assert old[0]["measurement"] == "derivative"
    note = measurement_notice(old)
    assert "handled" in note and "no specific-force columns" in note and "morph-gcs collect" in note


def hostile(tmp_path, airframe, design, name, change):
    d = write_dataset(tmp_path / name, airframe, design)
    change(d)
    return d


def _npz(arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _replace_span(d, arrays):
    import hashlib

    blob = _npz(arrays) if isinstance(arrays, dict) else arrays
    meta = json.loads((d / "dataset.json").read_text())
    entry = next(iter(meta["spans"].values()))
    (d / entry["file"]).write_bytes(blob)
    entry["sha256"] = hashlib.sha256(blob).hexdigest()
    (d / "dataset.json").write_text(json.dumps(meta))


def _edit_meta(d, fn):
    meta = json.loads((d / "dataset.json").read_text())
    fn(meta)
    (d / "dataset.json").write_text(json.dumps(meta))


def _span_arrays(d):
    with np.load(next(d.glob("span_*.npz")), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


CASES = {
    "not_json": lambda d: (d / "dataset.json").write_text("{not json"),
    "not_utf8": lambda d: (d / "dataset.json").write_bytes(b"\xff\xfe\x00"),
    "wrong_format": lambda d: _edit_meta(d, lambda m: m.update(format=7)),
    "nan_span": lambda d: (d / "dataset.json").write_text(
        (d / "dataset.json").read_text().replace('"xi": 0.4', '"xi": NaN')
    ),
    "string_span": lambda d: _edit_meta(d, lambda m: next(iter(m["spans"].values())).update(xi="0.4")),
    "unknown_measurement": lambda d: _edit_meta(
        d, lambda m: next(iter(m["spans"].values())).update(measurement="psychic")
    ),
    "missing_file": lambda d: next(d.glob("span_*.npz")).unlink(),
    "truncated_npz": lambda d: _replace_span(d, next(d.glob("span_*.npz")).read_bytes()[:300]),
    "pickled_npz": lambda d: _replace_span(d, {**_span_arrays(d), "t": np.array([object()] * 3, dtype=object)}),
    "inf_y": lambda d: _replace_span(d, {**_span_arrays(d), "y": np.full_like(_span_arrays(d)["y"], np.inf)}),
    "wrong_shape": lambda d: _replace_span(d, {**_span_arrays(d), "x": _span_arrays(d)["x"][:, :4]}),
    "int_x": lambda d: _replace_span(d, {**_span_arrays(d), "x": _span_arrays(d)["x"].astype(np.int64)}),
    "no_sf_array": lambda d: _replace_span(d, {k: v for k, v in _span_arrays(d).items() if k != "specific_force"}),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_hostile_datasets_are_refused_with_one_line(airframe, design, tmp_path, capsys, case):
    d = hostile(tmp_path, airframe, design, case, CASES[case])
    with pytest.raises(DatasetError):
        load_dataset(d)
    capsys.readouterr()
    assert gcs(["evaluate", "--data", str(d)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("morph-gcs: error: ") and err.count("\n") == 1 and "Traceback" not in err


def test_bad_number_from_the_link_is_dropped_not_raised(airframe):
    """Non-finite values in any column of a flight (a hostile or broken link) never reach y."""
    rng = np.random.default_rng(1)
    n = 300
    cols = {c: np.zeros(n) for c in COLUMNS}
    cols["time_s"] = np.arange(n) * 0.01
    cols.update(
        V_m_s=np.full(n, 40.0),
        alpha_rad=np.full(n, 0.12),
        theta_rad=np.full(n, 0.12),
        alt_m=np.full(n, 5e3),
        throttle_pct=np.full(n, 42.0),
        elevator_rad=np.full(n, -0.29),
        span=np.full(n, 0.2),
        accel_x_m_s2=rng.normal(0, 0.1, n),
        accel_z_m_s2=np.full(n, -9.8),
    )
    for c, v in (("V_m_s", math.nan), ("accel_z_m_s2", math.inf), ("q_rad_s", -math.inf)):
        cols[c][100] = v
    s = samples_from_flight(cols, airframe)
    assert all(np.all(np.isfinite(v)) for v in s.values())
