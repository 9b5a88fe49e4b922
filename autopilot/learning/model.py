"""The learned model at run time, in numpy (a single state costs microseconds, not a torch call).

The drift of the aircraft, x_n' = f(x_n, xi) + g(x_n) u, is split by rows:

- the learned rows (by default V', alpha', q'): f_i(x_n) = s_i phi(x~)^T w_i, with
  phi: 5 -> ... -> p the feature network, x~ = (x_n - mean) / std, s_i the output
  scale and a = [w_i for each learned row] (length p per learned row);
- the kinematic rows theta' = q and h' = V sin(theta - alpha), from geometry whenever
  the model does not learn them. They carry no span dependence and no unknowns.

The paper's layout (``paper`` preset: all five rows learned, p = 5, a in R^25) is the
same machinery with no kinematic rows. Older bundles, written before the layout was
recorded, are that layout and load as such.

Control effectiveness: x_n' = f(x_n, xi) + g(x_n) u with g the autopilot's airframe file's
input matrix, corrected by three learned factors (``g_residual`` c, :data:`G_TERMS`): thrust over
mass (the throttle column, V' and alpha' rows) x (1 + c_thrust), elevator lift (alpha' row) x
(1 + c_lift), elevator moment (q' row) x (1 + c_moment). An aircraft whose thrust, mass or
elevator derivatives CLde, CMde differ from its data sheet has exactly this g (up to the
h- and Mach-terms of the derivative fits, scaled with the rest); it is control-affine, so
the trims, the SDC factorization and the games take it as B_u = g (:meth:`control_airframe`:
the file with those three quantities scaled). What it cannot represent: input effects the
file has no entry for (elevator drag on V', a thrust-line moment on q'). Bundles without a
residual (older ones, the paper preset) have c = 0: the file's g.

Span dependence: ``a(xi)`` comes from the adapted a_k of the training spans, either the
least-squares line a0 + xi a1 through them (span map "affine", the default: the
Table III fits are affine in xi, so the truth drift is f0(x) + xi f1(x) and the ideal
a(xi) is a line) or piecewise-linear interpolation between neighbouring spans
("interpolate", the older bundles' map; held constant beyond the end spans).

Interfaces others build on (shapes: one state (5,) -> (5,), or a batch (M, 5) with
spans (M,) or one span -> (M, 5); physical units, STATE_NAMES order):

- :meth:`LearnedModel.drift` (x, xi): the full 5-row drift f(x, xi). Pure numpy and
  stateless, smooth (tanh network) in x and affine (or piecewise affine) in xi, so a
  trim solver can call it freely; :meth:`drift_jacobian` gives d drift / dx (5, 5)
  analytically for its Newton steps.
- :meth:`drift_span_derivative` (x, xi): d drift / d xi, exactly Phi(x) a1 = f1(x) with
  the affine span map.
- :meth:`a_at` (xi), :meth:`features` (x), :meth:`f` (x, a), :meth:`Phi` (x).
- :meth:`span_estimate` (x, f): the span that best explains a drift f (measured y, or
  Phi(x) a of an adapted or commanded a) at states x, continuous (linear) in f and so in a.
- :meth:`xi_estimate` (f, x): the paper's classifier (a softmax over the training spans),
  kept for ``csdre_paper``.
- :meth:`f_as_flown` (x, xi): the drift with a at each sample's span, any number of
  samples (the vehicle's validator and the learner use it); :meth:`y_as_flown` (x, xi, u,
  airframe) adds the g residual's part c Z(x, u) of y = x' - g_file(x) u.
- :meth:`control_airframe` (airframe): the airframe whose ``control_matrix`` is the learned g.
- Attributes: ``learned_rows`` (tuple of row indices), ``kinematic_rows``, ``p``
  (features), ``n_a`` (length of a), ``span_map``, ``a`` (n_spans, n_a), ``xi``,
  ``g_residual`` (3,), ``coverage`` (:class:`.coverage.Coverage` or None).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from morph_core.airframe import Airframe
from morph_core.longitudinal import I_ALPHA, I_THETA, I_V, control_matrix

from .bundle import BundleError, load_bundle, unpack_bundle
from .defaults import REGENERATE

N = 5
LAYOUT_VERSION = 2
DYNAMIC_ROWS = (0, 1, 3)  # V', alpha', q': what a span changes
KINEMATIC_ROWS = (2, 4)  # theta' = q, h' = V sin(theta - alpha): geometry
SPAN_MAPS = ("affine", "interpolate")
#: the control-effectiveness residual's terms, and the (row, input) entries of g each one scales
G_TERMS = ("thrust", "elevator_lift", "elevator_moment")
G_TERM_ENTRIES = {"thrust": ((0, 1), (1, 1)), "elevator_lift": ((1, 0),), "elevator_moment": ((3, 0),)}
G_RESIDUAL_LIMIT = 0.9  # |c| < this: a factor 1 + c stays positive (a sign flip is another aircraft)
_REGENERATE_HINT = "regenerate it with: " + " && ".join(REGENERATE)


def kinematic_drift(x: np.ndarray) -> np.ndarray:
    """(theta', h') = (q, V sin(theta - alpha)) for states (M, 5): (M, 2)."""
    return np.column_stack([x[:, 3], x[:, 0] * np.sin(x[:, 2] - x[:, 1])])


def layout_of(meta: dict) -> dict:
    """The row layout a bundle's metadata declares; the paper's five-row layout for older bundles.

    Raises BundleError for a layout this software does not know, with the reason.
    """
    lay = meta.get("layout") if isinstance(meta, dict) else None
    if lay is None:
        return {
            "version": LAYOUT_VERSION,
            "learned_rows": list(range(N)),
            "features": None,
            "span_map": "interpolate",
            "legacy": True,
            "g_terms": None,
        }
    if not isinstance(lay, dict):
        raise BundleError(f"bundle layout must be a table, got {type(lay).__name__}; {_REGENERATE_HINT}")
    if lay.get("version") != LAYOUT_VERSION:
        raise BundleError(
            f"unknown bundle row layout version {lay.get('version')!r} (this autopilot reads "
            f"version {LAYOUT_VERSION}); {_REGENERATE_HINT}"
        )
    rows = lay.get("learned_rows")
    if (
        not isinstance(rows, list)
        or not all(isinstance(r, int) and not isinstance(r, bool) for r in rows)
        or sorted(set(rows)) != rows
        or not set(DYNAMIC_ROWS) <= set(rows)
        or not set(rows) <= set(range(N))
    ):
        raise BundleError(
            f"unknown row layout: learned rows {rows!r}; V', alpha' and q' (rows 0, 1, 3) must be "
            "learned, theta' and h' (rows 2, 4) learned or taken from geometry"
        )
    p = lay.get("features")
    if not isinstance(p, int) or isinstance(p, bool) or not 1 <= p <= 64:
        raise BundleError(f"bundle layout: features must be an integer 1..64, got {p!r}")
    span_map = lay.get("span_map", "affine")
    if span_map not in SPAN_MAPS:
        raise BundleError(f"bundle layout: unknown span map {span_map!r} (known: {', '.join(SPAN_MAPS)})")
    g_terms = lay.get("g_terms")
    if g_terms is not None and g_terms != list(G_TERMS):
        raise BundleError(
            f"bundle layout: unknown g residual terms {g_terms!r} (this autopilot knows {', '.join(G_TERMS)})"
        )
    return {
        "version": LAYOUT_VERSION,
        "learned_rows": rows,
        "features": p,
        "span_map": span_map,
        "legacy": False,
        "g_terms": g_terms,
    }


def input_matrix(af: Airframe, x) -> np.ndarray:
    """g(x) of an airframe for states (M, 5): (M, 5, 2), elevator column per rad, throttle column per %."""
    x2 = np.asarray(x, dtype=float).reshape(-1, N)
    rows = control_matrix(af, tuple(x2.T), lib=np)
    out = np.zeros((len(x2), N, 2))
    for i, row in enumerate(rows):
        for j, v in enumerate(row):
            out[:, i, j] = v
    return out


def g_regressors(G: np.ndarray, u) -> np.ndarray:
    """Z (M, 5, len(G_TERMS)): the part of g(x) u each term of the residual scales, for the file's g
    ``G`` (M, 5, 2) and inputs ``u`` (M, 2) (elevator rad, throttle %) or per row (M, 5, 2) (a dataset's
    :func:`.dataset.row_inputs`); c Z is the residual's x'."""
    u = np.asarray(u, dtype=float)
    U = u.reshape(-1, 1, 2) if u.ndim < 3 else u
    U = np.broadcast_to(U, (len(G), N, 2))
    Z = np.zeros((len(G), N, len(G_TERMS)))
    for t, name in enumerate(G_TERMS):
        for i, j in G_TERM_ENTRIES[name]:
            Z[:, i, t] = G[:, i, j] * U[:, i, j]
    return Z


def scaled_airframe(af: Airframe, c) -> Airframe:
    """``af`` with thrust per % x (1 + c_thrust), the CLde fit x (1 + c_lift), the CMde fit x (1 + c_moment):
    its g(x) is the file's g with the residual c (G_TERMS order); the drift terms are not touched."""
    c = [float(v) for v in c]
    if not any(c):
        return af

    def scale(fit, k):
        return replace(fit, const=fit.const * k, h_km=fit.h_km * k, mach=fit.mach * k, xi=fit.xi * k)

    aero = dict(af.aero)
    aero["CLde"] = scale(aero["CLde"], 1.0 + c[1])
    aero["CMde"] = scale(aero["CMde"], 1.0 + c[2])
    return replace(
        af,
        name=f"{af.name} [learned g: thrust x {1 + c[0]:.4f}, elevator lift x {1 + c[1]:.4f}, "
        f"elevator moment x {1 + c[2]:.4f}]",
        thrust_per_pct_N=af.thrust_per_pct_N * (1.0 + c[0]),
        aero=aero,
    )


def _mlp(layers, z: np.ndarray) -> np.ndarray:
    last = len(layers) - 1
    for i, (w, b) in enumerate(layers):
        z = z @ w.T + b
        if i < last:
            z = np.tanh(z)
    return z


class LearnedModel:
    def __init__(self, meta: dict, arrays: dict[str, np.ndarray], digest: str = ""):
        self.meta, self.digest = meta, digest
        self.arrays = arrays  # every array of the bundle, including ones only tools read
        lay = layout_of(meta)
        try:
            self.phi_layers = self._layers(arrays, "phi")
            self.rho_layers = self._layers(arrays, "rho") if "rho.0.weight" in arrays else []
            self.x_mean = arrays["norm.x_mean"]
            self.x_std = arrays["norm.x_std"]
            self.y_scale = arrays["norm.y_scale"]
            self.a = arrays["a"]
            self.xi = arrays["xi"]
        except KeyError as exc:
            raise BundleError(f"bundle lacks array {exc.args[0]!r}") from None
        for name, v in (
            ("xi", self.xi),
            ("a", self.a),
            ("norm.x_mean", self.x_mean),
            ("norm.x_std", self.x_std),
            ("norm.y_scale", self.y_scale),
        ):
            if v.ndim != (2 if name == "a" else 1) or v.dtype.kind != "f":
                raise BundleError(
                    f"array {name!r} must be a {'matrix' if name == 'a' else 'vector'} of floats, "
                    f"has shape {v.shape} ({v.dtype})"
                )
        self.learned_rows = tuple(lay["learned_rows"])
        self.kinematic_rows = tuple(r for r in range(N) if r not in self.learned_rows)
        self.span_map = lay["span_map"]
        self.legacy_layout = lay["legacy"]
        n_r = len(self.learned_rows)
        sizes = [self.phi_layers[0][0].shape[1]] + [w.shape[0] for w, _ in self.phi_layers]
        self.p = sizes[-1]
        if sizes[0] != N:
            raise BundleError(f"phi must map the 5 states to features, bundle has {sizes}")
        if lay["features"] is None and self.p != N:
            raise BundleError(
                f"a bundle without a row layout must be the paper's 5 -> ... -> 5 network, has "
                f"{sizes}; {_REGENERATE_HINT}"
            )
        if lay["features"] is not None and self.p != lay["features"]:
            raise BundleError(f"bundle layout says {lay['features']} features, phi has {self.p}")
        self.n_a = n_r * self.p
        n = len(self.xi)
        for name, v, shape in (
            ("norm.x_mean", self.x_mean, (N,)),
            ("norm.x_std", self.x_std, (N,)),
            ("norm.y_scale", self.y_scale, (n_r,)),
            ("a", self.a, (n, self.n_a)),
            ("xi", self.xi, (n,)),
        ):
            if v.shape != shape:
                raise BundleError(
                    f"array {name!r} has shape {v.shape}, expected {shape} "
                    f"(learned rows {list(self.learned_rows)}, p = {self.p})"
                )
        if n < 2 or np.any(np.diff(np.sort(self.xi)) <= 0) or np.any((self.xi < 0) | (self.xi > 1)):
            raise BundleError(f"bundle spans must be at least two distinct values in [0, 1], got {self.xi.tolist()}")
        if np.any(self.x_std <= 0) or np.any(self.y_scale <= 0):
            raise BundleError("normalization scales must be positive")
        if self.rho_layers and (self.rho_layers[0][0].shape[1] != n_r + N or self.rho_layers[-1][0].shape[0] != n):
            raise BundleError(f"classifier must map {n_r + N} -> ... -> number of spans")
        c = arrays.get("g.residual")
        if (c is None) != (lay["g_terms"] is None):
            raise BundleError(
                "bundle layout and arrays disagree on the g residual (layout g_terms and array "
                "'g.residual' go together)"
            )
        if c is None:
            c = np.zeros(len(G_TERMS))
        elif c.shape != (len(G_TERMS),) or c.dtype.kind != "f":
            raise BundleError(
                f"array 'g.residual' must be {len(G_TERMS)} floats ({', '.join(G_TERMS)}), has shape "
                f"{c.shape} ({c.dtype})"
            )
        elif np.any(np.abs(c) >= G_RESIDUAL_LIMIT):
            raise BundleError(
                f"g residual {c.tolist()}: each factor must stay within +-{G_RESIDUAL_LIMIT:g} of 1 "
                "(a larger change is another aircraft, not this one mislabelled)"
            )
        #: control-effectiveness residual c (G_TERMS order): g = the file's g with these relative changes
        self.g_residual = np.asarray(c, dtype=float)
        #: whether the bundle's layout learns the residual (adaptation fits it only then)
        self.learns_g = lay["g_terms"] is not None
        from .coverage import Coverage  # (import here: coverage imports nothing of this module at load)

        self.coverage = Coverage.from_bundle(meta, arrays)
        order = np.argsort(self.xi)
        self._xs, self._as = self.xi[order].astype(float), self.a[order].astype(float)
        # the least-squares line a0 + xi a1 through the a_k (used by span map "affine")
        X = np.column_stack([np.ones(n), self._xs])
        coef = np.linalg.lstsq(X, self._as, rcond=None)[0]
        self.a0, self.a1 = coef[0], coef[1]
        #: how far the a_k lie off that line, relative to the spread they have along it
        self.line_residual = float(
            np.linalg.norm(self._as - X @ coef) / max(float(np.linalg.norm(self._as - self._as.mean(0))), 1e-300)
        )
        self._rows = np.array(self.learned_rows)

    @staticmethod
    def _layers(arrays, prefix):
        layers: list = []
        i = 0
        while f"{prefix}.{i}.weight" in arrays:
            w, b = arrays[f"{prefix}.{i}.weight"], arrays.get(f"{prefix}.{i}.bias")
            if (
                b is None
                or w.ndim != 2
                or b.shape != (w.shape[0],)
                or (layers and layers[-1][0].shape[0] != w.shape[1])
            ):
                raise BundleError(
                    f"{prefix} layer {i}: shapes {w.shape}, {None if b is None else b.shape} do not chain"
                )
            layers.append((w, b))
            i += 1
        if not layers:
            raise BundleError(f"bundle has no {prefix} layers")
        return layers

    @classmethod
    def from_file(cls, path, key: bytes | None = None) -> LearnedModel:
        return cls(*load_bundle(path, key))

    @classmethod
    def from_bytes(cls, blob: bytes, key: bytes | None = None) -> LearnedModel:
        return cls(*unpack_bundle(blob, key))

    # ----------------------------------------------------------------- features and a

    def features(self, x) -> np.ndarray:
        """phi(x~) for one state (5,) -> (p,) or a batch (M, 5) -> (M, p)."""
        return _mlp(self.phi_layers, (np.asarray(x, dtype=float) - self.x_mean) / self.x_std)

    def Phi(self, x) -> np.ndarray:
        """The 5 x n_a regressor for one state, physical units (kinematic rows are zero: no a there)."""
        p = self.features(x)
        out = np.zeros((N, self.n_a))
        for j, i in enumerate(self.learned_rows):
            out[i, j * self.p : (j + 1) * self.p] = self.y_scale[j] * p
        return out

    def W_of(self, a) -> np.ndarray:
        """a as weights: one a (n_a,) gives W (p, n_r) with columns w_i (learned row i = phi^T w_i);
        a batch (M, n_a) gives (M, n_r, p) with rows w_i."""
        a = np.asarray(a, dtype=float)
        if a.ndim == 1:
            return a.reshape(len(self.learned_rows), self.p).T
        return a.reshape(len(a), len(self.learned_rows), self.p)

    def a_at(self, xi) -> np.ndarray:
        """a for span(s) ``xi`` by the bundle's span map. One span gives (n_a,); an array (M, n_a)."""
        q = np.asarray(xi, dtype=float)
        flat = np.atleast_1d(q).reshape(-1)
        if self.span_map == "affine":
            out = self.a0[None, :] + flat[:, None] * self.a1[None, :]
        else:
            out = np.stack([np.interp(flat, self._xs, self._as[:, j]) for j in range(self.n_a)], axis=-1)
        return out[0] if q.ndim == 0 else out

    def a_slope(self, xi) -> np.ndarray:
        """d a / d xi at span(s) ``xi`` (the right-hand slope at a training span; 0 beyond the ends
        for span map "interpolate")."""
        q = np.asarray(xi, dtype=float)
        flat = np.atleast_1d(q).reshape(-1)
        if self.span_map == "affine":
            out = np.repeat(self.a1[None, :], len(flat), axis=0)
        else:
            slopes = np.diff(self._as, axis=0) / np.diff(self._xs)[:, None]
            seg = np.clip(np.searchsorted(self._xs, flat, side="right") - 1, 0, len(slopes) - 1)
            out = slopes[seg] * ((flat >= self._xs[0]) & (flat <= self._xs[-1]))[:, None]
        return out[0] if q.ndim == 0 else out

    # ----------------------------------------------------------------- drift

    def _learned(self, x2: np.ndarray, a) -> np.ndarray:
        """Learned rows (M, n_r) for states (M, 5) and one a (n_a,) or one a per state (M, n_a)."""
        p = self.features(x2)
        a = np.asarray(a, dtype=float)
        if a.ndim == 1:
            return (p @ self.W_of(a)) * self.y_scale
        return np.einsum("mk,mik->mi", p, self.W_of(a)) * self.y_scale

    def _full(self, x2: np.ndarray, learned: np.ndarray, kinematic: bool = True) -> np.ndarray:
        out = np.zeros((len(x2), N))
        out[:, self._rows] = learned
        if kinematic and self.kinematic_rows:
            kin = kinematic_drift(x2)
            for i in self.kinematic_rows:
                out[:, i] = kin[:, KINEMATIC_ROWS.index(i)]
        return out

    @staticmethod
    def _states(x) -> tuple[np.ndarray, bool]:
        x = np.asarray(x, dtype=float)
        if x.shape == (N,):
            return x[None, :], True
        if x.ndim != 2 or x.shape[1] != N:
            raise ValueError(f"states must be (5,) or (M, 5), got shape {x.shape}")
        return x, False

    def f(self, x, a) -> np.ndarray:
        """The full 5-row drift for states x (5,) or (M, 5) and one a (n_a,) or one per state (M, n_a)."""
        x2, one = self._states(x)
        out = self._full(x2, self._learned(x2, a))
        return out[0] if one else out

    def drift(self, x, xi) -> np.ndarray:
        """f(x, xi): learned rows from the network at a(xi), kinematic rows from geometry.

        x (5,) with a scalar xi -> (5,); x (M, 5) with xi scalar or (M,) -> (M, 5).
        """
        x2, one = self._states(x)
        out = self._full(x2, self._learned(x2, self._a_per_state(x2, xi)))
        return out[0] if one else out

    def drift_span_derivative(self, x, xi) -> np.ndarray:
        """d f(x, xi) / d xi, same shapes as :meth:`drift` (kinematic rows 0)."""
        x2, one = self._states(x)
        out = self._full(x2, self._learned(x2, self._slope_per_state(x2, xi)), kinematic=False)
        return out[0] if one else out

    def drift_jacobian(self, x, xi) -> np.ndarray:
        """d f(x, xi) / d x (5, 5) at one state, analytic (for trim solvers and linearization)."""
        x = np.asarray(x, dtype=float).reshape(N)
        a = self.a_at(float(xi))
        z = (x - self.x_mean) / self.x_std
        acts = []
        for w, b in self.phi_layers[:-1]:
            z = np.tanh(z @ w.T + b)
            acts.append(z)
        grad = (self.W_of(a) * self.y_scale).T @ self.phi_layers[-1][0]  # (n_r, last hidden)
        for (w, _), h in zip(self.phi_layers[-2::-1], acts[::-1]):
            grad = (grad * (1.0 - h * h)) @ w
        J = np.zeros((N, N))
        J[self._rows] = grad / self.x_std
        if 2 in self.kinematic_rows:
            J[2, 3] = 1.0
        if 4 in self.kinematic_rows:
            V, gam = x[I_V], x[I_THETA] - x[I_ALPHA]
            J[4] = (math.sin(gam), -V * math.cos(gam), V * math.cos(gam), 0.0, 0.0)
        return J

    def control_airframe(self, af: Airframe) -> Airframe:
        """The airframe whose g(x) is this model's learned g (``af`` itself when the residual is zero)."""
        return scaled_airframe(af, self.g_residual)

    def g_effect(self, x, u, af: Airframe) -> np.ndarray:
        """(g_learned(x) - g_file(x)) u for states (M, 5) and inputs (M, 2) or per row (M, 5, 2): (M, 5)."""
        x2 = np.asarray(x, dtype=float).reshape(-1, N)
        if not len(x2) or not np.any(self.g_residual):
            return np.zeros((len(x2), N))
        return g_regressors(input_matrix(af, x2), u) @ self.g_residual

    def y_as_flown(self, x, xi, u=None, af: Airframe | None = None) -> np.ndarray:
        """What the model predicts for y = x' - g_file(x) u, with a at each sample's span: the drift plus
        the g residual's part (left out without ``u`` and ``af``, e.g. a validation set recorded without u)."""
        f = self.f_as_flown(x, xi)
        if u is None or af is None:
            return f
        return f + self.g_effect(x, u, af)

    def f_as_flown(self, x, xi) -> np.ndarray:
        """The drift with a at each sample's span, (M, 5) for any M >= 0 (one state (5,) -> (1, 5))."""
        x2 = np.asarray(x, dtype=float).reshape(-1, N)
        if not len(x2):
            return np.zeros((0, N))
        return self.drift(x2, np.broadcast_to(np.asarray(xi, dtype=float).reshape(-1), (len(x2),)))

    def _a_per_state(self, x2, xi):
        return self._per_state(x2, xi, self.a_at)

    def _slope_per_state(self, x2, xi):
        return self._per_state(x2, xi, self.a_slope)

    @staticmethod
    def _per_state(x2, xi, of_span):
        """of_span(xi) for one span (all states) or one span per state."""
        q = np.asarray(xi, dtype=float)
        if q.ndim == 0:
            return of_span(float(q))
        q = q.reshape(-1)
        if len(q) != len(x2):
            raise ValueError(f"{len(x2)} states but {len(q)} spans")
        return of_span(q)

    # ----------------------------------------------------------------- span

    def span_estimate(self, x, f) -> float:
        """The span whose drift best explains ``f`` at states ``x`` (one (5,) or a batch (M, 5)):

        xi_hat = argmin_xi sum_m || (f_m - drift(x_m, xi))_learned / s ||^2

        over the learned rows, each scaled by its output scale s. With the affine span map it
        is one closed-form least squares, linear in f (so continuous in the a that produced a
        predicted f, and exact for f = drift(x, xi) at any span). With "interpolate" each
        segment between training spans is solved and the best kept. Not clipped: a value
        outside [0, 1] says the data look like no span the model knows.
        """
        x2, _ = self._states(x)
        f2 = np.asarray(f, dtype=float).reshape(len(x2), N)[:, self._rows] / self.y_scale
        p = self.features(x2)
        if self.span_map == "affine":
            segments = [(self.a0, self.a1, -math.inf, math.inf)]
        else:
            segments = [
                (
                    self._as[k] - self._xs[k] * (self._as[k + 1] - self._as[k]) / (self._xs[k + 1] - self._xs[k]),
                    (self._as[k + 1] - self._as[k]) / (self._xs[k + 1] - self._xs[k]),
                    self._xs[k],
                    self._xs[k + 1],
                )
                for k in range(len(self._xs) - 1)
            ]
        best, best_cost = math.nan, math.inf
        for a_lo, slope, lo, hi in segments:
            r = f2 - p @ self.W_of(a_lo)
            d = p @ self.W_of(slope)
            dd = float(np.sum(d * d))
            xi = float(np.sum(r * d)) / dd if dd > 0 else 0.5 * (max(lo, 0.0) + min(hi, 1.0))
            xi = min(max(xi, lo), hi)
            cost = float(np.sum((r - xi * d) ** 2))
            if cost < best_cost:
                best, best_cost = xi, cost
        return best

    def xi_estimate(self, f, x) -> float:
        """The paper's classifier, sum_k xi_k rho_k([f; x]) (f the physical 5-row drift)."""
        if not self.rho_layers:
            raise BundleError("this bundle has no classifier")
        f = np.asarray(f, dtype=float).reshape(N)
        z = np.concatenate([f[self._rows] / self.y_scale, (np.asarray(x, dtype=float) - self.x_mean) / self.x_std])
        z = _mlp(self.rho_layers, z)
        p = np.exp(z - z.max())
        p /= p.sum()
        return float(p @ self.xi)
