"""DAIML (paper Algorithm 1): a span-invariant basis phi(x) with per-span coefficients a_k.

f(x, xi) ~ Phi(x) a(xi), Phi(x) = I5 (x) phi(x)^T, phi: 5 -> 64 -> 64 -> 32 -> 5
(tanh between layers, the last layer linear), a = vec(W) with f_i = phi^T w_i.

Decisions (DESIGN section 5):
- inputs are normalized globally (mean/std); outputs only scaled (y / std),
  so f stays exactly linear in a in physical units;
- each meta-iteration adapts a_k on a batch of every span and scores the
  disjoint batch, so the discriminator sees mixed conditions and can learn;
- the adversarial term is -alpha * min(CE, ln 6): it stops pushing once the
  discriminator is at chance (CE alone has no lower bound);
- the per-condition least squares is ridge (the Gram matrix of phi can be
  badly conditioned under the adversarial term), solved as five K x 5
  problems that share one Gram matrix;
- after every step each phi layer's spectral norm is clipped to
  ``spectral_bound``, and every adapted a is capped at ||a|| <= gamma.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from torch import nn

N_STATE = 5
PHI_SIZES = (5, 64, 64, 32, 5)
H_SIZES = (5, 128)          # discriminator 5 -> 128 -> n_conditions
RHO_SIZES = (10, 200, 200, 128)   # classifier 10 -> 200 -> 200 -> 128 -> n_conditions


@dataclass(frozen=True)
class DaimlConfig:
    iterations: int = 6000
    K: int = 256                 # adaptation batch per condition
    B: int = 256                 # training batch per condition (disjoint from K)
    alpha: float = 0.1
    eta: float = 0.5
    gamma: float = 10.0
    ridge: float = 0.1
    spectral_bound: float = 2.0
    lr_phi: float = 1e-3
    lr_h: float = 1e-3
    classifier_iterations: int = 3000
    lr_rho: float = 1e-3
    seed: int = 0
    threads: int = 1


def mlp(sizes, out: int | None = None) -> nn.Sequential:
    layers = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(a, b), nn.Tanh()]
    if out is not None:
        layers.append(nn.Linear(sizes[-1], out))
    else:
        layers = layers[:-1]      # the last layer of phi is linear
    return nn.Sequential(*layers)


def adapt(phi_K: torch.Tensor, Y_K: torch.Tensor, ridge: float, gamma: float) -> torch.Tensor:
    """W (5 x 5) of the ridge least squares Y ~ phi W: the 25-unknown problem, block by block.

    The columns of W are the w_i; a = vec(W) = [w_1; ...; w_5]. One Gram matrix serves
    all five output components. ||a|| is capped at gamma.
    """
    p = phi_K.shape[1]
    G = phi_K.T @ phi_K + ridge * torch.eye(p, dtype=phi_K.dtype)
    W = torch.linalg.solve(G, phi_K.T @ Y_K)
    norm = torch.linalg.norm(W)
    if norm > gamma:
        W = W * (gamma / norm)
    return W


def a_from_W(W) -> np.ndarray:
    return np.asarray(W, dtype=float).T.reshape(-1)   # [w_1; ...; w_5]


def spectral_clip_(net: nn.Module, bound: float) -> None:
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, nn.Linear):
                s = torch.linalg.matrix_norm(m.weight, ord=2)
                if s > bound:
                    m.weight.mul_(bound / s * (1.0 - 1e-6))   # margin: float32 rounding stays under


@dataclass
class Normalization:
    x_mean: np.ndarray
    x_std: np.ndarray
    y_scale: np.ndarray

    @classmethod
    def fit(cls, X: np.ndarray, Y: np.ndarray) -> "Normalization":
        return cls(X.mean(0), np.maximum(X.std(0), 1e-9), np.maximum(Y.std(0), 1e-9))


@dataclass
class DaimlResult:
    phi: nn.Module
    h: nn.Module
    rho: nn.Module | None
    norm: Normalization
    xi: np.ndarray
    a: np.ndarray                 # (n_conditions, 25), physical-unit scaling is in norm.y_scale
    history: list = field(default_factory=list)
    config: DaimlConfig | None = None
    seconds: float = 0.0


# float32: 1.6x faster per iteration than float64 here; the bundle stores float64 anyway.
DTYPE = torch.float32


def _tensors(datasets, norm):
    X = [torch.tensor((d["x"] - norm.x_mean) / norm.x_std, dtype=DTYPE) for d in datasets]
    Y = [torch.tensor(d["y"] / norm.y_scale, dtype=DTYPE) for d in datasets]
    return X, Y


def train_daiml(datasets: list[dict], config: DaimlConfig = DaimlConfig(), progress=None,
                alpha: float | None = None) -> DaimlResult:
    """``datasets``: one dict per span with arrays x (N x 5), y (N x 5) and float xi."""
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    alpha = config.alpha if alpha is None else alpha
    t0 = time.monotonic()
    norm = Normalization.fit(np.vstack([d["x"] for d in datasets]), np.vstack([d["y"] for d in datasets]))
    X, Y = _tensors(datasets, norm)
    n = len(datasets)
    phi = mlp(PHI_SIZES).to(DTYPE)
    h = mlp(H_SIZES, out=n).to(DTYPE)
    opt_phi = torch.optim.Adam(phi.parameters(), lr=config.lr_phi)
    opt_h = torch.optim.Adam(h.parameters(), lr=config.lr_h)
    ce = nn.CrossEntropyLoss()
    chance = math.log(n)
    history = []
    spectral_clip_(phi, config.spectral_bound)
    for it in range(config.iterations):
        feats, labels, mse = [], [], 0.0
        for k in range(n):
            # a small span gets smaller batches (half each), never overlapping ones
            nk = len(X[k])
            ka = min(config.K, nk // 2)
            idx = rng.choice(nk, ka + min(config.B, nk - ka), replace=False)
            ia, ib = idx[:ka], idx[ka:]
            W = adapt(phi(X[k][ia]), Y[k][ia], config.ridge, config.gamma)
            fb = phi(X[k][ib])
            mse = mse + ((fb @ W - Y[k][ib]) ** 2).mean()
            feats.append(fb)
            labels.append(torch.full((len(ib),), k, dtype=torch.long))
        mse = mse / n
        F, L = torch.cat(feats), torch.cat(labels)
        adv = torch.clamp(ce(h(F), L), max=chance)
        loss = mse - alpha * adv
        opt_phi.zero_grad()
        loss.backward()
        opt_phi.step()
        spectral_clip_(phi, config.spectral_bound)
        if alpha > 0 and rng.random() < config.eta:
            d_loss = ce(h(F.detach()), L)
            opt_h.zero_grad()
            d_loss.backward()
            opt_h.step()
        if it % 100 == 0 or it == config.iterations - 1:
            history.append({"iteration": it, "mse": mse.item(), "disc_ce": adv.item()})
            if progress:
                progress(it, config.iterations, mse.item(), adv.item())
    with torch.no_grad():   # the final a_k in float64, from every training sample of the span
        phi64 = phi.to(torch.float64)
        a = np.stack([a_from_W(adapt(phi64(X[k].double()), Y[k].double(), config.ridge, config.gamma))
                      for k in range(n)])
        phi.to(DTYPE)
    xi = np.array([float(d["xi"]) for d in datasets])
    result = DaimlResult(phi, h, None, norm, xi, a, history, config)
    if config.classifier_iterations > 0:
        result.rho = train_classifier(result, datasets, config)
    result.seconds = time.monotonic() - t0
    return result


def train_classifier(result: DaimlResult, datasets, config: DaimlConfig) -> nn.Module:
    """rho: [f; x] (normalized) -> span class, with f the adapted model's prediction for its span."""
    rng = np.random.default_rng(config.seed + 1)
    X, _ = _tensors(datasets, result.norm)
    n = len(datasets)
    with torch.no_grad():
        chi = [torch.cat([result.phi(X[k]) @ torch.tensor(result.a[k].reshape(5, 5).T, dtype=DTYPE), X[k]], dim=1)
               for k in range(n)]
    rho = mlp(RHO_SIZES, out=n).to(DTYPE)
    opt = torch.optim.Adam(rho.parameters(), lr=config.lr_rho)
    ce = nn.CrossEntropyLoss()
    for _ in range(config.classifier_iterations):
        batch, labels = [], []
        for k in range(n):
            idx = rng.choice(len(chi[k]), min(config.B, len(chi[k])), replace=False)
            batch.append(chi[k][idx])
            labels.append(torch.full((len(idx),), k, dtype=torch.long))
        loss = ce(rho(torch.cat(batch)), torch.cat(labels))
        opt.zero_grad()
        loss.backward()
        opt.step()
    return rho


def export_arrays(result: DaimlResult) -> tuple[dict, dict[str, np.ndarray]]:
    """(meta, arrays) for a bundle: every weight as float64, plus normalization, a_k and xi_k."""
    arrays = {}
    for prefix, net in (("phi", result.phi), ("h", result.h), ("rho", result.rho)):
        if net is None:
            continue
        linears = [m for m in net.modules() if isinstance(m, nn.Linear)]
        for i, m in enumerate(linears):
            arrays[f"{prefix}.{i}.weight"] = m.weight.detach().numpy().astype(np.float64)
            arrays[f"{prefix}.{i}.bias"] = m.bias.detach().numpy().astype(np.float64)
    arrays.update({"norm.x_mean": result.norm.x_mean, "norm.x_std": result.norm.x_std,
                   "norm.y_scale": result.norm.y_scale, "a": result.a, "xi": result.xi})
    meta = {"kind": "daiml", "phi_sizes": list(PHI_SIZES), "n_conditions": int(len(result.xi)),
            "config": asdict(result.config) if result.config else None,
            "training_seconds": result.seconds, "history": result.history[-5:]}
    return meta, arrays
