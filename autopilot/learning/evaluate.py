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
from dataclasses import dataclass

import numpy as np

from .dataset import row_inputs
from .model import LearnedModel, g_regressors, input_matrix

ADAPT_FRACTION = 0.2
ADAPT_COUNTS = (5, 10, 30, 100, 300, 1000)
# lambda, in normalized output units per unit of ||a||^2 (docs/learning-stage.md, "The shipped model": a sweep)
PRIOR_WEIGHT = 10.0
_SPAN_TIKHONOV = 1e-6  # keeps xi determined when there are no samples at all


def _normalized(model: LearnedModel, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return model.features(x), np.asarray(y, dtype=float)[:, list(model.learned_rows)] / model.y_scale


@dataclass(frozen=True)
class Adapted:
    """An adaptation's result: a (n_a,), the g residual c (len(G_TERMS),) and the span of the prior line
    (nan with an explicit prior)."""

    a: np.ndarray
    c: np.ndarray
    xi: float

    def predict(self, model: LearnedModel, x, u=None, airframe=None) -> np.ndarray:
        """y = x' - g_file(x) u predicted for states x (M, 5) (and inputs u with the file ``airframe``)."""
        f = model.f(x, self.a)
        if u is None or airframe is None or not np.any(self.c):
            return f
        return f + g_regressors(input_matrix(airframe, x), u) @ self.c


def residual_design(model: LearnedModel, x, u, airframe) -> np.ndarray | None:
    """The g residual's regressors scaled as the learned rows' y: (M, |R|, T), or None (no u or airframe, or a
    model that learns no residual: its c stays the bundle's)."""
    if u is None or airframe is None or not model.learns_g or not len(x):
        return None
    return g_regressors(input_matrix(airframe, x), u)[:, list(model.learned_rows), :] / model.y_scale[None, :, None]


def adapt_a(
    model: LearnedModel,
    x: np.ndarray,
    y: np.ndarray,
    prior=None,
    weight: float = PRIOR_WEIGHT,
    gamma: float | None = None,
    u=None,
    airframe=None,
) -> np.ndarray:
    """a (n_a,) fitted to samples (x (M, 5), measured drift y (M, 5)) in normalized output units.

    ``prior`` None: the span line (a = a0 + xi a1 with xi free, see the module docstring);
    an array: plain ridge towards that a (the learner pulls towards the a_k it flies).
    ``weight`` is lambda; ``gamma`` optionally caps ||a|| as training does. With ``u`` and ``airframe``
    the g residual is fitted too (:func:`adapt`).
    """
    a = adapt(model, x, y, u, airframe, prior, weight).a
    if gamma is not None and np.linalg.norm(a) > gamma:
        a = a * (gamma / np.linalg.norm(a))
    return a


def adapt_with_span(
    model: LearnedModel, x: np.ndarray, y: np.ndarray, prior=None, weight: float = PRIOR_WEIGHT
) -> tuple[np.ndarray, float]:
    """(a, xi of the prior line) of :func:`adapt` without inputs; xi is nan with an explicit prior."""
    r = adapt(model, x, y, prior=prior, weight=weight)
    return r.a, r.xi


def adapt(
    model: LearnedModel, x: np.ndarray, y: np.ndarray, u=None, airframe=None, prior=None, weight: float = PRIOR_WEIGHT
) -> Adapted:
    """a, the g residual c and the prior line's span, fitted to samples (x (M, 5), y (M, 5), inputs u (M, 2)).

    Unknowns a (n_a), c (T: only with ``u`` and ``airframe`` and a model that learns a residual; else the
    bundle's c, not fitted) and, with ``prior`` None, the span xi of the prior. The prior term is
    ``weight`` (||a - a0 - xi a1||^2 + ||c - c_bundle||^2), or with an explicit ``prior`` a,
    ``weight`` (||a - prior||^2 + ||c - c_bundle||^2).
    """
    x = np.asarray(x, dtype=float).reshape(-1, 5)
    n_r, k, n_a = len(model.learned_rows), model.p, model.n_a
    p, Y = (np.zeros((0, k)), np.zeros((0, n_r))) if not len(x) else _normalized(model, x, y)
    Z = residual_design(model, x, u, airframe)
    T = 0 if Z is None else Z.shape[2]
    line = prior is None
    size = n_a + T + (1 if line else 0)
    H = np.zeros((size, size))
    b = np.zeros(size)
    H[:n_a, :n_a] = np.kron(np.eye(n_r), p.T @ p)
    b[:n_a] = (p.T @ Y).T.reshape(-1)
    if T:
        assert Z is not None  # T > 0 only with Z
        for j in range(n_r):
            cross = p.T @ Z[:, j, :]  # (p, T)
            H[j * k : (j + 1) * k, n_a : n_a + T] += cross
            H[n_a : n_a + T, j * k : (j + 1) * k] += cross.T
            H[n_a : n_a + T, n_a : n_a + T] += Z[:, j, :].T @ Z[:, j, :]
            b[n_a : n_a + T] += Z[:, j, :].T @ Y[:, j]
        c0 = model.g_residual
        H[n_a : n_a + T, n_a : n_a + T] += weight * np.eye(T)
        b[n_a : n_a + T] += weight * c0
    H[:n_a, :n_a] += weight * np.eye(n_a)
    if line:
        a0, a1 = model.a0, model.a1
        H[:n_a, -1] = H[-1, :n_a] = -weight * a1
        H[-1, -1] = weight * float(a1 @ a1) + _SPAN_TIKHONOV
        b[:n_a] += weight * a0
        b[-1] = -weight * float(a1 @ a0) + _SPAN_TIKHONOV * 0.5
    else:
        b[:n_a] += weight * np.asarray(prior, dtype=float).reshape(n_a)
    z = np.linalg.solve(H, b)
    c = z[n_a : n_a + T] if T else np.array(model.g_residual, dtype=float)
    return Adapted(z[:n_a], c, float(z[-1]) if line else math.nan)


def span_basis(model: LearnedModel, xi) -> np.ndarray:
    """B (M, K): a(xi_m) = sum_k B_mk theta_k for the bundle's span map. "affine": B = [1, xi], theta =
    (a0, a1); "interpolate": the hat functions of the training spans (held flat beyond the ends), theta
    the a_k, spans ascending."""
    q = np.asarray(xi, dtype=float).reshape(-1)
    if model.span_map == "affine":
        return np.column_stack([np.ones(len(q)), q])
    xs = model._xs
    return np.column_stack([np.interp(q, xs, np.eye(len(xs))[k]) for k in range(len(xs))])


def span_coefficients(model: LearnedModel) -> np.ndarray:
    """theta (K, n_a) of :func:`span_basis` for the model as it is."""
    return np.stack([model.a0, model.a1]) if model.span_map == "affine" else np.array(model._as)


def adapt_span_map(
    model: LearnedModel, x, y, xi, u=None, airframe=None, weight: float = PRIOR_WEIGHT
) -> tuple[np.ndarray, np.ndarray]:
    """(theta (K, n_a), c): the bundle's whole span map (and the g residual) refitted to samples flown at any
    spans ``xi`` (M,), each predicted with a(xi_m) at its own span: y_m ~ Phi(x_m) sum_k B_mk theta_k +
    Z_m c (:func:`span_basis`), ridge ``weight`` (||theta - theta_now||^2 + ||c - c_now||^2) in normalized
    units. The directions the flown spans leave open (the slope, when the span hardly moves) stay where
    they were."""
    x = np.asarray(x, dtype=float).reshape(-1, 5)
    n_r, k, n_a = len(model.learned_rows), model.p, model.n_a
    theta0 = span_coefficients(model)
    K = len(theta0)
    c0 = np.array(model.g_residual, dtype=float)
    if not len(x):
        return theta0, c0
    p, Y = _normalized(model, x, y)
    B = span_basis(model, xi)
    D = np.einsum("mk,mp->mkp", B, p).reshape(len(x), K * k)  # per learned row, unknowns theta_k,row
    Z = residual_design(model, x, u, airframe)
    T = 0 if Z is None else Z.shape[2]
    size = n_r * K * k + T
    H = np.zeros((size, size))
    b = np.zeros(size)
    G = D.T @ D
    # unknown order: row j's (theta_0,j, ..., theta_K-1,j) blocks of k, then c
    th = theta0.reshape(K, n_r, k).transpose(1, 0, 2).reshape(n_r, K * k)
    for j in range(n_r):
        sl = slice(j * K * k, (j + 1) * K * k)
        H[sl, sl] = G + weight * np.eye(K * k)
        b[sl] = D.T @ Y[:, j] + weight * th[j]
        if T:
            assert Z is not None  # T > 0 only with Z
            cross = D.T @ Z[:, j, :]
            H[sl, -T:] += cross
            H[-T:, sl] += cross.T
            H[-T:, -T:] += Z[:, j, :].T @ Z[:, j, :]
            b[-T:] += Z[:, j, :].T @ Y[:, j]
    if T:
        H[-T:, -T:] += weight * np.eye(T)
        b[-T:] += weight * c0
    z = np.linalg.solve(H, b)
    theta = z[: n_r * K * k].reshape(n_r, K, k).transpose(1, 0, 2).reshape(K, n_a)
    return theta, (z[-T:] if T else c0)


def split_in_time(d: dict, fraction: float) -> tuple[dict, dict]:
    """(earlier, later) parts of one span's samples, split at ``fraction`` of them in time order; with a
    ``sortie`` array (a campaign of several flights per span) every sortie is split so, and the parts joined."""
    n = len(d["t"])
    groups = [np.arange(n)] if "sortie" not in d else [np.flatnonzero(d["sortie"] == s) for s in np.unique(d["sortie"])]
    early, late = [], []
    for idx in groups:
        order = idx[np.argsort(d["t"][idx], kind="stable")]
        cut = int(len(order) * fraction)
        early.append(order[:cut])
        late.append(order[cut:])
    pick = lambda idx: {k: (v[idx] if isinstance(v, np.ndarray) and len(v) == n else v) for k, v in d.items()}
    return pick(np.concatenate(early)), pick(np.concatenate(late))


HOLD_OUT_EVERY = 4  # every 4th block of each flight is held out ...
HOLD_OUT_BLOCK_S = 8.0  # ... blocks of one campaign leg


def hold_out(d: dict, every: int = HOLD_OUT_EVERY, block_s: float = HOLD_OUT_BLOCK_S) -> tuple[dict, dict]:
    """(trained, held out) parts of one span's samples: each flight (sortie) cut into blocks of ``block_s``
    from its start, every ``every``-th block held out (the last of each group). The held-out blocks lie
    between trained ones, at the states the campaign flew: they measure the model where it has data, not an
    extrapolation past the end of a sweep."""
    n = len(d["t"])
    sortie = d["sortie"] if "sortie" in d else np.zeros(n)
    held = np.zeros(n, dtype=bool)
    for s in np.unique(sortie):
        m = sortie == s
        t = d["t"][m] - d["t"][m].min()
        # a sortie shorter than ``every`` blocks gets shorter blocks: each holds out a part of itself
        b = min(block_s, float(t.max()) / every) if len(t) and t.max() > 0 else block_s
        block = np.floor(t / b).astype(int)
        held[m] = block % every == every - 1
    pick = lambda mask: {k: (v[mask] if isinstance(v, np.ndarray) and len(v) == n else v) for k, v in d.items()}
    return pick(~held), pick(held)


def spread(n_total: int, n: int) -> np.ndarray:
    """n indices spread evenly over range(n_total) (all of them if n >= n_total)."""
    if n >= n_total:
        return np.arange(n_total)
    return np.round(np.linspace(0, n_total - 1, n)).astype(int)


def nrmse(pred: np.ndarray, y: np.ndarray) -> list[float]:
    err = pred - y
    return [float(v) for v in np.sqrt((err**2).mean(0)) / np.maximum(y.std(0), 1e-12)]


def score_span(
    model: LearnedModel,
    d: dict,
    adapt_fraction: float = ADAPT_FRACTION,
    counts=ADAPT_COUNTS,
    truth=None,
    weight: float = PRIOR_WEIGHT,
    airframe=None,
) -> dict:
    """Every case of the module docstring for one span's samples ``d`` (keys t, x, y, xi, and u, xdot).

    ``truth``: a function (x (M, 5), inputs per row (M, 5, 2), spans (M,)) -> the truth model's x' (M, 5)
    for the floor, or None. ``airframe``: the file whose g made y (its g residual needs it; None: the
    residual is left out of every prediction).
    """
    early, late = split_in_time(d, adapt_fraction)
    xi = float(d["xi"])
    with_u = "u" in d
    U_e, U_l = (row_inputs(early), row_inputs(late)) if with_u else (None, None)
    out = {
        "samples": int(len(late["t"])),
        "adapt_samples": int(len(early["t"])),
        "no_adaptation": {"nrmse": nrmse(model.y_as_flown(late["x"], xi, U_l, airframe), late["y"])},
    }
    fit = adapt(model, early["x"], early["y"], U_e, airframe, weight=weight)
    out["nrmse"] = nrmse(fit.predict(model, late["x"], U_l, airframe), late["y"])
    out["g_residual"] = [float(v) for v in fit.c]
    by_samples: list[dict[str, object]] = []
    out["by_samples"] = by_samples
    for n in counts:
        if n > len(early["t"]):
            break
        idx = spread(len(early["t"]), n)
        fit_n = adapt(
            model, early["x"][idx], early["y"][idx], None if U_e is None else U_e[idx], airframe, weight=weight
        )
        by_samples.append(
            {"adapt_samples": n, "nrmse": nrmse(fit_n.predict(model, late["x"], U_l, airframe), late["y"])}
        )
    ref = reference_predictor(model)
    if ref is not None:
        out["reference"] = {"nrmse": nrmse(ref(late["x"], xi), late["y"])}
    if truth is not None and with_u and "xdot" in d:
        xi_s = late["xi_actual"] if "xi_actual" in late else np.full(len(late["t"]), xi)
        # the truth's x' in y's terms: y_truth = x'_truth - (x'_measured - y), the file's g u taken out alike
        y_truth = truth(late["x"], U_l, xi_s) - (late["xdot"] - late["y"]) if len(late["t"]) else late["y"]
        out["floor"] = {"nrmse": nrmse(y_truth, late["y"]) if len(late["t"]) else []}
    f_adapted = model.f(early["x"], fit.a)
    est = {"projection": model.span_estimate(early["x"], f_adapted), "line": fit.xi}
    if model.rho_layers:
        idx = spread(len(early["t"]), 300)
        est["classifier"] = float(np.mean([model.xi_estimate(f_adapted[i], early["x"][i]) for i in idx]))
    out["span_estimate"] = {k: float(v) for k, v in est.items()}
    out["span_error"] = {k: abs(float(v) - xi) for k, v in est.items()}
    out["a"] = fit.a
    return out


def score(
    model: LearnedModel,
    datasets: list[dict],
    adapt_fraction: float = ADAPT_FRACTION,
    truth=None,
    weight: float = PRIOR_WEIGHT,
    airframe=None,
) -> dict:
    """{"spans": {xi: score_span(...) without "a"}, "protocol": ..., "learned_rows": [...]} for every span."""
    spans = {}
    for d in datasets:
        s = score_span(model, d, adapt_fraction, truth=truth, weight=weight, airframe=airframe)
        s.pop("a")
        spans[f"{d['xi']:g}"] = s
    return {
        "spans": spans,
        "learned_rows": list(model.learned_rows),
        "rows": ["V", "alpha", "theta", "q", "h"],
        "protocol": (
            f"first {adapt_fraction:.0%} of each sortie's samples in time adapt a (N samples spread "
            "evenly over it, or all of it) and the g residual; the rest is scored; nRMSE = RMSE / "
            "std(y) per row; the floor: the truth model's x' against the measured x', over the same "
            "std(y)"
        ),
        "summary": summarize(spans, model.learned_rows),
    }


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
        out["per_row"] = per_row_against_floor(spans, dyn)
    counts = sorted({r["adapt_samples"] for s in spans.values() for r in s["by_samples"]})
    out["by_samples"] = [
        {
            "adapt_samples": n,
            **agg(
                [
                    [r["nrmse"][i] for i in dyn]
                    for s in spans.values()
                    for r in s["by_samples"]
                    if r["adapt_samples"] == n
                ]
            ),
        }
        for n in counts
    ]
    out["span_error_max"] = (
        {k: float(max(s["span_error"][k] for s in spans.values())) for k in next(iter(spans.values()))["span_error"]}
        if spans
        else {}
    )
    return out


def per_row_against_floor(spans: dict, rows, names=("V", "alpha", "theta", "q", "h")) -> dict:
    """Per learned row: the adapted nRMSE's and the floor's max over spans, and their ratio (the model's
    error in units of what the measurement alone leaves: 1 is as good as the truth model scored on the
    same samples). A floor of zero (noise-free samples) has no ratio: None, unless the model is exact too
    (1); JSON has no infinity to write."""
    out = {}
    for i in rows:
        adapted = max(s["nrmse"][i] for s in spans.values())
        floor = max(s["floor"]["nrmse"][i] for s in spans.values())
        ratio = float(adapted / floor) if floor > 0 else (1.0 if adapted == 0 else None)
        out[names[i]] = {"adapted_max": float(adapted), "floor_max": float(floor), "ratio": ratio}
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
