"""Learning data: from flight logs to (x, u, xi, xdot, y) per span, stored as plain arrays + JSON.

y = xdot - g(x) u is the drift the network learns (the "unknown dynamics"), with
g the autopilot's known input matrix. xdot comes from a Savitzky-Golay derivative:
over 100 Hz samples a plain central difference would turn the 1 cm/s airspeed
quantum of HIL_STATE_QUATERNION into +-0.5 m/s^2 of noise.
"""
from __future__ import annotations

import hashlib
import io
import json
import math
import time
from pathlib import Path

import numpy as np
from scipy.signal import savgol_filter

from morph_core.airframe import Airframe
from morph_core.atomic import write_atomic
from morph_core.errors import MorphError
from morph_core.longitudinal import control_matrix

FORMAT = 1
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


def samples_from_flight(cols: dict[str, np.ndarray], airframe: Airframe, dt: float = 0.01) -> dict[str, np.ndarray]:
    """One flight log -> samples with xdot and y; segment edges (half a window) are dropped."""
    t = np.asarray(cols["time_s"], dtype=float)
    X = np.column_stack([cols[c] for c in STATE_COLUMNS])
    act = np.column_stack([cols["elevator_rad"], cols["throttle_pct"]])
    span = np.asarray(cols["span"], dtype=float)
    out = {k: [] for k in ("t", "x", "u", "xi", "xdot", "y")}
    half = SG_WINDOW // 2
    for seg in _segments(t, dt):
        n = seg.stop - seg.start
        if n < SG_WINDOW + 2:
            continue
        xs, a = X[seg], act[seg]
        xdot = savgol_filter(xs, SG_WINDOW, SG_ORDER, deriv=1, delta=dt, axis=0)
        # the actuators reported with sample k were applied over [k-1, k]: centre them on k
        u = 0.5 * (a[:-1] + a[1:])
        jumps = np.flatnonzero((np.abs(np.diff(a[:, 0])) > JUMP_ELEVATOR_RAD)
                               | (np.abs(np.diff(a[:, 1])) > JUMP_THROTTLE_PCT))
        ok = np.zeros(n, dtype=bool)
        ok[half:n - half - 1] = True
        for j in jumps:
            ok[max(0, j - half - 1):j + half + 2] = False
        keep = np.flatnonzero(ok)
        xk, uk = xs[keep], u[keep]
        G = np.array([control_matrix(airframe, row) for row in xk])          # (M, 5, 2)
        out["t"].append(t[seg][keep])
        out["x"].append(xk)
        out["u"].append(uk)
        out["xi"].append(span[seg][keep])
        out["xdot"].append(xdot[keep])
        out["y"].append(xdot[keep] - np.einsum("mij,mj->mi", G, uk))
    if not out["t"]:
        raise DatasetError("flight log has no segment long enough for the derivative")
    res = {k: np.concatenate(v) for k, v in out.items()}
    finite = np.all(np.isfinite(res["x"]), axis=1) & np.all(np.isfinite(res["y"]), axis=1)
    return {k: v[finite] for k, v in res.items()}


def span_key(xi: float) -> str:
    return f"{xi:.3f}".rstrip("0").rstrip(".") if xi not in (0.0, 1.0) else f"{xi:.1f}"


def save_span(directory: Path, xi: float, samples: dict, info: dict) -> dict:
    """Write one span's arrays (npz, no pickles) and record it in dataset.json."""
    directory.mkdir(parents=True, exist_ok=True)
    name = f"span_{span_key(xi)}.npz"
    buf = io.BytesIO()
    np.savez(buf, **samples)
    blob = buf.getvalue()
    write_atomic(directory / name, blob)
    meta = read_meta(directory) if (directory / "dataset.json").exists() else {"format": FORMAT, "spans": {}}
    meta["spans"][span_key(xi)] = {"xi": xi, "file": name, "samples": int(len(samples["t"])),
                                  "sha256": hashlib.sha256(blob).hexdigest(), **info}
    meta["updated"] = time.strftime("%Y-%m-%dT%H:%M:%S")
    meta["derivative"] = f"Savitzky-Golay, window {SG_WINDOW}, order {SG_ORDER}"
    write_atomic(directory / "dataset.json", (json.dumps(meta, indent=1, sort_keys=True) + "\n").encode())
    return meta["spans"][span_key(xi)]


def read_meta(directory: Path) -> dict:
    try:
        meta = json.loads((Path(directory) / "dataset.json").read_text())
    except FileNotFoundError:
        raise DatasetError(f"{directory} has no dataset.json: not a dataset (run morph-gcs collect)") from None
    except ValueError as exc:
        raise DatasetError(f"{directory}/dataset.json is not JSON: {exc}") from None
    if meta.get("format") != FORMAT or not isinstance(meta.get("spans"), dict):
        raise DatasetError(f"{directory}/dataset.json: unsupported format")
    return meta


def load_dataset(directory: str | Path, spans: list[float] | None = None) -> list[dict]:
    """The spans of a dataset directory (checked against their SHA-256), sorted by xi."""
    directory = Path(directory)
    meta = read_meta(directory)
    out = []
    for key, entry in sorted(meta["spans"].items(), key=lambda kv: kv[1]["xi"]):
        if spans is not None and not any(math.isclose(entry["xi"], s, abs_tol=1e-9) for s in spans):
            continue
        path = directory / entry["file"]
        blob = path.read_bytes()
        if hashlib.sha256(blob).hexdigest() != entry["sha256"]:
            raise DatasetError(f"{path} does not match its SHA-256 in dataset.json (altered?)")
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
        d["xi_actual"] = d.pop("xi")          # per sample, as the actuator reported it
        d["xi"] = float(entry["xi"])
        out.append(d)
    if not out:
        raise DatasetError(f"{directory}: no spans" + (f" among {spans}" if spans else ""))
    return out


def dataset_hash(directory: str | Path) -> str:
    meta = read_meta(Path(directory))
    h = hashlib.sha256()
    for key in sorted(meta["spans"]):
        h.update(meta["spans"][key]["sha256"].encode())
    return h.hexdigest()
