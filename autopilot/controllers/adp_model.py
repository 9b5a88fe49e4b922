"""What the ADP controller asks of a dynamics model, and the two models it can use.

The aircraft's model is control-affine in [delta_e, delta_t] and, because the
Table III fits are affine in the span, also in xi:

    x_n' = f(x_n, xi) + g(x_n) u = f0(x_n) + xi f1(x_n) + g(x_n) u,

so the span is an exact third input with input column f1 = d f / d xi. A model
for the ADP controller is three batched functions of the state (an
:class:`AdpModel`): the drift f(x_n, xi), its span column d f / d xi, and g(x_n).

- :class:`AirframeAdpModel`: the autopilot's airframe file, the equations of
  motion of :mod:`morph_core.longitudinal` evaluated on numpy arrays (a batch of
  states in one call). f1 = f(x, 1) - f(x, 0), exact since f is affine in xi.
- :class:`LearnedAdpModel`: the learned DAIML model (the paper's setting), the
  span entering through the learned xi-dependence of a(xi). With a model that
  offers ``drift(x, xi)`` and ``drift_span_derivative(x, xi)`` (5 rows, physical
  units) those are used; otherwise Phi(x) a(xi) from its ``features`` and
  ``a_at`` (what ``f_as_flown`` computes, a interpolated at the span), with the
  span column Phi(x) da/dxi, da/dxi the central difference of a(xi) (exact on
  the piecewise-linear a(xi) within a segment, the mean of the two slopes at a
  node), and the kinematic rows theta' = q, h' = V sin(theta - alpha) from
  geometry, as the coordinated controller takes them. g(x_n) is the airframe's,
  the "known g" of the paper, with the model's control-effectiveness residual if it has one.

:class:`ErrorDynamics` turns a model and a trim (x_e, u_e, xi_e) into the
tracking-error dynamics the ADP method works with, e = x_n - x_e,
mu = u_m - [u_e, xi_e]:

    e' = F(e) + G(e) mu,   F(e) = f(x_e + e, xi_e) + g(x_e + e) u_e - F_0,
    G(e) = [g(x_e + e), f1(x_e + e)]   (5 x 3).

F_0 is the model's own derivative at the trim: zero to rounding for the
airframe model at its own trim; for the learned model at the airframe trim its
mismatch there (a constant the trim inputs are taken to absorb), so that e = 0
is an equilibrium and the value is zero there.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from morph_core import kernels
from morph_core.airframe import Airframe
from morph_core.errors import ModelUnusableError
from morph_core.longitudinal import N_INPUT, N_STATE, control_matrix, derivatives
from morph_core.trim import TrimPoint

from ..learning.model import LearnedModel

N_MORPH_INPUT = N_INPUT + 1  # u_m = [delta_e, delta_t, xi]
_COMPLEX_STEP = 1e-30
_SPAN_STEP = 1e-3  # central difference in xi for the learned model's span column
_KINEMATIC_ROWS = [2, 4]  # theta' = q and h' = V sin(theta - alpha): geometry
MODEL_KINDS = ("airframe", "learned")


class AdpModelError(ModelUnusableError):
    """A model the ADP controller cannot use (shape, missing functions, non-finite output)."""


@runtime_checkable
class AdpModel(Protocol):
    """x_n' = f(x_n, xi) + g(x_n) u for a batch of states X (M, 5), SI units."""

    name: str

    def drift(self, X: np.ndarray, xi: float) -> np.ndarray:
        """f(x_n, xi) with zero inputs: (M, 5) in m/s^2, rad/s, rad/s, rad/s^2, m/s."""

    def span_column(self, X: np.ndarray, xi: float) -> np.ndarray:
        """d f / d xi at span xi: (M, 5), the same units per unit of span ratio."""

    def drift_and_span_column(self, X: np.ndarray, xi: float) -> tuple[np.ndarray, np.ndarray]:
        """Both of the above in one call (a model may share the work)."""

    def control_matrix(self, X: np.ndarray) -> np.ndarray:
        """g(x_n): (M, 5, 2); elevator column per rad, throttle column per %."""

    def jacobian(self, x_n: np.ndarray, xi: float, u: np.ndarray) -> np.ndarray:
        """d (f(x_n, xi) + g(x_n) u) / d x_n at one state: (5, 5)."""


def _constants(af: Airframe) -> np.ndarray | None:
    """The airframe as the physics kernels' constants when the compiled path is on, else None."""
    if not kernels.enabled():
        return None
    from morph_core.kernels.physics import airframe_constants

    return airframe_constants(af)


def _complex_step_jacobian(fn, x_n: np.ndarray) -> np.ndarray:
    """d fn / d x at one state from one batched call of fn on x + i h e_j, exact to rounding."""
    X = x_n[None, :] + 1j * _COMPLEX_STEP * np.eye(len(x_n))
    return np.imag(fn(X)).T / _COMPLEX_STEP


def _airframe_g(af: Airframe, X: np.ndarray, constants: np.ndarray | None = None) -> np.ndarray:
    """g(x) (M, 5, 2); with the airframe's kernel constants (compiled) for real states."""
    if constants is not None and X.dtype == np.float64:
        from morph_core.kernels.adp import control_matrix as g_kernel

        return g_kernel(constants, np.ascontiguousarray(X))
    rows = control_matrix(af, tuple(X.T), lib=np)
    out = np.zeros((len(X), N_STATE, N_INPUT), dtype=X.dtype)
    for i, row in enumerate(rows):
        for j, v in enumerate(row):
            out[:, i, j] = v
    return out


class AirframeAdpModel:
    """The autopilot's airframe file (equations of motion, Table III fits)."""

    name = "airframe"

    def __init__(self, airframe: Airframe):
        self.airframe = airframe
        self._c = _constants(airframe)

    def drift(self, X: np.ndarray, xi: float) -> np.ndarray:
        return np.stack(derivatives(self.airframe, tuple(X.T), 0.0, 0.0, xi, lib=np), axis=-1)

    def span_column(self, X: np.ndarray, xi: float) -> np.ndarray:
        return self.drift_and_span_column(X, xi)[1]

    def drift_and_span_column(self, X: np.ndarray, xi: float) -> tuple[np.ndarray, np.ndarray]:
        # f is affine in xi (every fit is const + ... + xi * c_xi): f at xi = 0 and 1 give both,
        # exactly, in one evaluation of the stacked states.
        if self._c is not None and X.dtype == np.float64 and np.ndim(xi) == 0:  # the same numbers to rounding
            from morph_core.kernels.adp import airframe_drift

            return airframe_drift(self._c, np.ascontiguousarray(X), float(xi))
        n = len(X)
        both = np.stack(
            derivatives(self.airframe, tuple(np.vstack([X, X]).T), 0.0, 0.0, np.repeat([0.0, 1.0], n), lib=np), axis=-1
        )
        f0, f1 = both[:n], both[n:]
        return f0 + xi * (f1 - f0), f1 - f0

    def control_matrix(self, X: np.ndarray) -> np.ndarray:
        return _airframe_g(self.airframe, X, self._c)

    def jacobian(self, x_n: np.ndarray, xi: float, u: np.ndarray) -> np.ndarray:
        return _complex_step_jacobian(lambda X: self.drift(X, xi) + self.control_matrix(X) @ u, x_n)


def _geometry_rows(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    V, alpha, theta, q = X[:, 0], X[:, 1], X[:, 2], X[:, 3]
    return q, V * np.sin(theta - alpha)


class LearnedAdpModel:
    """The learned model f(x_n, xi) = Phi(x_n) a(xi) with the airframe's g(x_n)."""

    name = "learned"

    def __init__(self, model, airframe: Airframe):
        if model is None:
            raise AdpModelError("ADP with the learned model needs a model bundle")
        self.model = model
        # g(x_n): the model's learned g (the file's with its control-effectiveness residual, if it has one)
        scale = getattr(model, "control_airframe", None)
        self.airframe = scale(airframe) if callable(scale) else airframe
        self._c = _constants(self.airframe)
        self._native = callable(getattr(model, "drift", None)) and callable(
            getattr(model, "drift_span_derivative", None)
        )
        if not self._native and not all(callable(getattr(model, n, None)) for n in ("features", "a_at")):
            raise AdpModelError("the learned model offers neither drift() nor features() and a_at()")
        self._coef: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        # compiled (MORPH_COMPILED): the bundle's network once per batch for both drift and span column
        self._network = None
        if self._native and kernels.enabled() and isinstance(model, LearnedModel):
            from morph_core.kernels.mlp import Network

            self._network = Network(model.phi_layers, model.x_mean, model.x_std)
            self._network(np.asarray(model.x_mean, dtype=float).reshape(1, N_STATE))  # loaded now

    def drift(self, X: np.ndarray, xi: float) -> np.ndarray:
        if self._native:
            return np.asarray(self.model.drift(X, xi)).reshape(len(X), N_STATE)
        return self.drift_and_span_column(X, xi)[0]

    def span_column(self, X: np.ndarray, xi: float) -> np.ndarray:
        if self._native:
            return np.asarray(self.model.drift_span_derivative(X, xi)).reshape(len(X), N_STATE)
        return self.drift_and_span_column(X, xi)[1]

    def drift_and_span_column(self, X: np.ndarray, xi: float) -> tuple[np.ndarray, np.ndarray]:
        if self._network is not None and np.ndim(xi) == 0:
            # LearnedModel.drift and .drift_span_derivative at one span, sharing one network pass
            # (their _learned: (features @ W_of(a)) * y_scale), the features from the compiled kernel
            m = self.model
            x2 = np.asarray(X, dtype=float).reshape(-1, N_STATE)
            p = self._network(x2)
            f = m._full(x2, (p @ m.W_of(m.a_at(float(xi)))) * m.y_scale)
            d = m._full(x2, (p @ m.W_of(m.a_slope(float(xi)))) * m.y_scale, kinematic=False)
            return f, d
        if self._native:
            return self.drift(X, xi), self.span_column(X, xi)
        # f_as_flown with a(xi) and its slope in xi interpolated once per span: one network pass
        W, dW = self._coefficients(xi)
        p = self.model.features(X)
        f = (p @ W.T) * self.model.y_scale
        d = (p @ dW.T) * self.model.y_scale
        f[:, 2], f[:, 4] = _geometry_rows(X)
        d[:, _KINEMATIC_ROWS] = 0.0
        return f, d

    def _coefficients(self, xi: float) -> tuple[np.ndarray, np.ndarray]:
        """a(xi) as 5 x 5 (row i: output i) and its central difference in xi (the same shape)."""
        if xi not in self._coef:
            m = self.model
            lo, hi = max(0.0, xi - _SPAN_STEP), min(1.0, xi + _SPAN_STEP)
            W = np.asarray(m.a_at(xi)).reshape(N_STATE, N_STATE)
            dW = (np.asarray(m.a_at(hi)) - np.asarray(m.a_at(lo))).reshape(N_STATE, N_STATE) / (hi - lo)
            self._coef = {xi: (W, dW)}  # one span at a time: the trim's
        return self._coef[xi]

    def control_matrix(self, X: np.ndarray) -> np.ndarray:
        return _airframe_g(self.airframe, X, self._c)

    def jacobian(self, x_n: np.ndarray, xi: float, u: np.ndarray) -> np.ndarray:
        J = _complex_step_jacobian(lambda X: self.control_matrix(X) @ u, x_n)  # the known g part
        native = getattr(self.model, "drift_jacobian", None)
        if callable(native):
            return J + np.asarray(native(x_n, xi)).reshape(N_STATE, N_STATE)
        if self._native:
            h = 1e-6 * np.maximum(1.0, np.abs(x_n))
            X = np.vstack([x_n + np.diag(h), x_n - np.diag(h)])
            f = self.drift(X, xi)
            return J + ((f[:N_STATE] - f[N_STATE:]) / (2.0 * h[:, None])).T
        return J + self._network_jacobian(x_n, xi)

    def _network_jacobian(self, x_n: np.ndarray, xi: float) -> np.ndarray:
        """d f / d x of Phi(x) a(xi) with the geometry rows, analytic (tanh layers)."""
        m = self.model
        z = (x_n - m.x_mean) / m.x_std
        hidden = []
        for w, b in m.phi_layers[:-1]:
            z = np.tanh(z @ w.T + b)
            hidden.append(z)
        W = np.asarray(m.a_at(xi)).reshape(N_STATE, N_STATE)  # row i: output i's weights
        grad = (W * m.y_scale[:, None]) @ m.phi_layers[-1][0]  # d f / d (last hidden)
        for (w, _), h in zip(m.phi_layers[-2::-1], hidden[::-1]):
            grad = (grad * (1.0 - h * h)) @ w
        J = grad / m.x_std
        V, alpha, theta = x_n[0], x_n[1], x_n[2]
        c, s = np.cos(theta - alpha), np.sin(theta - alpha)
        J[2] = (0.0, 0.0, 0.0, 1.0, 0.0)
        J[4] = (s, -V * c, V * c, 0.0, 0.0)
        return J


def make_model(kind: str, airframe: Airframe, learned=None) -> AdpModel:
    if kind == "airframe":
        return AirframeAdpModel(airframe)
    if kind == "learned":
        return LearnedAdpModel(learned, airframe)
    raise AdpModelError(f"unknown ADP model {kind!r}; choose one of {', '.join(MODEL_KINDS)}")


class ErrorDynamics:
    """e' = F(e) + G(e) mu about one trim of one model (module docstring)."""

    def __init__(self, model: AdpModel, x_e, u_e, xi_e: float):
        self.model = model
        self.x_e = np.asarray(x_e, dtype=float).reshape(N_STATE)
        self.u_e = np.asarray(u_e, dtype=float).reshape(N_INPUT)
        self.xi_e = float(xi_e)
        self.F0 = np.zeros(N_STATE)
        F0, G0 = self.evaluate(np.zeros((1, N_STATE)))
        if not (np.all(np.isfinite(F0)) and np.all(np.isfinite(G0))):
            raise AdpModelError(f"the {model.name} model is not finite at the trim")
        self.F0 = F0[0]
        self.G0 = G0[0]  # (5, 3): B_m of the linearization
        self.A = model.jacobian(self.x_e, self.xi_e, self.u_e)  # (5, 5): dF/de at e = 0
        if not np.all(np.isfinite(self.A)):
            raise AdpModelError(f"the {model.name} model's Jacobian is not finite at the trim")

    @classmethod
    def at_trim(cls, model: AdpModel, trim: TrimPoint) -> ErrorDynamics:
        return cls(model, trim.state, trim.inputs, trim.xi)

    def evaluate(self, E: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(F, G) for errors E (M, 5): F (M, 5), G (M, 5, 3)."""
        X = self.x_e + E
        g = self.model.control_matrix(X)
        f, f1 = self.model.drift_and_span_column(X, self.xi_e)
        F = f + g @ self.u_e - self.F0
        G = np.concatenate([g, f1[:, :, None]], axis=2)
        return F, G
