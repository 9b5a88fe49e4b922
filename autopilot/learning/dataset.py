"""Learning data: from flight logs to (x, u, xi, xdot, y) per span, stored as plain arrays + JSON.

y = xdot - g(x) u is the drift the network learns (the "unknown dynamics"), with
g the autopilot's known input matrix. Two measurements of xdot:

- ``specific_force`` (when the log has the accelerometer columns): V' and alpha'
  from the body specific force (a_x, a_z; body axes, z down) that the plant sends
  in HIL_STATE_QUATERNION (1 mG quantum):
  (T cos alpha - D)/m = a_x cos alpha + a_z sin alpha and
  -(T sin alpha + L)/m = -a_x sin alpha + a_z cos alpha, so
  V' = a_x cos alpha + a_z sin alpha - g sin(theta - alpha) and
  alpha' = (-a_x sin alpha + a_z cos alpha) / V + q + g cos(theta - alpha) / V.
  The accelerometer of sample k is taken with the actuator positions reported
  with it (those applied over the step that ended at k), so those are the u of
  these two rows. theta', q' and h' come from the derivative below.
- ``derivative``: every row from a Savitzky-Golay derivative (window 21, order 3).
  Over 100 Hz samples a plain central difference would turn the 1 cm/s airspeed
  quantum into +-0.5 m/s^2 of noise; even smoothed, that quantum leaves V' 3-6 %
  (of its spread) off the truth, against 0.1-0.2 % for the other rows.

Datasets record which one they used (``measurement`` in dataset.json).
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import time
import zipfile
from pathlib import Path

import numpy as np

from morph_core.airframe import Airframe
from morph_core.atomic import write_atomic
from morph_core.errors import MorphError
from morph_core.longitudinal import control_matrix

from ..flightlog import SPECIFIC_FORCE_COLUMNS

FORMAT = 2
READABLE_FORMATS = (1, 2)  # format 1: no specific-force arrays, y all from the derivative
MEASUREMENTS = ("specific_force", "derivative")
MEASUREMENT_TEXT = {
    "specific_force": "V' and alpha' from the body specific force (accelerometer); theta', q', h' from a "
    "Savitzky-Golay derivative (window {w}, order {o})",
    "derivative": "every row from a Savitzky-Golay derivative (window {w}, order {o})",
}
SG_WINDOW, SG_ORDER = 21, 3
# An input step (the campaigns' excitation) kinks the state: a smoothed derivative across it is
# wrong for half a window on each side, so those samples are dropped.
JUMP_ELEVATOR_RAD, JUMP_THROTTLE_PCT = 0.004, 0.8
STATE_COLUMNS = ("V_m_s", "alpha_rad", "theta_rad", "q_rad_s", "alt_m")


class DatasetError(MorphError):
    """A dataset directory is missing, inconsistent or altered."""


def _segments(t: np.ndarray, dt: float) -> list[slice]:
    breaks = np.flatnonzero(np.abs(np.diff(t) - dt) > 0.25 * dt) + 1
    edges = [0, *breaks.tolist(), len(t)]
    return [slice(a, b) for a, b in zip(edges[:-1], edges[1:])]


def measurement_of(cols: dict[str, np.ndarray]) -> str:
    """The measurement a flight log allows: "specific_force" if it has the accelerometer columns."""
    return "specific_force" if all(c in cols for c in SPECIFIC_FORCE_COLUMNS) else "derivative"


def describe_measurement(measurement: str) -> str:
    return MEASUREMENT_TEXT[measurement].format(w=SG_WINDOW, o=SG_ORDER)


def derivative_from_specific_force(airframe: Airframe, x: np.ndarray, f_xz: np.ndarray) -> np.ndarray:
    """(V', alpha') (M, 2) from states (M, 5) and body specific force (M, 2) [a_x, a_z], m/s^2.

    Body axes, x forward, z down (see the module docstring for the two identities).
    """
    V, alpha, theta, q = x[:, 0], x[:, 1], x[:, 2], x[:, 3]
    ax, az = f_xz[:, 0], f_xz[:, 1]
    ca, sa = np.cos(alpha), np.sin(alpha)
    g, gam = airframe.gravity_m_s2, theta - alpha
    v_dot = ax * ca + az * sa - g * np.sin(gam)
    alpha_dot = (-ax * sa + az * ca) / V + q + g * np.cos(gam) / V
    return np.column_stack([v_dot, alpha_dot])


def samples_from_flight(
    cols: dict[str, np.ndarray], airframe: Airframe, dt: float = 0.01, measurement: str | None = None
) -> dict[str, np.ndarray]:
    """One flight log -> samples with xdot and y; segment edges (half a window) are dropped.

    ``measurement``: "specific_force", "derivative" or None (the best the log allows,
    :func:`measurement_of`). With the specific force the samples also carry it
    (``specific_force``, (M, 2): a_x, a_z in m/s^2), and rows 0 and 1 of xdot and y come
    from it, with the inputs the accelerometer saw (``u_sf``, (M, 2): the positions reported with the
    sample; ``u`` is centred on the sample for the derivative's rows). Raises DatasetError when nothing
    usable remains.
    """
    if measurement is None:
        measurement = measurement_of(cols)
    if measurement not in MEASUREMENTS:
        raise DatasetError(f"unknown measurement {measurement!r}; choose one of {', '.join(MEASUREMENTS)}")
    if measurement == "specific_force" and measurement_of(cols) != "specific_force":
        raise DatasetError(
            "this flight log has no specific-force columns "
            f"({', '.join(SPECIFIC_FORCE_COLUMNS)}): use the derivative measurement"
        )
    with_sf = measurement == "specific_force"
    t = np.asarray(cols["time_s"], dtype=float)
    X = np.column_stack([np.asarray(cols[c], dtype=float) for c in STATE_COLUMNS])
    act = np.column_stack(
        [np.asarray(cols["elevator_rad"], dtype=float), np.asarray(cols["throttle_pct"], dtype=float)]
    )
    xi = np.asarray(cols["span"], dtype=float)
    SF = np.column_stack([np.asarray(cols[c], dtype=float) for c in SPECIFIC_FORCE_COLUMNS]) if with_sf else None
    keys = ("t", "x", "u", "xi", "xdot", "y") + (("specific_force", "u_sf") if with_sf else ())
    out: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    # scipy.signal costs ~1 s to import: the autopilot imports this module at start, and only a learner
    # differentiates flight data
    from scipy.signal import savgol_filter

    half = SG_WINDOW // 2
    for seg in _segments(t, dt):
        n = seg.stop - seg.start
        if n < SG_WINDOW + 2:
            continue
        xs, a = X[seg], act[seg]
        xdot = savgol_filter(xs, SG_WINDOW, SG_ORDER, deriv=1, delta=dt, axis=0)
        # the actuators reported with sample k were applied over [k-1, k]: centre them on k
        u = 0.5 * (a[:-1] + a[1:])
        jumps = np.flatnonzero(
            (np.abs(np.diff(a[:, 0])) > JUMP_ELEVATOR_RAD) | (np.abs(np.diff(a[:, 1])) > JUMP_THROTTLE_PCT)
        )
        ok = np.zeros(n, dtype=bool)
        ok[half : n - half - 1] = True
        for j in jumps:
            ok[max(0, j - half - 1) : j + half + 2] = False
        keep = np.flatnonzero(ok)
        if not len(keep):
            continue
        xk, uk = xs[keep], u[keep]
        G = np.array([control_matrix(airframe, row) for row in xk]).reshape(len(keep), 5, 2)
        xdot_k = xdot[keep]
        y = xdot_k - np.einsum("mij,mj->mi", G, uk)
        if with_sf:
            assert SF is not None  # read above with_sf
            sf = SF[seg][keep]
            ak = a[keep]  # the positions the accelerometer reading was taken with
            xdot_k[:, :2] = derivative_from_specific_force(airframe, xk, sf)
            y[:, :2] = xdot_k[:, :2] - np.einsum("mij,mj->mi", G[:, :2], ak)
            out["specific_force"].append(sf)
            out["u_sf"].append(ak)
        out["t"].append(t[seg][keep])
        out["x"].append(xk)
        out["u"].append(uk)
        out["xi"].append(xi[seg][keep])
        out["xdot"].append(xdot_k)
        out["y"].append(y)
    if not out["t"]:
        raise DatasetError("flight log has no segment long enough for the derivative")
    res = {k: np.concatenate(v) for k, v in out.items()}
    finite = np.ones(len(res["t"]), dtype=bool)
    for k in keys:
        v = res[k]
        finite &= np.all(np.isfinite(v.reshape(len(v), -1)), axis=1)
    res = {k: v[finite] for k, v in res.items()}
    if not len(res["t"]):
        raise DatasetError("flight log has no finite samples")
    return res


def span_key(xi: float) -> str:
    return f"{xi:.3f}".rstrip("0").rstrip(".") if xi not in (0.0, 1.0) else f"{xi:.1f}"


def save_span(directory: Path, xi: float, samples: dict, info: dict, measurement: str | None = None) -> dict:
    """Write one span's arrays (npz, no pickles) and record it in dataset.json.

    ``measurement`` None: "specific_force" if the samples carry it, else "derivative".
    """
    if measurement is None:
        measurement = "specific_force" if "specific_force" in samples else "derivative"
    if measurement not in MEASUREMENTS:
        raise DatasetError(f"unknown measurement {measurement!r}; choose one of {', '.join(MEASUREMENTS)}")
    directory.mkdir(parents=True, exist_ok=True)
    name = f"span_{span_key(xi)}.npz"
    buf = io.BytesIO()
    np.savez(buf, **samples)
    blob = buf.getvalue()
    write_atomic(directory / name, blob)
    meta = read_meta(directory) if (directory / "dataset.json").exists() else {"spans": {}}
    if meta.get("format") == 1:  # an older campaign being extended: its spans keep their own measurement
        for entry in meta["spans"].values():
            entry.setdefault("measurement", "derivative")
    meta["format"] = FORMAT
    meta["spans"][span_key(xi)] = {
        "xi": xi,
        "file": name,
        "samples": int(len(samples["t"])),
        "sha256": hashlib.sha256(blob).hexdigest(),
        "measurement": measurement,
        **info,
    }
    meta["updated"] = time.strftime("%Y-%m-%dT%H:%M:%S")
    meta["derivative"] = f"Savitzky-Golay, window {SG_WINDOW}, order {SG_ORDER}"
    meta["measurements"] = {m: describe_measurement(m) for m in MEASUREMENTS}
    write_atomic(directory / "dataset.json", (json.dumps(meta, indent=1, sort_keys=True) + "\n").encode())
    return meta["spans"][span_key(xi)]


def read_meta(directory: Path) -> dict:
    try:
        meta = json.loads((Path(directory) / "dataset.json").read_text())
    except FileNotFoundError:
        raise DatasetError(f"{directory} has no dataset.json: not a dataset (run morph-gcs collect)") from None
    except (ValueError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{directory}/dataset.json is not JSON: {exc}") from None
    except OSError as exc:
        raise DatasetError(f"{directory}/dataset.json: {exc.strerror}") from None
    if (
        not isinstance(meta, dict)
        or meta.get("format") not in READABLE_FORMATS
        or not isinstance(meta.get("spans"), dict)
    ):
        raise DatasetError(f"{directory}/dataset.json: unsupported format (readable: {READABLE_FORMATS})")
    for key, entry in meta["spans"].items():
        if (
            not isinstance(entry, dict)
            or not isinstance(entry.get("file"), str)
            or not isinstance(entry.get("sha256"), str)
            or not _finite_number(entry.get("xi"))
        ):
            raise DatasetError(f"{directory}/dataset.json: span {key!r} lacks a file, SHA-256 or finite xi")
        if entry.get("measurement", "derivative") not in MEASUREMENTS:
            raise DatasetError(
                f"{directory}/dataset.json: span {key!r} has unknown measurement {entry.get('measurement')!r}"
            )
    return meta


def _finite_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def load_dataset(directory: str | Path, spans: list[float] | None = None) -> list[dict]:
    """The spans of a dataset directory (checked against their SHA-256), sorted by xi.

    Each span is a dict of its arrays plus ``xi`` (the held span), ``xi_actual`` (per sample)
    and ``measurement`` ("specific_force" or "derivative"; a format-1 dataset, recorded before
    the flight log kept the accelerometer, is "derivative": see :func:`measurement_notice`).
    """
    directory = Path(directory)
    meta = read_meta(directory)
    out = []
    for _key, entry in sorted(meta["spans"].items(), key=lambda kv: kv[1]["xi"]):
        if spans is not None and not any(math.isclose(entry["xi"], s, abs_tol=1e-9) for s in spans):
            continue
        path = directory / entry["file"]
        try:
            blob = path.read_bytes()
        except OSError as exc:
            raise DatasetError(f"{path}: {exc.strerror}") from None
        if hashlib.sha256(blob).hexdigest() != entry["sha256"]:
            raise DatasetError(f"{path} does not match its SHA-256 in dataset.json (altered?)")
        try:
            with np.load(io.BytesIO(blob), allow_pickle=False) as z:
                d = {k: z[k] for k in z.files}
        except (ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
            raise DatasetError(f"{path} is not a plain npz of arrays: {exc}") from None
        _check_span_arrays(path, d)
        d["xi_actual"] = d.pop("xi")  # per sample, as the actuator reported it
        d["xi"] = float(entry["xi"])
        d["measurement"] = entry.get("measurement", "derivative")
        if d["measurement"] == "specific_force" and "specific_force" not in d:
            raise DatasetError(f"{path}: recorded as measured by specific force but has no such array")
        out.append(d)
    if not out:
        raise DatasetError(f"{directory}: no spans" + (f" among {spans}" if spans else ""))
    return out


def _check_span_arrays(path, d: dict) -> None:
    widths = {"t": 0, "x": 5, "u": 2, "xi": 0, "xdot": 5, "y": 5, "specific_force": 2, "u_sf": 2, "sortie": 0}
    missing = [k for k in ("t", "x", "u", "xi", "xdot", "y") if k not in d]
    if missing:
        raise DatasetError(f"{path} lacks array(s) {', '.join(missing)}")
    n = len(d["t"]) if d["t"].ndim == 1 else -1
    for k, w in widths.items():
        if k not in d:
            continue
        v = d[k]
        shape = (n,) if w == 0 else (n, w)
        if v.shape != shape or v.dtype.kind != "f":
            raise DatasetError(f"{path}: array {k!r} has shape {v.shape} ({v.dtype}), expected {shape} floats")
        if not np.all(np.isfinite(v)):
            raise DatasetError(f"{path}: array {k!r} has non-finite values")


def row_inputs(d: dict) -> np.ndarray:
    """The inputs (M, 5, 2) each row of y was formed with: ``u_sf`` for the specific-force rows V' and alpha'
    where the samples have it, ``u`` elsewhere."""
    U = np.repeat(np.asarray(d["u"], dtype=float)[:, None, :], 5, axis=1)
    if "u_sf" in d:
        U[:, :2, :] = np.asarray(d["u_sf"], dtype=float)[:, None, :]
    return U


def measurement_notice(datasets: list[dict]) -> str | None:
    """One line for datasets without the accelerometer measurement (handled, but at a cost); None otherwise."""
    old = [f"{d['xi']:g}" for d in datasets if d.get("measurement", "derivative") != "specific_force"]
    if not old:
        return None
    return (
        f"span(s) {', '.join(old)} have no specific-force columns (an older campaign): handled, with V' and "
        "alpha' from the derivative, whose 1 cm/s airspeed quantum leaves V' 3-6 % off the truth; "
        "re-record them with morph-gcs collect for the accelerometer measurement"
    )


def dataset_hash(directory: str | Path) -> str:
    meta = read_meta(Path(directory))
    h = hashlib.sha256()
    for key in sorted(meta["spans"]):
        h.update(meta["spans"][key]["sha256"].encode())
    return h.hexdigest()
