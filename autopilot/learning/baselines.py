"""Baselines for the training report: what DAIML is compared with.

- ``plain``: one network f(x) for every span (no adaptation, no span input);
- ``xi_input``: a network f(x, xi) told the span (what one would try first); the train
  command also ships it in the bundle as the ``reference`` (``reference.*`` arrays, read
  only by the evaluation, never flown) so that ``evaluate`` can score it too.
Both have the hidden layers of phi, learn all five rows, are trained by plain regression
on the same samples and scored on the same windows as DAIML.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from .daiml import DTYPE, PHI_HIDDEN, DaimlConfig, mlp


def train_regressor(datasets: list[dict], x_mean: np.ndarray, x_std: np.ndarray, with_xi: bool, config: DaimlConfig):
    """(predict(x, xi) -> f (M, 5) in physical units, arrays for a bundle) of one network."""
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed + 7)
    rng = np.random.default_rng(config.seed + 7)
    n_in = 6 if with_xi else 5
    y_scale = np.maximum(np.vstack([d["y"] for d in datasets]).std(0), 1e-9)
    net = mlp((n_in, *PHI_HIDDEN), out=5).to(DTYPE)
    opt = torch.optim.Adam(net.parameters(), lr=config.lr_phi)

    def inputs(x, xi):
        z = (np.asarray(x) - x_mean) / x_std
        if with_xi:
            z = np.column_stack([z, np.broadcast_to(np.asarray(xi, dtype=float), (len(z),))])
        return torch.tensor(z, dtype=DTYPE)

    X = [inputs(d["x"], d["xi"]) for d in datasets]
    Y = [torch.tensor(d["y"] / y_scale, dtype=DTYPE) for d in datasets]
    for _ in range(config.iterations):
        loss = torch.zeros((), dtype=DTYPE)  # the spans' mean squared errors summed
        for k in range(len(X)):
            idx = torch.as_tensor(rng.choice(len(X[k]), min(config.B, len(X[k])), replace=False))
            loss = loss + ((net(X[k][idx]) - Y[k][idx]) ** 2).mean()
        opt.zero_grad()
        (loss / len(X)).backward()
        opt.step()

    def predict(x, xi):
        with torch.no_grad():
            return net(inputs(x, xi)).double().numpy() * y_scale

    arrays = {"reference.y_scale": y_scale.astype(np.float64)}
    for i, m in enumerate(x for x in net.modules() if isinstance(x, nn.Linear)):
        arrays[f"reference.{i}.weight"] = m.weight.detach().numpy().astype(np.float64)
        arrays[f"reference.{i}.bias"] = m.bias.detach().numpy().astype(np.float64)
    return predict, arrays


def score_predictor(predict, held: list[dict], skip_fraction: float) -> dict:
    """nRMSE per component on the same scored windows as DAIML (after the adaptation window)."""
    from .evaluate import nrmse, split_in_time

    out = {}
    for d in held:
        _, late = split_in_time(d, skip_fraction)
        out[f"{d['xi']:g}"] = {"nrmse": nrmse(predict(late["x"], d["xi"]), late["y"]), "samples": int(len(late["t"]))}
    return out
