"""Scoring a learned model the way it is used: adapt a on an earlier window, predict a later one.

nRMSE = RMSE / std(y) per component on the scored window. Nothing scored is
ever used for adaptation (the adaptation window ends where scoring starts),
and the train command scores only flight segments training never saw.
"""
from __future__ import annotations

import numpy as np

from .model import LearnedModel

ADAPT_FRACTION = 0.2


def adapt_a(model: LearnedModel, x: np.ndarray, y: np.ndarray, ridge: float = 0.1, gamma: float = 10.0,
            prior: np.ndarray | None = None) -> np.ndarray:
    """Ridge least squares for a (25) on samples, in the model's normalized output units.

    The ridge pulls towards ``prior`` (default: the mean of the training spans' a_k), not
    towards 0: with a short window (few, similar states) the data barely constrain some
    directions of a, and 0 is the one value a real span never has.
    """
    p = model.features(x)
    prior = (model.a.mean(axis=0) if prior is None else np.asarray(prior)).reshape(5, 5).T   # columns w_i
    G = p.T @ p + ridge * np.eye(p.shape[1])
    W = np.linalg.solve(G, p.T @ (y / model.y_scale) + ridge * prior)
    if np.linalg.norm(W) > gamma:
        W *= gamma / np.linalg.norm(W)
    return W.T.reshape(-1)


def split_in_time(d: dict, fraction: float) -> tuple[dict, dict]:
    """(earlier, later) parts of one span's samples, split at ``fraction`` of them in time order."""
    order = np.argsort(d["t"], kind="stable")
    cut = int(len(order) * fraction)
    pick = lambda idx: {k: (v[idx] if isinstance(v, np.ndarray) and len(v) == len(order) else v) for k, v in d.items()}
    return pick(order[:cut]), pick(order[cut:])


def score_span(model: LearnedModel, d: dict, adapt_fraction: float = ADAPT_FRACTION, ridge: float = 0.1) -> dict:
    """Adapt on the first ``adapt_fraction`` (in time), score the rest."""
    early, late = split_in_time(d, adapt_fraction)
    a = adapt_a(model, early["x"], early["y"], ridge)
    err = model.f(late["x"], a) - late["y"]
    nrmse = np.sqrt((err ** 2).mean(0)) / np.maximum(late["y"].std(0), 1e-12)
    return {"nrmse": [float(v) for v in nrmse], "samples": int(len(late["t"])),
            "adapt_samples": int(len(early["t"])), "a": a}


def score(model: LearnedModel, datasets: list[dict], adapt_fraction: float = ADAPT_FRACTION) -> dict:
    """{"spans": {xi: {"nrmse": [5], "samples": N, ...}}} for every span in ``datasets``."""
    spans = {}
    for d in datasets:
        s = score_span(model, d, adapt_fraction)
        s.pop("a")
        spans[f"{d['xi']:g}"] = s
    return {"spans": spans, "adaptation": f"first {adapt_fraction:.0%} of each span's samples in time; "
                                          "the rest scored"}


def samples_needed(model: LearnedModel, d: dict, counts=(5, 10, 30, 100, 300, 1000)) -> list[dict]:
    """nRMSE on the later 80 % after adapting on the first n samples of the earlier 20 %."""
    early, late = split_in_time(d, ADAPT_FRACTION)
    out = []
    for n in counts:
        if n > len(early["t"]):
            break
        a = adapt_a(model, early["x"][:n], early["y"][:n])
        err = model.f(late["x"], a) - late["y"]
        out.append({"adapt_samples": n,
                    "nrmse_mean": float(np.mean(np.sqrt((err ** 2).mean(0)) / late["y"].std(0)))})
    return out
