"""Baselines for the training report: what DAIML is compared with.

- ``plain``: one network f(x) for every span (no adaptation, no span input);
- ``xi_input``: a network f(x, xi) told the span (what one would try first);
both the size of phi (plus the span input), trained by plain regression on the
same samples and scored on the same windows as DAIML.
"""
from __future__ import annotations

import numpy as np
import torch

from .daiml import DTYPE, DaimlConfig, Normalization, mlp


def train_regressor(datasets: list[dict], norm: Normalization, with_xi: bool, config: DaimlConfig):
    """A predict(x, xi) -> f in physical units."""
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed + 7)
    rng = np.random.default_rng(config.seed + 7)
    n_in = 6 if with_xi else 5
    net = mlp((n_in, 64, 64, 32), out=5).to(DTYPE)
    opt = torch.optim.Adam(net.parameters(), lr=config.lr_phi)

    def inputs(x, xi):
        z = (np.asarray(x) - norm.x_mean) / norm.x_std
        if with_xi:
            z = np.column_stack([z, np.full(len(z), xi)])
        return torch.tensor(z, dtype=DTYPE)

    X = [inputs(d["x"], d["xi"]) for d in datasets]
    Y = [torch.tensor(d["y"] / norm.y_scale, dtype=DTYPE) for d in datasets]
    for _ in range(config.iterations):
        loss = 0.0
        for k in range(len(X)):
            idx = torch.as_tensor(rng.choice(len(X[k]), min(config.B, len(X[k])), replace=False))
            loss = loss + ((net(X[k][idx]) - Y[k][idx]) ** 2).mean()
        opt.zero_grad()
        (loss / len(X)).backward()
        opt.step()

    def predict(x, xi):
        with torch.no_grad():
            return net(inputs(x, xi)).double().numpy() * norm.y_scale
    return predict


def score_predictor(predict, held: list[dict], skip_fraction: float) -> dict:
    """nRMSE per component on the same scored windows as DAIML (after the adaptation window)."""
    from .evaluate import split_in_time
    out = {}
    for d in held:
        _, late = split_in_time(d, skip_fraction)
        err = predict(late["x"], d["xi"]) - late["y"]
        out[f"{d['xi']:g}"] = {"nrmse": [float(v) for v in np.sqrt((err ** 2).mean(0)) / late["y"].std(0)],
                               "samples": int(len(late["t"]))}
    return out
