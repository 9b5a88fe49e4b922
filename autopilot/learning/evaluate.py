"""Scoring a learned model the way it is used: adapt a on an earlier window, predict a later one.

Protocol, per span (a dataset's flight at one held span):

- the samples are split in time: the first ``ADAPT_FRACTION`` (20 %) is the adaptation
  window, the rest is scored; nothing scored is ever used for adaptation;
- nRMSE = RMSE / std(y) per row on the scored part, y the measured drift;
- cases: ``no_adaptation`` (a = a(xi) of the bundle's span map at the true span),
  ``adapted`` on N samples spread evenly over the adaptation window (N = 5 ... 1000, and
  the whole window), and the bundle's ``reference`` network f(x, xi) if it carries one;
- ``floor``: the measurement itself against the truth drift of an airframe file at the
  recorded state and span (in SITL the autopilot's file is the plant's truth): no model
  can score below it, since it is scored against y;
- span estimates from the adapted a: the continuous projection (:meth:`LearnedModel.span_estimate`)
  and, if the bundle has one, the paper's classifier.

The adaptation (:func:`adapt_a`) is ridge least squares with the prior "a lies on the
bundle's span line": unknowns a and a span xi, penalty lambda ||a - a0 - xi a1||^2. With few
samples it returns a(xi_hat), a span fitted in one unknown; with many the data decide.
"""
from __future__ import annotations

import math

import numpy as np

from .model import LearnedModel

ADAPT_FRACTION = 0.2
ADAPT_COUNTS = (5, 10, 30, 100, 300, 1000)
PRIOR_WEIGHT = 10.0           # lambda, in normalized output units per unit of ||a||^2 (README: a sweep)
_SPAN_TIKHONOV = 1e-6         # keeps xi determined when there are no samples at all


def _normalized(model: LearnedModel, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return model.features(x), np.asarray(y, dtype=float)[:, list(model.learned_rows)] / model.y_scale


def adapt_a(model: LearnedModel, x: np.ndarray, y: np.ndarray, prior=None, weight: float = PRIOR_WEIGHT,
            gamma: float | None = None) -> np.ndarray:
    """a (n_a,) fitted to samples (x (M, 5), measured drift y (M, 5)) in normalized output units.

    ``prior`` None: the span line (a = a0 + xi a1 with xi free, see the module docstring);
    an array: plain ridge towards that a (the learner pulls towards the a_k it flies).
    ``weight`` is lambda; ``gamma`` optionally caps ||a|| as training does.
    """
    a, _ = adapt_with_span(model, x, y, prior, weight)
    if gamma is not None and np.linalg.norm(a) > gamma:
        a = a * (gamma / np.linalg.norm(a))
    return a


def adapt_with_span(model: LearnedModel, x: np.ndarray, y: np.ndarray, prior=None,
                    weight: float = PRIOR_WEIGHT) -> tuple[np.ndarray, float]:
    """(a, xi of the prior line) as :func:`adapt_a`; xi is nan with an explicit prior."""
    x = np.asarray(x, dtype=float).reshape(-1, 5)
    p, Y = (np.zeros((0, model.p)), np.zeros((0, len(model.learned_rows)))) if not len(x) else _normalized(model, x, y)
    n_r, k = len(model.learned_rows), model.p
    G = p.T @ p
    big = np.kron(np.eye(n_r), G)
    rhs = (p.T @ Y).T.reshape(-1)
    if prior is not None:
        a_p = np.asarray(prior, dtype=float).reshape(model.n_a)
        return np.linalg.solve(big + weight * np.eye(model.n_a), rhs + weight * a_p), math.nan
    a0, a1 = model.a0, model.a1
    H = np.zeros((model.n_a + 1, model.n_a + 1))
    H[:-1, :-1] = big + weight * np.eye(model.n_a)
    H[:-1, -1] = H[-1, :-1] = -weight * a1
    H[-1, -1] = weight * float(a1 @ a1) + _SPAN_TIKHONOV
    b = np.append(rhs + weight * a0, -weight * float(a1 @ a0) + _SPAN_TIKHONOV * 0.5)
    z = np.linalg.solve(H, b)
    return z[:-1], float(z[-1])


def split_in_time(d: dict, fraction: float) -> tuple[dict, dict]:
    """(earlier, later) parts of one span's samples, split at ``fraction`` of them in time order."""
    order = np.argsort(d["t"], kind="stable")
    cut = int(len(order) * fraction)
    pick = lambda idx: {k: (v[idx] if isinstance(v, np.ndarray) and len(v) == len(order) else v) for k, v in d.items()}
    return pick(order[:cut]), pick(order[cut:])


def spread(n_total: int, n: int) -> np.ndarray:
    """n indices spread evenly over range(n_total) (all of them if n >= n_total)."""
    if n >= n_total:
        return np.arange(n_total)
    return np.round(np.linspace(0, n_total - 1, n)).astype(int)


def nrmse(pred: np.ndarray, y: np.ndarray) -> list[float]:
    err = pred - y
    return [float(v) for v in np.sqrt((err ** 2).mean(0)) / np.maximum(y.std(0), 1e-12)]


def score_span(model: LearnedModel, d: dict, adapt_fraction: float = ADAPT_FRACTION, counts=ADAPT_COUNTS,
               truth=None, weight: float = PRIOR_WEIGHT) -> dict:
    """Every case of the module docstring for one span's samples ``d`` (keys t, x, y, xi).

    ``truth``: a function (x (M, 5), xi) -> truth drift (M, 5) for the floor, or None.
    """
    early, late = split_in_time(d, adapt_fraction)
    xi = float(d["xi"])
    out = {"samples": int(len(late["t"])), "adapt_samples": int(len(early["t"])),
           "no_adaptation": {"nrmse": nrmse(model.drift(late["x"], xi), late["y"])}}
    a, xi_line = adapt_with_span(model, early["x"], early["y"], weight=weight)
    out["nrmse"] = nrmse(model.f(late["x"], a), late["y"])
    out["by_samples"] = []
    for n in counts:
        if n > len(early["t"]):
            break
        idx = spread(len(early["t"]), n)
        a_n, _ = adapt_with_span(model, early["x"][idx], early["y"][idx], weight=weight)
        out["by_samples"].append({"adapt_samples": n, "nrmse": nrmse(model.f(late["x"], a_n), late["y"])})
    ref = reference_predictor(model)
    if ref is not None:
        out["reference"] = {"nrmse": nrmse(ref(late["x"], xi), late["y"])}
    if truth is not None:
        xi_s = d.get("xi_actual")
        xi_s = late["xi_actual"] if xi_s is not None else np.full(len(late["t"]), xi)
        out["floor"] = {"nrmse": nrmse(late["y"], truth(late["x"], xi_s)) if len(late["t"]) else []}
    f_adapted = model.f(early["x"], a)
    est = {"projection": model.span_estimate(early["x"], f_adapted), "line": xi_line}
    if model.rho_layers:
        idx = spread(len(early["t"]), 300)
        est["classifier"] = float(np.mean([model.xi_estimate(f_adapted[i], early["x"][i]) for i in idx]))
    out["span_estimate"] = {k: float(v) for k, v in est.items()}
    out["span_error"] = {k: abs(float(v) - xi) for k, v in est.items()}
    out["a"] = a
    return out


def score(model: LearnedModel, datasets: list[dict], adapt_fraction: float = ADAPT_FRACTION,
          truth=None, weight: float = PRIOR_WEIGHT) -> dict:
    """{"spans": {xi: score_span(...) without "a"}, "protocol": ..., "learned_rows": [...]} for every span."""
    spans = {}
    for d in datasets:
        s = score_span(model, d, adapt_fraction, truth=truth, weight=weight)
        s.pop("a")
        spans[f"{d['xi']:g}"] = s
    return {"spans": spans, "learned_rows": list(model.learned_rows), "rows": ["V", "alpha", "theta", "q", "h"],
            "protocol": (f"first {adapt_fraction:.0%} of each span's samples in time adapt a (N samples spread "
                         "evenly over it, or all of it); the rest is scored; nRMSE = RMSE / std(y) per row"),
            "summary": summarize(spans, model.learned_rows)}


def summarize(spans: dict, rows) -> dict:
    """Worst and mean nRMSE over spans on the dynamic rows (0, 1, 3), per case."""
    dyn = [0, 1, 3]
    out = {}

    def agg(values):
        v = np.array(values)
        return {"max": float(v.max()), "mean": float(v.mean())} if v.size else {}
    out["adapted"] = agg([[s["nrmse"][i] for i in dyn] for s in spans.values()])
    out["no_adaptation"] = agg([[s["no_adaptation"]["nrmse"][i] for i in dyn] for s in spans.values()])
    if all("reference" in s for s in spans.values()) and spans:
        out["reference"] = agg([[s["reference"]["nrmse"][i] for i in dyn] for s in spans.values()])
    if all(s.get("floor", {}).get("nrmse") for s in spans.values()) and spans:
        out["floor"] = agg([[s["floor"]["nrmse"][i] for i in dyn] for s in spans.values()])
    counts = sorted({r["adapt_samples"] for s in spans.values() for r in s["by_samples"]})
    out["by_samples"] = [{"adapt_samples": n, **agg([[r["nrmse"][i] for i in dyn] for s in spans.values()
                                                     for r in s["by_samples"] if r["adapt_samples"] == n])}
                         for n in counts]
    out["span_error_max"] = {k: float(max(s["span_error"][k] for s in spans.values()))
                             for k in next(iter(spans.values()))["span_error"]} if spans else {}
    return out


def reference_predictor(model: LearnedModel):
    """The bundle's f(x, xi) reference network as predict(x, xi) -> (M, 5), or None."""
    layers = []
    i = 0
    while f"reference.{i}.weight" in model.arrays:
        layers.append((model.arrays[f"reference.{i}.weight"], model.arrays[f"reference.{i}.bias"]))
        i += 1
    if not layers or layers[0][0].shape[1] != 6 or layers[-1][0].shape[0] != 5:
        return None
    ys = model.arrays.get("reference.y_scale")
    if ys is None or ys.shape != (5,):
        return None

    def predict(x, xi):
        z = (np.asarray(x, dtype=float) - model.x_mean) / model.x_std
        z = np.column_stack([z, np.broadcast_to(np.asarray(xi, dtype=float), (len(z),))])
        last = len(layers) - 1
        for k, (w, b) in enumerate(layers):
            z = z @ w.T + b
            if k < last:
                z = np.tanh(z)
        return z * ys
    return predict
