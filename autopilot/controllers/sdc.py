"""State-dependent-coefficient (SDC) model of the learned dynamics about a trim (DESIGN section 6).

The coordinated (Nash game) controller needs, at every control step and for the
estimated state x_n (SI, [V m/s, alpha rad, theta rad, q rad/s, h m]):

    x' = A(x) x + B_u(x) (u - u_e) + B_a(x) delta,    x = x_n - x_e,

built from the learned model x_n' = f(x_n, a) + g(x_n) u. This module provides
that factorization; a separate solver turns it into gains.

The learned model's rows (:mod:`autopilot.learning.model`): the learned rows R (by
default V', alpha', q') are Phi_R(x_n) a with Phi_R = I_|R| (x) (s phi(x~)^T), a in R^(|R| p);
theta' = q and h' = V sin(theta - alpha) come from geometry (``kinematics`` "known", the
only choice when the model does not learn them). The paper's layout (all five rows,
p = 5, a in R^25) is the special case R = 0..4.

Trim of the learned model (:meth:`SdcModel.set_trim`)
    a_ref(xi_e) interpolates the bundle's six adapted a_k linearly between the two
    neighbouring spans: exact at the spans, a convex combination (so ||a_ref|| never
    exceeds the gamma cap the a_k obey), and its manifold coordinate lies on the
    polyline through the c_k, which the "polyline" span map inverts exactly. A spline
    would overshoot between spans. Then a_e is the a closest to
    a_ref (optionally in a diagonal metric) with Phi(x_e) a_e + g(x_e) u_e = 0, which
    makes x = 0 an equilibrium of the learned model at the airframe trim. Phi(x_e)
    is block diagonal (learned row i is s_i phi(x_e)^T), so the correction is one
    rank-one step per learned row (the kinematic rows hold at a level trim exactly). Its size
    (:attr:`SdcTrim.correction_norm`) says how
    far the learned model's equilibrium is from the airframe's.

A(x) (:meth:`SdcModel.at`)
    F(x) = Phi(x_e + x) a_e + g(x_e + x) u_e, F(0) = 0. A(x) = int_0^1 dF/dx(s x) ds
    by Gauss-Legendre (``nodes``), with the analytic Jacobian of the tanh network
    (reverse mode over its 5 outputs, all nodes in one numpy pass) and the analytic
    Jacobian of g(x) u_e (scalar math, ~6 us for 4 nodes; complex step on
    :func:`control_matrix` took ~135 us). A rank-one term then makes A(x) x = F(x) hold to
    rounding: A += r (W x)^T / (x^T W x), r = F - A x, with W = diag(1 / x_std^2)
    the model's state normalization by default, so the correction spreads over the
    states in their training spread instead of landing almost only in the V and h
    columns (metric "euclidean" gives the plain x x^T / x^T x). Below a normalized
    norm of ``RANK_ONE_MIN_NORM`` the term is skipped: there the quadrature is exact
    to rounding, and dividing rounding noise by a tiny x^T W x would only add noise.
    At x = 0 every node sits at the trim, so A(0) = dF/dx(0).

B_u(x) = g(x_n) (throttle column per %), the learned g: the airframe file's with the model's
control-effectiveness residual (:meth:`LearnedModel.control_airframe`). B_a(x) = Phi(x_n) (mode "paper", one
column per entry of a) or Phi(x_n) D (mode "manifold"): D (n_a x r, orthonormal columns) spans
the directions in which the adapted a_k move with xi (SVD of the centred a_k; r
from the variance kept, capped). Columns are signed so that each coordinate
c = D^T (a - a_bar) correlates positively with xi.

Span command (:meth:`SdcModel.span_command`)
    paper, ``span_estimator`` "projection" (default): xi_hat(a) = the span whose drift
    at x_n is closest to Phi(x_n) a (:meth:`LearnedModel.span_estimate`, each learned
    row scaled by its output scale): linear in a, so the span moves continuously with
    the morphing player's output. With the affine span map and bias removal the command
    is xi_e + (Phi(x_n) delta . Phi(x_n) a1) / |Phi(x_n) a1|^2 (scaled rows).
    paper, ``span_estimator`` "classifier" (the paper's Algorithm 3, step 6):
    xi_hat = sum_k xi_k rho_k([Phi(x_n)(a_e + delta); x_n]), a softmax over the training
    spans, which is flat between them (|d xi_hat / d a| ~ 1e-4 measured): the span it
    commands is a staircase. With ``bias_removal`` (default) the command is
    xi_e + xi_hat(a_e + delta) - xi_hat(a_e), both at the same x_n in one classifier
    pass: with delta = 0 it is exactly xi_e at any state. Without it the span
    commanded at the equilibrium is the classifier's reading of a_e (a corrected,
    not a trained, coefficient vector), which moves the plant's equilibrium away
    from the trim the gains were computed for. Measured on the shipped bundle at the
    trim V = 40 m/s, h = 5000 m: at xi_e = 0.2 the reading is 0.200006 (a bias of
    6e-6), but off the six trained spans it is far off (xi_e = 0.3: 0.258 for a_ref,
    0.392 for a_e; xi_e = 0: 0.065 for a_e), since the classifier has only seen the
    six spans.
    manifold: xi_of(c_ref + delta), c_ref = D^T (a_ref - a_bar): the anchor is the
    reference's coordinate, not a_e's, because the trim correction is a model-error
    fix, not a span change. xi_of is by default the least-squares line
    xi ~ w^T c + b through the (c_k, xi_k): smooth, so the span moves linearly with
    delta; measured on the shipped bundle (r = 3) it misses xi_k by at most 1.2e-3 and
    predicts a span left out of the fit within 1.5e-3. The alternative "polyline"
    (closest point on the polyline through the c_k, xi interpolated along the
    segment; piecewise-linear interpolation for r = 1) is exact at the c_k and on
    the interpolated a_ref, but kinked and worse between spans (left-out span within
    0.044). :attr:`Manifold.node_error` and :attr:`Manifold.leave_one_out` hold these
    two measures for the chosen map. With ``bias_removal`` the command is xi_e + xi_of(c_ref + delta) -
    xi_of(c_ref), exactly xi_e at delta = 0 for either map. Both commands are
    clipped to [0, 1]; rate limits belong to the controller.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol, TypeAlias, runtime_checkable

import numpy as np

from morph_core import kernels
from morph_core.airframe import Airframe
from morph_core.errors import ModelUnusableError
from morph_core.longitudinal import N_INPUT, N_STATE, STATE_NAMES, control_matrix
from morph_core.trim import TrimPoint

from ..learning.model import LearnedModel

MODES = ("paper", "manifold")
SPAN_ESTIMATORS = ("projection", "classifier")
METRICS = ("normalized", "euclidean")
SPAN_MAPS = ("linear", "polyline")
DEFAULT_NODES = 4
DEFAULT_VARIANCE = 0.99
DEFAULT_MAX_RANK = 3
RANK_ONE_MIN_NORM = 1e-6  # normalized ||x|| below which the rank-one term is skipped

# A state or input vector as callers pass it: a list, a tuple or an array (each is read into an array).
Vector: TypeAlias = Sequence[float] | np.ndarray


class SdcError(ModelUnusableError):
    """The SDC model was asked for something it cannot give (mode, bundle, state, trim)."""


KINEMATICS = ("known", "learned")
_KINEMATIC_ROWS = [2, 4]  # theta' and h': geometry, no xi dependence


@dataclass(frozen=True)
class SdcPoint:
    """The factorization at one state; arrays in the STATE_NAMES / INPUT_NAMES order."""

    x: np.ndarray  # (5,) x_n - x_e, SI
    A: np.ndarray  # (5, 5) A(x) x = F(x)
    Bu: np.ndarray  # (5, 2) g(x_n); elevator column per rad, throttle column per %
    Ba: np.ndarray  # (5, m_a) Phi(x_n) or Phi(x_n) D
    F: np.ndarray  # (5,) learned x_n' with a = a_e, u = u_e (m/s^2, rad/s, rad/s, rad/s^2, m/s)


@dataclass(frozen=True)
class SdcTrim:
    """The learned model's trim for one airframe trim (x_e, u_e, xi_e)."""

    x_e: np.ndarray  # (5,) SI
    u_e: np.ndarray  # (2,) rad, %
    xi_e: float
    a_ref: np.ndarray  # (n_a,) a(xi_e) of the model's span map
    a_e: np.ndarray  # (n_a,) nearest a with F(0) = 0
    residual_ref: np.ndarray  # (5,) Phi(x_e) a_ref + g(x_e) u_e, physical units of x_n'
    residual_e: np.ndarray  # (5,) the same with a_e (rounding)
    correction_norm: float  # ||a_e - a_ref|| (Euclidean, normalized output units of a)
    c_ref: np.ndarray  # (r,) manifold coordinate of a_ref
    c_e: np.ndarray  # (r,) manifold coordinate of a_e
    xi_hat_ref: float  # classifier at (x_e, a_ref); nan without a classifier
    xi_hat_e: float  # classifier at (x_e, a_e); nan without a classifier
    xi_proj_ref: float = math.nan  # projection span estimate at (x_e, a_ref)
    xi_proj_e: float = math.nan  # projection span estimate at (x_e, a_e)

    @property
    def correction_rel(self) -> float:
        return self.correction_norm / max(float(np.linalg.norm(self.a_ref)), 1e-300)

    def as_dict(self) -> dict:
        return {
            "xi_e": self.xi_e,
            "correction_norm": self.correction_norm,
            "correction_rel": self.correction_rel,
            "residual_ref": dict(zip(STATE_NAMES, map(float, self.residual_ref))),
            "xi_hat_ref": self.xi_hat_ref,
            "xi_hat_e": self.xi_hat_e,
            "xi_proj_ref": self.xi_proj_ref,
            "xi_proj_e": self.xi_proj_e,
        }


@dataclass(frozen=True)
class Manifold:
    """Directions of a that the six spans use, and the map from coordinate back to span."""

    D: np.ndarray  # (n_a, r) orthonormal columns
    a_bar: np.ndarray  # (n_a,) mean of the a_k
    singular_values: np.ndarray  # (min(n_spans, n_a),) of the centred a_k
    variance_kept: float  # sum of the r largest s^2 / sum of all s^2
    c_k: np.ndarray  # (n_spans, r) coordinates of the a_k, spans ascending
    xi_k: np.ndarray  # (n_spans,) ascending
    kind: str  # "interp", "polyline" or "linear"
    node_error: float  # max |xi_of(c_k) - xi_k|
    leave_one_out: np.ndarray  # |xi_of(c_k) - xi_k| with span k left out (interior spans)
    line_coef: np.ndarray  # (r + 1,) least-squares xi ~ w^T c + b (used for kind "linear")

    @property
    def rank(self) -> int:
        return self.D.shape[1]

    def coordinate(self, a) -> np.ndarray:
        return self.D.T @ (np.asarray(a, dtype=float) - self.a_bar)

    def xi_of(self, c) -> float:
        """Span for a manifold coordinate, unclipped."""
        return _xi_of(self.kind, self.c_k, self.xi_k, self.line_coef, np.asarray(c, dtype=float))


@runtime_checkable
class SdcProvider(Protocol):
    """What the coordinated controller asks of a model at every control step."""

    m_a: int

    def set_trim(self, x_e: Vector, u_e: Vector, xi_e: float) -> SdcTrim: ...

    def at(self, x_n: Vector) -> SdcPoint: ...

    def span_command(self, x_n: Vector, delta: Vector) -> float: ...


def _xi_of(kind, c_k, xi_k, line_coef, c) -> float:
    if kind == "interp":
        return float(np.interp(c[0], c_k[:, 0], xi_k))
    if kind == "linear":
        return float(line_coef[:-1] @ c + line_coef[-1])
    # closest point on the polyline c_0 .. c_n; xi linear along each segment
    d = c_k[1:] - c_k[:-1]
    rel = c - c_k[:-1]
    t = (rel * d).sum(axis=1) / (d * d).sum(axis=1)
    np.clip(t, 0.0, 1.0, out=t)
    rel -= t[:, None] * d
    j = int(np.argmin((rel * rel).sum(axis=1)))
    return float(xi_k[j] + t[j] * (xi_k[j + 1] - xi_k[j]))


def build_manifold(
    a_k: np.ndarray,
    xi_k: np.ndarray,
    rank: int | None = None,
    variance: float = DEFAULT_VARIANCE,
    max_rank: int = DEFAULT_MAX_RANK,
    span_map: str = "linear",
) -> Manifold:
    """D from the SVD of the centred a_k and the coordinate -> span map (see module docstring).

    ``span_map``: "linear" (least squares xi ~ w^T c + b) or "polyline" (projection onto
    the polyline through the c_k; piecewise-linear interpolation for r = 1 with monotone c_k,
    and a least-squares line for r = 1 with non-monotone c_k).
    """
    if span_map not in SPAN_MAPS:
        raise SdcError(f"unknown span map {span_map!r}; choose one of {', '.join(SPAN_MAPS)}")
    order = np.argsort(xi_k)
    a_k, xi_k = np.asarray(a_k, dtype=float)[order], np.asarray(xi_k, dtype=float)[order]
    n = len(xi_k)
    if n < 2 or np.any(np.diff(xi_k) <= 0):
        raise SdcError(f"manifold needs at least two distinct spans, bundle has xi = {xi_k.tolist()}")
    a_bar = a_k.mean(axis=0)
    _, s, vt = np.linalg.svd(a_k - a_bar, full_matrices=False)
    share = np.cumsum(s**2) / np.sum(s**2)
    usable = int(np.sum(s > s[0] * 1e-9))
    if rank is None:
        if not 0.0 < variance <= 1.0:
            raise SdcError(f"variance to keep must be in (0, 1], got {variance}")
        rank = min(int(np.searchsorted(share, variance - 1e-12) + 1), max_rank, usable)
    if not 1 <= rank <= usable:
        raise SdcError(f"manifold rank must be 1..{usable} (the a_k span {usable} directions), got {rank}")
    D = vt[:rank].T.copy()
    c_k = (a_k - a_bar) @ D
    flip = np.where((c_k * (xi_k - xi_k.mean())[:, None]).sum(axis=0) < 0, -1.0, 1.0)
    D *= flip
    c_k *= flip
    X = np.column_stack([c_k, np.ones(n)])
    line_coef = np.linalg.lstsq(X, xi_k, rcond=None)[0]
    if span_map == "linear":
        kind = "linear"
    elif rank == 1:
        kind = "interp" if np.all(np.diff(c_k[:, 0]) > 0) else "linear"
    else:
        kind = "polyline"
    node_error = max(abs(_xi_of(kind, c_k, xi_k, line_coef, c) - x) for c, x in zip(c_k, xi_k))
    loo = []
    for k in range(1, n - 1):
        keep = np.arange(n) != k
        coef = np.linalg.lstsq(X[keep], xi_k[keep], rcond=None)[0]
        loo.append(abs(_xi_of(kind, c_k[keep], xi_k[keep], coef, c_k[k]) - xi_k[k]))
    return Manifold(D, a_bar, s, float(share[rank - 1]), c_k, xi_k, kind, float(node_error), np.array(loo), line_coef)


def _vector(v, n: int, what: str) -> np.ndarray:
    try:
        arr = np.array(v, dtype=float)
    except (TypeError, ValueError):
        raise SdcError(f"{what} must be {n} numbers, got {v!r}") from None
    if arr.shape != (n,):
        raise SdcError(f"{what} must be a vector of {n} numbers, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise SdcError(f"{what} must be finite, got {arr.tolist()}")
    return arr


class SdcModel:
    """SDC factorization of a learned model about the airframe trim (see module docstring).

    ``model``: the learned model (bundle); ``airframe``: the autopilot's own airframe
    (its g(x)); ``mode``: "paper" (B_a = Phi, one column per entry of a) or "manifold" (B_a = Phi D);
    ``nodes``: Gauss-Legendre nodes of the line integral; ``rank``/``variance``/
    ``max_rank``: manifold size (rank None: the fewest directions keeping ``variance``
    of the a_k's spread, at most ``max_rank``); ``span_map``: coordinate -> span map of
    manifold mode (:func:`build_manifold`); ``bias_removal``: span command relative
    to the reading at delta = 0; ``span_estimator``: paper mode's span from a,
    "projection" (continuous) or "classifier" (the paper's); ``a_weight``: (n_a,) positive weights of the trim
    correction's metric sum w_j (a_j - a_ref_j)^2 (None: Euclidean);
    ``metric``: the rank-one term's metric, "normalized" or "euclidean";
    ``kinematics``: "known" (default) takes the rows theta' = q and h' = V sin(theta - alpha)
    from geometry instead of the network (and the morphing player cannot act on them),
    "learned" keeps the network's rows, for a model that learns them (the paper's layout).
    """

    def __init__(
        self,
        model: LearnedModel,
        airframe: Airframe,
        mode: str = "paper",
        *,
        nodes: int = DEFAULT_NODES,
        rank: int | None = None,
        variance: float = DEFAULT_VARIANCE,
        max_rank: int = DEFAULT_MAX_RANK,
        span_map: str = "linear",
        bias_removal: bool = True,
        a_weight=None,
        metric: str = "normalized",
        kinematics: str = "known",
        span_estimator: str = "projection",
    ):
        if kinematics not in KINEMATICS:
            raise SdcError(f"unknown kinematics {kinematics!r}; choose one of {', '.join(KINEMATICS)}")
        if kinematics == "learned" and model.kinematic_rows:
            raise SdcError(
                "this model does not learn theta' and h' (they come from geometry): kinematics must be 'known'"
            )
        if span_estimator not in SPAN_ESTIMATORS:
            raise SdcError(f"unknown span estimator {span_estimator!r}; choose one of {', '.join(SPAN_ESTIMATORS)}")
        self.kinematics, self.span_estimator = kinematics, span_estimator
        if mode not in MODES:
            raise SdcError(f"unknown SDC mode {mode!r}; choose one of {', '.join(MODES)}")
        if metric not in METRICS:
            raise SdcError(f"unknown rank-one metric {metric!r}; choose one of {', '.join(METRICS)}")
        if mode == "paper" and span_estimator == "classifier" and not model.rho_layers:
            raise SdcError(
                "the classifier span estimator needs a bundle with a classifier, and this one has "
                "none; use span_estimator 'projection', mode 'manifold' or a bundle trained with one"
            )
        if isinstance(nodes, bool) or not isinstance(nodes, int) or not 1 <= nodes <= 16:
            raise SdcError(f"Gauss-Legendre nodes must be an integer 1..16, got {nodes!r}")
        if len(model.phi_layers) < 2:
            raise SdcError("the feature network must have at least one hidden tanh layer")
        self.model, self.airframe, self.mode = model, airframe, mode
        # B_u = the learned g: the file's with the model's control-effectiveness residual (the file itself
        # for a model without one), in the numpy and the compiled path alike
        self.g_airframe = model.control_airframe(airframe)
        self.nodes, self.bias_removal, self.metric = nodes, bool(bias_removal), metric
        n_a = model.n_a
        self._rows = np.array(model.learned_rows)
        self._n_r, self._p = len(model.learned_rows), model.p
        if a_weight is None:
            self._a_winv = np.ones(n_a)
        else:
            w = _vector(a_weight, n_a, "a_weight")
            if np.any(w <= 0):
                raise SdcError("a_weight entries must be positive")
            self._a_winv = 1.0 / w
        self.manifold = build_manifold(model.a, model.xi, rank, variance, max_rank, span_map)
        self.m_a = n_a if mode == "paper" else self.manifold.rank

        t, w = np.polynomial.legendre.leggauss(nodes)
        self._s = np.append(0.5 * (t + 1.0), 1.0)  # nodes on [0, 1], then x_n itself
        self._w = 0.5 * w
        self._s_list = self._s.tolist()
        self._w_list = self._w.tolist()

        # the network with the input normalization folded into the first layer
        ys = model.y_scale.astype(float)
        self._ys = ys
        layers = [(np.asarray(wt, dtype=float), np.asarray(b, dtype=float)) for wt, b in model.phi_layers]
        w1 = layers[0][0] / model.x_std
        self._hidden = [(w1, layers[0][1] - w1 @ model.x_mean)] + layers[1:-1]
        self._hidden_T = [(np.ascontiguousarray(wt.T), b) for wt, b in self._hidden]
        self._w_out, self._b_out = layers[-1]
        self._w_out_T = np.ascontiguousarray(self._w_out.T)
        self._inv_var = 1.0 / model.x_std.astype(float) ** 2
        self._metric_w = self._inv_var if metric == "normalized" else np.ones(N_STATE)

        # Work buffers of at(): activations of every hidden layer at the nodes and x_n in one
        # block (so 1 - h^2 of all layers is two operations), reverse-mode gradients laid out
        # (output, node, unit) so that the sum over nodes folds into the last product.
        widths = [wt.shape[0] for wt, _ in self._hidden]
        rows = nodes + 1
        self._hbuf = np.empty(rows * sum(widths))
        self._dbuf = np.empty_like(self._hbuf)
        self._h, self._d, off = [], [], 0
        for wd in widths:
            self._h.append(self._hbuf[off : off + rows * wd].reshape(rows, wd))
            self._d.append(self._dbuf[off : off + rows * wd].reshape(rows, wd)[:nodes])
            off += rows * wd
        self._grad = [np.empty((N_STATE, nodes, wd)) for wd in widths]
        self._grad_2d = [g.reshape(N_STATE * nodes, g.shape[2]) for g in self._grad]
        self._grad_first = self._grad[0].reshape(N_STATE, nodes * widths[0])
        self._w1_tiled = np.tile(self._hidden[0][0], (nodes, 1))

        # B_a from the features p: paper Phi = E3 * p (block diagonal on the learned rows),
        # manifold Phi D = p @ E
        n_r, n_p = self._n_r, self._p
        e3 = np.zeros((N_STATE, n_r, 1))
        e3[self._rows, np.arange(n_r), 0] = ys
        self._e3 = e3
        D = self.manifold.D
        r = D.shape[1]
        e_m = np.zeros((n_p, N_STATE, r))
        e_m[:, self._rows, :] = (ys[:, None, None] * D.reshape(n_r, n_p, r)).transpose(1, 0, 2)
        self._e_manifold = np.ascontiguousarray(e_m.reshape(n_p, N_STATE * r))
        # the span line of the projection estimator, as weights (n_r, p) in normalized units
        self._a0_rows = model.a0.reshape(n_r, n_p)
        self._a1_rows = model.a1.reshape(n_r, n_p)

        if model.rho_layers:
            # classifier input [f / y_scale; (x_n - mean) / std]: the state half's normalization
            # folded into the first layer, applied to the raw state
            rho = [(np.asarray(wt, dtype=float), np.asarray(b, dtype=float)) for wt, b in model.rho_layers]
            w_f, w_x = rho[0][0][:, :n_r], rho[0][0][:, n_r:] / model.x_std
            self._rho_f_T = np.ascontiguousarray(w_f.T)
            self._rho_x_T = np.ascontiguousarray(w_x.T)
            self._rho_b0 = rho[0][1] - w_x @ model.x_mean
            self._rho_T = [(np.ascontiguousarray(wt.T), b) for wt, b in rho[1:]]
        else:
            self._rho_T = []
        self._pair = np.empty((2, n_r, n_p))  # a as (learned row, feature) blocks: a_e + delta, a_e
        self._xi_model = model.xi.astype(float)

        self._aero_constants()
        self.trim: SdcTrim | None = None
        self._last_xn: np.ndarray | None = None
        self._last_p: np.ndarray | None = None
        # the same factorization in one compiled call (MORPH_COMPILED=0: the numpy code of at())
        self.kernel = None
        if kernels.enabled():
            from morph_core.kernels.sdc import SdcKernel

            self.kernel = SdcKernel(
                self._hidden,
                self._w_out,
                self._b_out,
                self._s,
                self._w,
                self._rows,
                ys,
                self._e_manifold if mode == "manifold" else None,
                kinematics == "known",
                self._metric_w,
                self._inv_var,
                metric == "normalized",
                self._k,
                self.m_a,
            )

    # ------------------------------------------------------------------ trim

    def a_of_span(self, xi: float) -> np.ndarray:
        """a_ref(xi): the model's a(xi) (its span line, or the a_k interpolated between spans)."""
        try:
            xi = float(xi)
        except (TypeError, ValueError):
            raise SdcError(f"span must be a number, got {xi!r}") from None
        lo, hi = float(self.model.xi.min()), float(self.model.xi.max())
        if not math.isfinite(xi) or not lo <= xi <= hi:
            raise SdcError(
                f"span {xi} is outside the bundle's spans {lo:g}..{hi:g}; the learned model is not extrapolated"
            )
        return self.model.a_at(xi)

    def set_trim(self, x_e: Vector, u_e: Vector, xi_e: float) -> SdcTrim:
        """Anchor the factorization at the airframe trim; computes a_e (see module docstring)."""
        x_e = _vector(x_e, N_STATE, "trim state x_e")
        u_e = _vector(u_e, N_INPUT, "trim inputs u_e")
        self._check_state(x_e, "trim state x_e")
        a_ref = self.a_of_span(xi_e)
        p_e = self.features(x_e)
        g_e = np.array(control_matrix(self.g_airframe, x_e), dtype=float)
        gu = g_e @ u_e
        res_ref = self._drift_at(x_e, p_e, a_ref) + gu
        # per learned row i: min sum w (a_i - a_ref_i)^2 s.t. s_i p_e . a_i = -(g u_e)_i
        winv = self._a_winv.reshape(self._n_r, self._p)
        if not float(p_e @ p_e) > 1e-24:
            raise SdcError(
                f"features vanish at the trim state {x_e.tolist()}: the learned model cannot "
                "be made to hold this equilibrium"
            )
        den = self._ys * np.einsum("ij,j,j->i", winv, p_e, p_e)
        a_e = (a_ref.reshape(self._n_r, self._p) - (res_ref[self._rows] / den)[:, None] * winv * p_e).reshape(-1)
        res_e = self._drift_at(x_e, p_e, a_e) + gu
        c_ref, c_e = self.manifold.coordinate(a_ref), self.manifold.coordinate(a_e)
        if self.model.rho_layers:
            xi_hat_ref, xi_hat_e = self._classify(np.stack([self._drift(p_e, a_ref), self._drift(p_e, a_e)]), x_e)
        else:
            xi_hat_ref = xi_hat_e = math.nan
        xi_proj_ref, xi_proj_e = (self.model.span_estimate(x_e, self.model.f(x_e, a)) for a in (a_ref, a_e))
        self.trim = SdcTrim(
            x_e,
            u_e,
            float(xi_e),
            a_ref,
            a_e,
            res_ref,
            res_e,
            float(np.linalg.norm(a_e - a_ref)),
            c_ref,
            c_e,
            float(xi_hat_ref),
            float(xi_hat_e),
            float(xi_proj_ref),
            float(xi_proj_e),
        )

        # pieces that depend on the trim only: first layer at x_e, output layer folded with a_e,
        # node weights folded into the reverse pass
        self._c1 = x_e @ self._hidden_T[0][0] + self._hidden_T[0][1]
        self._ce = self._features_to_rates(a_e)  # features -> x_n'
        lam = (self._w_out_T @ self._ce).T  # (5, last hidden width)
        self._lam_w = lam[:, None, :] * self._w[None, :, None]
        self._xe_list = x_e.tolist()
        self._de, self._dt = float(u_e[0]), float(u_e[1])
        self._pair[1] = self._pair[0] = a_e.reshape(self._n_r, self._p)
        self._xi_anchor = self.manifold.xi_of(c_ref)
        self._last_xn = self._last_p = None
        if self.kernel is not None:
            self.kernel.set_trim(self._c1, self._ce, self._lam_w[self._rows], x_e, u_e)
        return self.trim

    def set_trim_point(self, trim: TrimPoint) -> SdcTrim:
        """:meth:`set_trim` from a trim of the airframe model (e.g. ``TrimCache.get(...).trim``)."""
        return self.set_trim(trim.state, trim.inputs, trim.xi)

    # ------------------------------------------------------------ per step

    def at(self, x_n: Vector) -> SdcPoint:
        """A(x), B_u(x), B_a(x) and F(x) at the estimated state x_n (SI).

        Uses work buffers of this object: not for concurrent calls from several threads.
        The returned arrays are new on every call.
        """
        tr = self._require_trim()
        xn = self.checked_state(x_n)
        if self.kernel is not None:
            k = self.kernel
            k.at(xn)
            self._last_xn, self._last_p = xn, k.features.copy()
            return SdcPoint(k.x.copy(), k.A.copy(), k.Bu.copy(), k.Ba.copy(), k.F.copy())
        x = xn - tr.x_e
        m = self.nodes

        # forward pass at the nodes x_e + s_k x (rows 0..m-1) and at x_n (row m)
        h = self._h[0]
        np.multiply.outer(self._s, x @ self._hidden_T[0][0], out=h)
        h += self._c1
        np.tanh(h, out=h)
        for (wt, b), nxt in zip(self._hidden_T[1:], self._h[1:]):
            np.matmul(h, wt, out=nxt)
            nxt += b
            np.tanh(nxt, out=nxt)
            h = nxt
        p = h[m] @ self._w_out_T + self._b_out
        F = p @ self._ce

        # reverse pass: sum_k w_k d(Phi a_e)/dx at the nodes
        np.multiply(self._hbuf, self._hbuf, out=self._dbuf)
        np.subtract(1.0, self._dbuf, out=self._dbuf)
        np.multiply(self._lam_w, self._d[-1], out=self._grad[-1])
        for layer in range(len(self._grad) - 1, 0, -1):
            np.matmul(self._grad_2d[layer], self._hidden[layer][0], out=self._grad_2d[layer - 1])
            self._grad[layer - 1] *= self._d[layer - 1]
        A = self._grad_first @ self._w1_tiled

        (g01, g10, g11, g30), (j01, j10, j11, j14, j30, j34) = self._g_part(x.tolist())
        A[0, 1] += j01
        A[1, 0] += j10
        A[1, 1] += j11
        A[1, 4] += j14
        A[3, 0] += j30
        A[3, 4] += j34
        Bu = np.array(((0.0, g01), (g10, g11), (0.0, 0.0), (g30, 0.0), (0.0, 0.0)))
        F[0] += g01 * self._dt
        F[1] += g10 * self._de + g11 * self._dt
        F[3] += g30 * self._de

        if self.kinematics == "known":
            self._known_kinematics(tr.x_e, x, A, F)

        wx = self._metric_w * x
        xwx = float(x @ wx)
        size2 = xwx if self.metric == "normalized" else float(x @ (self._inv_var * x))
        if size2 > RANK_ONE_MIN_NORM**2:
            A += np.multiply.outer((F - A @ x) / xwx, wx)

        if self.mode == "paper":
            Ba = (self._e3 * p).reshape(N_STATE, self.m_a)
        else:
            Ba = (p @ self._e_manifold).reshape(N_STATE, -1)
        if self.kinematics == "known":
            Ba[_KINEMATIC_ROWS] = 0.0
        self._last_xn, self._last_p = xn, p
        return SdcPoint(x, A, Bu, Ba, F)

    def checked_state(self, x_n: Vector) -> np.ndarray:
        """x_n as a new float array, or SdcError: 5 finite numbers, V > 0, inside the atmosphere fit."""
        try:
            xn = np.array(x_n, dtype=float)
        except (TypeError, ValueError):
            raise SdcError(f"state must be 5 numbers [V, alpha, theta, q, h], got {x_n!r}") from None
        if xn.shape != (N_STATE,):
            raise SdcError(f"state must have {N_STATE} entries [V, alpha, theta, q, h], got shape {xn.shape}")
        xl = xn.tolist()
        if not math.isfinite(sum(xl)):  # one test for nan and +-inf in any entry
            raise SdcError(f"state must be finite, got {xl}")
        self._check_state(xl, "state")
        return xn

    def _known_kinematics(self, x_e: np.ndarray, x: np.ndarray, A: np.ndarray, F: np.ndarray) -> None:
        """Rows theta' = q and h' = V sin(theta - alpha) of F and of its line integral, exactly."""
        V_e, gam_e = x_e[0], x_e[2] - x_e[1]
        F[2] = x_e[3] + x[3]
        F[4] = (V_e + x[0]) * math.sin(gam_e + x[2] - x[1]) - V_e * math.sin(gam_e)
        A[2] = (0.0, 0.0, 0.0, 1.0, 0.0)
        s = self._s[:-1]
        V = V_e + s * x[0]
        gam = gam_e + s * (x[2] - x[1])
        sin_w, vcos_w = float(self._w @ np.sin(gam)), float(self._w @ (V * np.cos(gam)))
        A[4] = (sin_w, -vcos_w, vcos_w, 0.0, 0.0)

    def span_command(self, x_n: Vector, delta: Vector) -> float:
        """Span in [0, 1] for the morphing player's output ``delta`` (length m_a) at x_n.

        Manifold mode reads the span from delta alone (x_n is not used).
        """
        tr = self._require_trim()
        delta = _vector(delta, self.m_a, "morphing output delta")
        if self.mode == "manifold":
            xi = self.manifold.xi_of(tr.c_ref + delta)
            if self.bias_removal:
                xi += tr.xi_e - self._xi_anchor
            return min(max(xi, 0.0), 1.0)
        xn, p = self._features_at(x_n)
        if self.span_estimator == "projection":
            return min(max(self._projected_span(xn, p, delta), 0.0), 1.0)
        np.add(self._pair[1], delta.reshape(self._n_r, self._p), out=self._pair[0])
        if self.bias_removal:
            xi_new, xi_zero = self._classify_normalized(self._pair @ p, xn)
            xi = tr.xi_e + xi_new - xi_zero
        else:
            xi = self._classify_normalized((self._pair[0] @ p)[None, :], xn)[0]
        return min(max(float(xi), 0.0), 1.0)

    def _projected_span(self, xn: np.ndarray, p: np.ndarray, delta: np.ndarray) -> float:
        """The projection estimate for a_e + delta at x_n (features p), with bias removal if set."""
        tr = self.trim
        assert tr is not None  # span_command, the only caller, checked it
        if self.model.span_map != "affine":  # piecewise map: the model's general estimator
            est = lambda a: self.model.span_estimate(xn, self.model.f(xn, a))
            xi = est(tr.a_e + delta)
            return tr.xi_e + xi - est(tr.a_e) if self.bias_removal else xi
        d = self._a1_rows @ p  # d f~ / d xi at x_n, normalized rows
        dd = float(d @ d)
        if not dd > 0.0:
            return tr.xi_e
        if self.bias_removal:
            return tr.xi_e + float((delta.reshape(self._n_r, self._p) @ p) @ d) / dd
        f = (self._pair[1] + delta.reshape(self._n_r, self._p)) @ p - self._a0_rows @ p
        return float(f @ d) / dd

    def a_of(self, delta: Vector) -> np.ndarray:
        """The full a the morphing player asks for: a_e + delta (paper) or a_e + D delta (manifold)."""
        tr = self._require_trim()
        delta = _vector(delta, self.m_a, "morphing output delta")
        return tr.a_e + (delta if self.mode == "paper" else self.manifold.D @ delta)

    # ------------------------------------------------------------- helpers

    def features(self, x_n) -> np.ndarray:
        """phi(x_n~) (5,) through the folded layers (equals LearnedModel.features)."""
        z = np.asarray(x_n, dtype=float)
        for w, b in self._hidden:
            z = np.tanh(z @ w.T + b)
        return z @ self._w_out_T + self._b_out

    def network_jacobian(self, x_n, a) -> np.ndarray:
        """d(Phi(x) a)/dx at x_n (5, 5), analytic; the building block of A(x), exposed for checks."""
        z = np.asarray(x_n, dtype=float)
        hs = []
        for w, b in self._hidden:
            z = np.tanh(z @ w.T + b)
            hs.append(z)
        grad = (self._w_out_T @ self._features_to_rates(a)).T
        for (w, _), h in zip(self._hidden[::-1], hs[::-1]):
            grad = (grad * (1.0 - h * h)) @ w
        return grad

    def _features_to_rates(self, a) -> np.ndarray:
        """(p, 5): features -> the network's part of x_n' for coefficients a (zero on unlearned rows)."""
        ce = np.zeros((self._p, N_STATE))
        ce[:, self._rows] = np.asarray(a, dtype=float).reshape(self._n_r, self._p).T * self._ys
        return ce

    def _drift(self, p, a) -> np.ndarray:
        """The network's rows of the drift (5,), zero where the model does not learn."""
        out = np.zeros(N_STATE)
        out[self._rows] = (a.reshape(self._n_r, self._p) @ p) * self._ys
        return out

    def _drift_at(self, x_n, p, a) -> np.ndarray:
        """The drift (5,) as the factorization sees it: the network's rows, geometry for known kinematics."""
        out = self._drift(p, a)
        if self.kinematics == "known":
            out[2] = x_n[3]
            out[4] = x_n[0] * math.sin(x_n[2] - x_n[1])
        return out

    def _features_at(self, x_n):
        """(x_n, phi(x_n~)), the features reused from the last :meth:`at` at the same state."""
        xn = _vector(x_n, N_STATE, "state")
        if self._last_xn is not None and np.array_equal(xn, self._last_xn):
            return xn, self._last_p
        self._check_state(xn, "state")
        return xn, self.features(xn)

    def _classify(self, f_rows: np.ndarray, x_n: np.ndarray) -> np.ndarray:
        """sum_k xi_k rho_k([f; x_n]) per row of f (physical units), as LearnedModel.xi_estimate."""
        return self._classify_normalized(f_rows[:, self._rows] / self._ys, x_n)

    def _classify_normalized(self, fn_rows: np.ndarray, x_n: np.ndarray) -> np.ndarray:
        """The classifier for rows of f / y_scale (M, n_r; learned rows) at one raw state x_n."""
        z = fn_rows @ self._rho_f_T
        z += x_n @ self._rho_x_T + self._rho_b0
        np.tanh(z, out=z)
        last = len(self._rho_T) - 1
        for i, (wt, b) in enumerate(self._rho_T):
            z = z @ wt
            z += b
            if i < last:
                np.tanh(z, out=z)
        z -= z.max(axis=1, keepdims=True)
        np.exp(z, out=z)
        return (z @ self._xi_model) / z.sum(axis=1)

    def _require_trim(self) -> SdcTrim:
        if self.trim is None:
            raise SdcError("no trim set: call set_trim(x_e, u_e, xi_e) before asking for the SDC model")
        return self.trim

    def _check_state(self, xn, what: str) -> None:
        af = self.airframe
        if not xn[0] > 0.0:
            raise SdcError(f"{what}: airspeed must be positive, got {xn[0]} m/s")
        if not (1.0 - xn[4] / 1000.0 / af.h_scale_km > 0.0 and af.T0_K - af.lapse_K_km * xn[4] / 1000.0 > 0.0):
            raise SdcError(f"{what}: altitude {xn[4]} m is outside the atmosphere fit")

    def _aero_constants(self) -> None:
        af = self.g_airframe
        cl, cm = af.aero["CLde"], af.aero["CMde"]
        self._k = (
            af.rho0_kg_m3,
            af.h_scale_km,
            af.rho_exponent,
            af.a_coeff,
            af.T0_K,
            af.lapse_K_km,
            0.5 * af.wing_area_m2,
            af.mass_kg,
            af.thrust_per_pct_N,
            af.chord_m / af.Iy_kg_m2,
            cl.const,
            cl.h_km,
            cl.mach,
            cm.const,
            cm.h_km,
            cm.mach,
        )

    def _g_part(self, x: list):
        """g(x_n) nonzeros (g01, g10, g11, g30) and sum_k w_k d(g u_e)/dx at the nodes.

        The Jacobian nonzeros are (0,1), (1,0), (1,1), (1,4), (3,0), (3,4): g depends on
        V, alpha and h only (xi = 0 in the g fits, :func:`control_matrix`).
        """
        rho0, hs_km, nexp, ac, t0, lapse, half_s, mass, thr, c_iy, cl0, clh, clm, cm0, cmh, cmm = self._k
        de, dt = self._de, self._dt
        ve, ae, _, _, he = self._xe_list
        xv, xa, _, _, xh = x
        j01 = j10 = j11 = j14 = j30 = j34 = 0.0
        sin, cos, sqrt = math.sin, math.cos, math.sqrt
        for k, s in enumerate(self._s_list):
            v, al, h_km = ve + s * xv, ae + s * xa, (he + s * xh) / 1000.0
            base = 1.0 - h_km / hs_km
            rho = rho0 * base**nexp
            tm = t0 - lapse * h_km
            sound = ac * sqrt(tm)
            mach = v / sound
            cl = cl0 + clh * h_km + clm * mach
            cmd = cm0 + cmh * h_km + cmm * mach
            qs = half_s * rho * v * v
            sa, ca = sin(al), cos(al)
            if k == self.nodes:  # the last point is x_n itself: g for B_u and F
                break
            w = self._w_list[k]
            dlnrho = -nexp / (1000.0 * hs_km * base)  # d ln(rho) / dh, 1/m
            dmach_dh = mach * lapse / (2000.0 * tm)  # 1/m
            p = qs / v
            j01 -= w * thr * dt * sa / mass
            j10 += w * (-(de / mass) * (p / v * cl + p * clm / sound) + thr * dt * sa / (mass * v * v))
            j11 -= w * thr * dt * ca / (mass * v)
            j14 -= w * (de / mass) * p * (dlnrho * cl + clh / 1000.0 + clm * dmach_dh)
            j30 += w * c_iy * de * (2.0 * p * cmd + qs * cmm / sound)
            j34 += w * c_iy * de * qs * (dlnrho * cmd + cmh / 1000.0 + cmm * dmach_dh)
        return (
            (thr * ca / mass, -qs * cl / (mass * v), -thr * sa / (mass * v), qs * c_iy * cmd),
            (j01, j10, j11, j14, j30, j34),
        )
