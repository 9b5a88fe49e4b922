"""DAIML (paper Algorithm 1): a span-invariant basis phi(x) with per-span coefficients a_k.

f_R(x, xi) ~ Phi(x) a(xi) on the learned rows R, Phi(x) = I_|R| (x) phi(x)^T,
phi: 5 -> 64 -> 64 -> 32 -> p (tanh between layers, the last layer linear),
a = vec(W) with f_i = phi^T w_i for each learned row i.

What is learned (``DaimlConfig.rows``, ``features``):
- default: the dynamic rows V', alpha', q' (R = 0, 1, 3) with p = 10 features. theta' = q
  and h' = V sin(theta - alpha) are geometry, known exactly, and carry no span
  dependence: the runtime model takes them from geometry (:mod:`.model`). Over the states
  of a real campaign the best linear basis of the truth drift leaves 0.0026 nRMSE with
  p = 5 and is exact with p = 6 for these three rows; a network has to find that basis,
  and spare features make it find a better one: the held-out error falls up to p = 10
  and not beyond (a sweep over 4, 5, 6, 8, 10, 12; docs/learning-stage.md, "Collecting
  data and training", the feature width p).
- preset ``paper``: the paper's architecture exactly, all five rows with p = 5 (a in
  R^25), with the paper's training constants (constant learning rate, ||a|| <= 10). There
  the best possible 5-feature basis leaves 0.24 nRMSE on the worst row.

How the default trains (measured on a 6 x 5 min campaign, docs/learning-stage.md,
"Collecting data and training"): the gamma cap is off (the adapted a_k reached the cap and
were scaled down, a systematic error of 0.1-0.3 nRMSE), the learning rate falls from 3e-3 to
1e-5 (cosine), and the meta-training ends with ``polish_iterations`` full-batch L-BFGS steps
in float64 (:func:`_polish`): Adam's batches stop improving near 0.02-0.03 nRMSE, the polish
takes the held-out error below 0.01. With the polish the adversarial weight alpha matters
less than the spans differ (alpha 0.1: 0.0033-0.0049 per span, alpha 0: 0.0037-0.0064), so
the paper's 0.1 stays. The polish and the final a_k use the span structure of the Table III
fits, a_k = a0 + xi_k a1 (``span_structure`` "affine", :func:`adapt_line`): the six spans
share one line of coefficients, which halved the held-out error where a span's last flight
minutes left the states its own data covered (0.030 -> 0.014 worst, p = 6). The paper preset
keeps one free a_k per span.

Decisions (DESIGN section 5):
- inputs are normalized globally (mean/std); outputs only scaled (y / std),
  so f stays exactly linear in a in physical units;
- each meta-iteration adapts a_k on a batch of every span and scores the
  disjoint batch, so the discriminator sees mixed conditions and can learn;
- the adversarial term is -alpha * min(CE, ln 6): it stops pushing once the
  discriminator is at chance (CE alone has no lower bound);
- the per-condition least squares is ridge (the Gram matrix of phi can be
  badly conditioned under the adversarial term), solved as one K x p
  problem per learned row, all sharing one Gram matrix;
- after every Adam step each phi layer's spectral norm is clipped to
  ``spectral_bound``, and every adapted a is capped at ||a|| <= gamma (if set).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from torch import nn

from .dataset import row_inputs
from .model import DYNAMIC_ROWS, G_RESIDUAL_LIMIT, G_TERMS, LAYOUT_VERSION, g_regressors, input_matrix

N_STATE = 5
PHI_HIDDEN = (64, 64, 32)
H_HIDDEN = 128  # discriminator p -> 128 -> n_conditions
RHO_HIDDEN = (200, 200, 128)  # classifier (|R| + 5) -> 200 -> 200 -> 128 -> n_conditions
ALL_ROWS = (0, 1, 2, 3, 4)
DEFAULT_FEATURES = 10
PRESETS = {
    # the default: the rows a span changes, trained to the accuracy the measurement allows
    "dynamic": {
        "rows": DYNAMIC_ROWS,
        "features": DEFAULT_FEATURES,
        "iterations": 3000,
        "gamma": None,
        "lr_phi": 3e-3,
        "lr_final": 0.003,
        "polish_iterations": 200,
    },
    # paper Algorithm 1 exactly: all five rows, p = 5, ||a|| <= 10, constant learning rate, the file's g
    "paper": {
        "rows": ALL_ROWS,
        "features": 5,
        "iterations": 6000,
        "gamma": 10.0,
        "lr_phi": 1e-3,
        "lr_final": 1.0,
        "polish_iterations": 0,
        "span_structure": "free",
        "g_residual": False,
    },
}
PHI_SIZES = (N_STATE, *PHI_HIDDEN, 5)  # the paper's phi
SPAN_STRUCTURES = ("affine", "free")


def phi_sizes(features: int) -> tuple[int, ...]:
    return (N_STATE, *PHI_HIDDEN, features)


@dataclass(frozen=True)
class DaimlConfig:
    """Training settings; the defaults are the ``dynamic`` preset (:data:`PRESETS`)."""

    rows: tuple[int, ...] = DYNAMIC_ROWS  # learned rows of x_n' (the others from geometry)
    features: int = DEFAULT_FEATURES  # p, the width of phi
    iterations: int = 3000  # meta-iterations (Adam)
    K: int = 256  # adaptation batch per condition
    B: int = 256  # training batch per condition (disjoint from K)
    alpha: float = 0.1
    eta: float = 0.5
    gamma: float | None = None  # cap on ||a|| (None: no cap)
    ridge: float = 0.1
    spectral_bound: float = 2.0
    lr_phi: float = 3e-3
    lr_final: float = 0.003  # the learning rates fall to this fraction by the end (cosine; 1: constant)
    lr_h: float = 1e-3
    classifier_iterations: int = 3000
    lr_rho: float = 1e-3
    polish_iterations: int = 200  # full-batch L-BFGS steps on phi after the meta-training (0: none)
    polish_samples: int = 4000  # samples per span in that phase
    span_structure: str = "affine"  # final a_k (and the polish): "affine" a_k = a0 + xi_k a1, "free" per span
    g_residual: bool = True  # learn the control-effectiveness residual c (model.G_TERMS) with a
    seed: int = 0
    threads: int = 1

    def __post_init__(self) -> None:
        rows = tuple(int(r) for r in self.rows)
        object.__setattr__(self, "rows", rows)
        if sorted(set(rows)) != list(rows) or not set(DYNAMIC_ROWS) <= set(rows) or not set(rows) <= set(ALL_ROWS):
            raise ValueError(
                f"learned rows must include 0, 1, 3 (V', alpha', q') and be a sorted subset of 0..4, got {rows}"
            )
        if not 1 <= int(self.features) <= 64:
            raise ValueError(f"features must be 1..64, got {self.features}")
        if self.span_structure not in SPAN_STRUCTURES:
            raise ValueError(f"span structure must be one of {', '.join(SPAN_STRUCTURES)}, got {self.span_structure!r}")
        if self.iterations < 0 or self.classifier_iterations < 0 or self.K < 1 or self.B < 1:
            raise ValueError("iterations must be >= 0 and batch sizes >= 1")

    @classmethod
    def preset(cls, name: str, **changes) -> DaimlConfig:
        if name not in PRESETS:
            raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
        return cls(**{**PRESETS[name], **changes})


def mlp(sizes, out: int | None = None) -> nn.Sequential:
    layers = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(a, b), nn.Tanh()]
    if out is not None:
        layers.append(nn.Linear(sizes[-1], out))
    else:
        layers = layers[:-1]  # the last layer of phi is linear
    return nn.Sequential(*layers)


def _solve_with_residual(G, PY, PZ=None, ZZ=None, ZY=None, ridge_c: float = 0.0):
    """(W, c) of the normal equations [G x I, B; B^T, ZZ] [vec W; c] = [PY; ZY] with B from PZ.

    G (q x q) is the features' Gram matrix, shared by the |R| learned rows; PY (q x |R|); PZ
    (q x |R| x T), ZZ (T x T), ZY (T,) the cross terms of the g residual's T regressors (None: no
    residual, c is None). c by its Schur complement, then W.
    """
    Ginv_PY = torch.linalg.solve(G, PY)
    if PZ is None:
        return Ginv_PY, None
    q, n_r, T = PZ.shape
    Ginv_PZ = torch.linalg.solve(G, PZ.reshape(q, n_r * T)).reshape(q, n_r, T)
    S = ZZ - torch.einsum("qrt,qrs->ts", PZ, Ginv_PZ) + ridge_c * torch.eye(T, dtype=G.dtype)
    c = torch.linalg.solve(S, ZY - torch.einsum("qrt,qr->t", PZ, Ginv_PY))
    return Ginv_PY - torch.einsum("qrt,t->qr", Ginv_PZ, c), c


def adapt(
    phi_K: torch.Tensor, Y_K: torch.Tensor, ridge: float, gamma: float | None, Z_K: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """(W, c): W (p x |R|) of the ridge least squares Y ~ phi W + Z c, c (T,) the g residual (None without
    ``Z_K``, (K x |R| x T): the regressors of :func:`.model.g_regressors`, scaled as Y).

    The columns of W are the w_i; a = vec(W) = [w_1; ...]. One Gram matrix serves
    every learned row. ||a|| is capped at gamma (None: no cap).
    """
    p = phi_K.shape[1]
    G = phi_K.T @ phi_K + ridge * torch.eye(p, dtype=phi_K.dtype)
    if Z_K is None:
        W, c = _solve_with_residual(G, phi_K.T @ Y_K)
    else:
        W, c = _solve_with_residual(
            G,
            phi_K.T @ Y_K,
            torch.einsum("kq,krt->qrt", phi_K, Z_K),
            torch.einsum("krt,krs->ts", Z_K, Z_K),
            torch.einsum("krt,kr->t", Z_K, Y_K),
            ridge,
        )
    norm = torch.linalg.norm(W)
    if gamma is not None and norm > gamma:
        W = W * (gamma / norm)
    return W, c


def adapt_line(feats, Ys, xi, ridge: float, Zs=None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """(W0, W1, c): W0, W1 each p x |R|, the least squares Y_k ~ phi_k (W0 + xi_k W1) + Z_k c over every
    span at once (c None without ``Zs``: the g residual is one for the aircraft, whatever the span).

    The span structure the Table III fits have (f = f0 + xi f1): the spans share one line of
    coefficients, so what each span's data leave open the others pin down. Each span weighs
    the same (its squared errors are averaged over its own samples).
    """
    p = feats[0].shape[1]
    # the ridge as in :func:`adapt` (on a sum of squares), so it weighs the same per sample
    ridge_n = ridge / (sum(len(f) for f in feats) / len(feats))
    G = ridge_n * torch.eye(2 * p, dtype=feats[0].dtype)
    # the normal equations' blocks, summed over the spans (tensors from the first span on)
    PY: torch.Tensor | float = 0.0
    PZ: torch.Tensor | float = 0.0
    ZZ: torch.Tensor | float = 0.0
    ZY: torch.Tensor | float = 0.0
    for k, (f, y, x) in enumerate(zip(feats, Ys, xi)):
        z = torch.cat([f, float(x) * f], dim=1)
        G = G + z.T @ z / len(z)
        PY = PY + z.T @ y / len(z)
        if Zs is not None:
            Z = Zs[k]
            PZ = PZ + torch.einsum("kq,krt->qrt", z, Z) / len(z)
            ZZ = ZZ + torch.einsum("krt,krs->ts", Z, Z) / len(z)
            ZY = ZY + torch.einsum("krt,kr->t", Z, y) / len(z)
    if Zs is None:
        W, c = _solve_with_residual(G, PY)
    else:
        W, c = _solve_with_residual(G, PY, PZ, ZZ, ZY, ridge_n)
    return W[:p], W[p:], c


def a_from_W(W) -> np.ndarray:
    return np.asarray(W, dtype=float).T.reshape(-1)  # [w_1; ...] one block of p per learned row


def spectral_clip_(net: nn.Module, bound: float) -> None:
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, nn.Linear):
                s = torch.linalg.matrix_norm(m.weight, ord=2)
                if s > bound:
                    m.weight.mul_(bound / s * (1.0 - 1e-6))  # margin: float32 rounding stays under


@dataclass
class Normalization:
    x_mean: np.ndarray
    x_std: np.ndarray
    y_scale: np.ndarray

    @classmethod
    def fit(cls, X: np.ndarray, Y: np.ndarray) -> Normalization:
        return cls(X.mean(0), np.maximum(X.std(0), 1e-9), np.maximum(Y.std(0), 1e-9))


@dataclass
class DaimlResult:
    phi: nn.Module
    h: nn.Module
    rho: nn.Module | None
    norm: Normalization
    xi: np.ndarray
    a: np.ndarray  # (n_conditions, |R| p), physical-unit scaling is in norm.y_scale
    g_residual: np.ndarray | None = None  # (len(G_TERMS),) c, None when not learned
    history: list = field(default_factory=list)
    config: DaimlConfig | None = None
    seconds: float = 0.0
    phase_seconds: dict = field(default_factory=dict)  # meta-training, polish, classifier


# float32: 1.6x faster per iteration than float64 here; the bundle stores float64 anyway.
DTYPE = torch.float32


def _tensors(datasets, norm, rows):
    X = [torch.tensor((d["x"] - norm.x_mean) / norm.x_std, dtype=DTYPE) for d in datasets]
    Y = [torch.tensor(d["y"][:, list(rows)] / norm.y_scale, dtype=DTYPE) for d in datasets]
    return X, Y


def residual_regressors(datasets, airframe, norm, rows) -> list[torch.Tensor]:
    """Per span, the g residual's regressors Z (N x |R| x T) from its x and u and the file's g, scaled as Y."""
    out = []
    for d in datasets:
        Z = g_regressors(input_matrix(airframe, d["x"]), row_inputs(d))[:, list(rows), :] / norm.y_scale[None, :, None]
        out.append(torch.tensor(Z, dtype=DTYPE))
    return out


def train_daiml(
    datasets: list[dict], config: DaimlConfig = DaimlConfig(), progress=None, alpha: float | None = None, airframe=None
) -> DaimlResult:
    """``datasets``: one dict per span with arrays x (N x 5), y (N x 5), u (N x 2) and float xi.

    Only the rows ``config.rows`` of y are learned. With ``config.g_residual`` and inputs u in every
    dataset the control-effectiveness residual c is learned with the a (data without inputs say nothing
    about g); ``airframe`` is the file whose g computed y (default: the autopilot's, as collect uses).
    """
    learn_g = config.g_residual and all("u" in d for d in datasets)
    if learn_g and airframe is None:
        from morph_core.airframe import load_airframe

        from .. import DEFAULT_AIRFRAME, data_path

        airframe = load_airframe(data_path(DEFAULT_AIRFRAME))
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    alpha = config.alpha if alpha is None else alpha
    t0 = time.monotonic()
    rows = list(config.rows)
    norm = Normalization.fit(np.vstack([d["x"] for d in datasets]), np.vstack([d["y"][:, rows] for d in datasets]))
    X, Y = _tensors(datasets, norm, rows)
    Z = residual_regressors(datasets, airframe, norm, rows) if learn_g else None
    n = len(datasets)
    phi = mlp(phi_sizes(config.features)).to(DTYPE)
    h = mlp((config.features, H_HIDDEN), out=n).to(DTYPE)
    opt_phi = torch.optim.Adam(phi.parameters(), lr=config.lr_phi)
    opt_h = torch.optim.Adam(h.parameters(), lr=config.lr_h)
    total = max(config.iterations - 1, 1)
    schedule = lambda it: config.lr_final + (1.0 - config.lr_final) * 0.5 * (1.0 + math.cos(math.pi * it / total))
    ce = nn.CrossEntropyLoss()
    chance = math.log(n)
    history = []
    spectral_clip_(phi, config.spectral_bound)
    for it in range(config.iterations):
        for opt, lr in ((opt_phi, config.lr_phi), (opt_h, config.lr_h)):
            for group in opt.param_groups:
                group["lr"] = lr * schedule(it)
        feats: list[torch.Tensor] = []
        labels: list[torch.Tensor] = []
        mse = torch.zeros((), dtype=DTYPE)  # the spans' mean squared errors summed (0-d, as each mean)
        for k in range(n):
            # a small span gets smaller batches (half each), never overlapping ones
            nk = len(X[k])
            ka = min(config.K, nk // 2)
            idx = rng.choice(nk, ka + min(config.B, nk - ka), replace=False)
            ia, ib = idx[:ka], idx[ka:]
            W, c = adapt(phi(X[k][ia]), Y[k][ia], config.ridge, config.gamma, None if Z is None else Z[k][ia])
            fb = phi(X[k][ib])
            pred = fb @ W if c is None or Z is None else fb @ W + Z[k][ib] @ c  # c is None without Z
            mse = mse + ((pred - Y[k][ib]) ** 2).mean()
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
    phases = {"meta_training": time.monotonic() - t0}
    if config.polish_iterations > 0:
        t1 = time.monotonic()
        history.append(
            {
                "polish_iterations": config.polish_iterations,
                "mse": _polish(phi, X, Y, [float(d["xi"]) for d in datasets], config, rng, Z),
            }
        )
        phases["polish"] = time.monotonic() - t1
    xi = np.array([float(d["xi"]) for d in datasets])
    g_res = None
    with torch.no_grad():  # the final a_k (and c) in float64, from every training sample
        phi64 = phi.to(torch.float64)
        feats = [phi64(X[k].double()) for k in range(n)]
        Ys = [Y[k].double() for k in range(n)]
        a, c = _final_fit(feats, Ys, xi, config, None if Z is None else [z.double() for z in Z])
        if c is not None and bool(torch.all(c.abs() < G_RESIDUAL_LIMIT)):
            g_res = c.numpy().astype(np.float64)
        elif c is not None:
            # the data do not identify the control effectiveness (too short, too little excitation): the
            # model keeps the file's g, refitted without the residual, and the history says so
            history.append({"g_residual_not_identified": c.numpy().astype(np.float64).tolist()})
            a, _ = _final_fit(feats, Ys, xi, config, None)
        phi.to(DTYPE)
    result = DaimlResult(phi, h, None, norm, xi, a, g_res, history, config)
    if config.classifier_iterations > 0:
        t1 = time.monotonic()
        result.rho = train_classifier(result, datasets, config)
        phases["classifier"] = time.monotonic() - t1
    result.seconds = time.monotonic() - t0
    result.phase_seconds = phases
    return result


def _final_fit(feats, Ys, xi, config: DaimlConfig, Zs):
    """(a_k per span, c or None) in float64 from every training sample: the span line (capped with the a_k
    kept on one line) or one fit per span (c their mean: one aircraft)."""
    if config.span_structure == "affine":
        W0, W1, c = adapt_line(feats, Ys, xi, config.ridge, Zs)
        a = np.stack([a_from_W((W0 + float(x) * W1).numpy()) for x in xi])
        largest = float(np.linalg.norm(a, axis=1).max())
        if config.gamma is not None and largest > config.gamma:
            a *= config.gamma / largest
        return a, c
    fits = [
        adapt(f, y, config.ridge, config.gamma, None if Zs is None else Zs[k])
        for k, (f, y) in enumerate(zip(feats, Ys))
    ]
    a = np.stack([a_from_W(W) for W, _ in fits])
    return a, None if Zs is None else torch.stack([c for _, c in fits if c is not None]).mean(0)


class _SpectralCap(nn.Module):
    """Weight parametrization W -> W * min(1, bound / ||W||_2): the spectral bound held during L-BFGS."""

    def __init__(self, bound: float):
        super().__init__()
        self.bound = bound

    def forward(self, w: torch.Tensor) -> torch.Tensor:
        # margin: the weights are rounded to float32 afterwards and must stay under the bound
        return w * torch.clamp(self.bound * (1.0 - 1e-5) / torch.linalg.matrix_norm(w, ord=2), max=1.0)


def _polish(phi: nn.Module, X, Y, xi, config: DaimlConfig, rng, Z=None) -> float:
    """Full-batch L-BFGS in float64 on sum_k mean ||Y_k - phi_k W_k(phi)||^2 (variable projection).

    W_k is the least squares of span k ("free"), or W0 + xi_k W1 from the line through all
    spans at once ("affine", :func:`adapt_line`). The meta-training's objective with every
    sample both adapting and scored: Adam's noisy batches stop improving at an nRMSE of a
    few per cent, this phase takes the fit to what the features can represent. The spectral
    bound of every layer holds throughout (a parametrization, baked into the weights at the end).
    """
    from torch.nn.utils import parametrize

    phi.to(torch.float64)
    linears = [m for m in phi.modules() if isinstance(m, nn.Linear)]
    for m in linears:
        parametrize.register_parametrization(m, "weight", _SpectralCap(config.spectral_bound))
    picks = [rng.choice(len(x), min(config.polish_samples, len(x)), replace=False) for x in X]
    Xs = [X[k][i].double() for k, i in enumerate(picks)]
    Ys = [Y[k][i].double() for k, i in enumerate(picks)]
    Zs = None if Z is None else [Z[k][i].double() for k, i in enumerate(picks)]
    opt = torch.optim.LBFGS(
        phi.parameters(),
        lr=1.0,
        max_iter=config.polish_iterations,
        history_size=50,
        line_search_fn="strong_wolfe",
        tolerance_grad=0.0,
        tolerance_change=0.0,
    )

    def objective():
        feats = [phi(x) for x in Xs]
        if config.span_structure == "affine":
            W0, W1, c = adapt_line(feats, Ys, xi, config.ridge, Zs)
            fits = [(W0 + float(x) * W1, c) for x in xi]
        else:
            fits = [
                adapt(f, y, config.ridge, None, None if Zs is None else Zs[k])
                for k, (f, y) in enumerate(zip(feats, Ys))
            ]
        zs = Zs or []  # a residual c comes only with Z
        preds = [f @ W if c is None else f @ W + zs[k] @ c for k, (f, (W, c)) in enumerate(zip(feats, fits))]
        return sum(((pr - y) ** 2).mean() for pr, y in zip(preds, Ys)) / len(Xs)

    def closure():
        opt.zero_grad()
        loss = objective()
        loss.backward()
        return loss

    try:
        opt.step(closure)
        with torch.no_grad():
            final = float(objective())
    finally:
        for m in linears:
            parametrize.remove_parametrizations(m, "weight", leave_parametrized=True)
        phi.to(DTYPE)
    return final


def train_classifier(result: DaimlResult, datasets, config: DaimlConfig) -> nn.Module:
    """rho: [f; x] (normalized) -> span class, with f the adapted model's prediction for its span
    (learned rows only)."""
    rng = np.random.default_rng(config.seed + 1)
    X, _ = _tensors(datasets, result.norm, config.rows)
    n, n_r = len(datasets), len(config.rows)
    with torch.no_grad():
        chi = [
            torch.cat(
                [result.phi(X[k]) @ torch.tensor(result.a[k].reshape(n_r, config.features).T, dtype=DTYPE), X[k]], dim=1
            )
            for k in range(n)
        ]
    rho = mlp((n_r + N_STATE, *RHO_HIDDEN), out=n).to(DTYPE)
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


def export_arrays(result: DaimlResult, span_map: str = "affine") -> tuple[dict, dict[str, np.ndarray]]:
    """(meta, arrays) for a bundle: every weight as float64, plus normalization, a_k and xi_k.

    ``meta["layout"]`` records the learned rows, p and the span map (:func:`.model.layout_of`).
    """
    arrays = {}
    for prefix, net in (("phi", result.phi), ("h", result.h), ("rho", result.rho)):
        if net is None:
            continue
        linears = [m for m in net.modules() if isinstance(m, nn.Linear)]
        for i, m in enumerate(linears):
            arrays[f"{prefix}.{i}.weight"] = m.weight.detach().numpy().astype(np.float64)
            arrays[f"{prefix}.{i}.bias"] = m.bias.detach().numpy().astype(np.float64)
    arrays.update(
        {
            "norm.x_mean": result.norm.x_mean,
            "norm.x_std": result.norm.x_std,
            "norm.y_scale": result.norm.y_scale,
            "a": result.a,
            "xi": result.xi,
        }
    )
    if result.g_residual is not None:
        arrays["g.residual"] = np.asarray(result.g_residual, dtype=np.float64)
    cfg = result.config or DaimlConfig()
    meta = {
        "kind": "daiml",
        "phi_sizes": list(phi_sizes(cfg.features)),
        "n_conditions": int(len(result.xi)),
        "layout": {
            "version": LAYOUT_VERSION,
            "learned_rows": list(cfg.rows),
            "features": int(cfg.features),
            "span_map": span_map,
            **({"g_terms": list(G_TERMS)} if result.g_residual is not None else {}),
        },
        "config": {**asdict(result.config), "rows": list(result.config.rows)} if result.config else None,
        "training_seconds": result.seconds,
        "phase_seconds": result.phase_seconds,
        "history": result.history[-5:],
    }
    return meta, arrays
