"""The prediction model of the MPC: the learned dynamics, batched along a horizon, linearized and discretized.

The model every learned-model controller flies (:mod:`autopilot.learning.model`, :mod:`autopilot.learned_trim`):

    x' = f(x, xi) + g(x) [delta_e, delta_t],

f the learned drift at a(xi) (learned rows from the network, theta' = q and h' = V sin(theta - alpha) from
geometry when the bundle does not learn them), g the input matrix of the airframe the controller is given:
the file's with the model's learned control-effectiveness factors (``model.control_airframe``). The span
ratio xi is the third input: u = [delta_e rad, delta_t %, xi]. Along a horizon of M points (x_k, u_k) one
call gives

- F_k = f(x_k, xi_k) + g(x_k) u_k (the drift at the point),
- A_k = dF/dx (5, 5): the network's Jacobian by reverse mode over all M points in one numpy pass, geometry's
  analytically, d(g u)/dx by complex step on the vectorized g (V, alpha and h enter g; theta and q do not),
- B_k = dF/du (5, 3): [g(x_k), df/dxi],

and :func:`zoh` turns them into the exact zero-order-hold step of the affine model about the point,

    x_(k+1) = x_k + Gamma_k F_k + Phi_k (x - x_k) + Gamma_k B_k (u - u_k),
    Phi = e^(A dt),   Gamma = int_0^dt e^(A s) ds,

from a truncated series with scaling and squaring (:func:`zoh`; the test checks it against scipy's expm of
the augmented matrix). Everything is batched: the
cost of a horizon is a few dozen numpy calls whatever its length (numpy's per-call overhead, not the
arithmetic, is what a 5-state model costs).
"""

from __future__ import annotations

import math

import numpy as np

from morph_core import kernels
from morph_core.airframe import Airframe
from morph_core.longitudinal import N_STATE, control_matrix

N_U = 3  # [elevator rad, throttle %, span ratio]
ZOH_TERMS = 10  # series terms of Gamma (module docstring)
_G_STATES = (0, 1, 4)  # the states g(x) depends on: V, alpha, h
_COMPLEX_STEP = 1e-30


class _VectorMath:
    """``math``'s functions control_matrix calls, on numpy arrays (real or complex)."""

    sqrt, cos, sin = staticmethod(np.sqrt), staticmethod(np.cos), staticmethod(np.sin)


def input_matrix(af: Airframe, X: np.ndarray) -> np.ndarray:
    """g(x_k) for states X (M, 5): (M, 5, 2), elevator column per rad, throttle column per %."""
    rows = control_matrix(af, tuple(X.T), lib=_VectorMath)
    G = np.zeros((len(X), N_STATE, 2), dtype=X.dtype)
    for i, row in enumerate(rows):
        for j, v in enumerate(row):
            G[:, i, j] = v
    return G


class LearnedDynamics:
    """The learned model with the known g, evaluated and linearized at M points at once (module docstring).

    :meth:`along` (the MPC's preparation phase) runs on the compiled kernel of :mod:`.mpc_kernel` when the
    kernels are on (MORPH_COMPILED, read here when it is built), on numpy otherwise."""

    def __init__(self, model, airframe: Airframe):
        self.model, self.airframe = model, airframe
        self._layers = model.phi_layers
        self._rows = np.array(model.learned_rows)
        self._kinematic = tuple(model.kinematic_rows)
        self._kernel: tuple | None = None  # the compiled kernel's constant arguments (None: the numpy path)
        if kernels.enabled():
            self._kernel = self._kernel_args()
            from .mpc_kernel import horizon

            self._loading: kernels.Preload | None = kernels.Preload(
                (
                    horizon,
                    self._kernel_call(
                        np.array([model.x_mean]), np.array([[0.0, 50.0, 0.2]]), model.x_mean, np.zeros(3), 0.1
                    )[0],
                )
            )

    def _kernel_args(self) -> tuple:
        from .mpc_kernel import g_constants

        m = self.model
        f64 = lambda a: np.ascontiguousarray(a, dtype=np.float64)  # noqa: E731
        WT = tuple(f64(w.T) for w, _ in self._layers)
        Wf = tuple(f64(w) for w, _ in self._layers)
        bias = tuple(f64(b) for _, b in self._layers)
        return (
            WT,
            Wf,
            bias,
            f64(m.x_mean),
            f64(m.x_std),
            f64(m.y_scale),
            self._rows.astype(np.int64),
            2 in self._kinematic,
            4 in self._kinematic,
            m.span_map == "affine",
            f64(m._xs),
            f64(m._as),
            f64(m.a0),
            f64(m.a1),
            g_constants(self.airframe),
        )

    def _kernel_call(self, X, U, x_e, u_e, dt_s):
        assert self._kernel is not None  # only the compiled path calls the kernel
        M = len(X)
        Phi, GB, d = np.empty((M, N_STATE, N_STATE)), np.empty((M, N_STATE, N_U)), np.empty((M, N_STATE))
        args = (
            *self._kernel,
            np.ascontiguousarray(X, dtype=np.float64),
            np.ascontiguousarray(U, dtype=np.float64),
            np.asarray(x_e, dtype=np.float64),
            np.asarray(u_e, dtype=np.float64),
            float(dt_s),
            ZOH_TERMS,
            Phi,
            GB,
            d,
        )
        return args, (Phi, GB, d)

    @property
    def compiled(self) -> bool:
        return self._kernel is not None

    def along(self, X, U, x_e, u_e, dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The held steps about the points X (M, 5), U (M, 3) (absolute): (Phi, GB, d) with
        x_(k+1) - x_e = Phi (x - x_e) + GB (u - u_e) + d near the k-th point (module docstring)."""
        if self._kernel is not None:
            from .mpc_kernel import horizon

            if self._loading is not None:
                self._loading.wait()
                self._loading = None
            args, out = self._kernel_call(X, U, x_e, u_e, dt_s)
            horizon(*args)
            return out
        X, U = np.asarray(X, dtype=float), np.asarray(U, dtype=float)
        F, A, B = self.evaluate(X, U)
        Phi, Gamma, GB = zoh(A, B, dt_s)
        Xd, Ud = X - x_e, U - u_e
        d = Xd + np.einsum("mij,mj->mi", Gamma, F) - np.einsum("mij,mj->mi", Phi, Xd) - np.einsum("mij,mj->mi", GB, Ud)
        return Phi, GB, d

    def evaluate(self, X, U) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(F (M, 5), A (M, 5, 5), B (M, 5, 3)) at states X (M, 5) and inputs U (M, 3) (module docstring)."""
        X = np.asarray(X, dtype=float)
        U = np.asarray(U, dtype=float)
        m = self.model
        M = len(X)
        xi = U[:, 2]
        # network forward, keeping the hidden activations for the reverse pass
        z = (X - m.x_mean) / m.x_std
        hidden = []
        for w, b in self._layers[:-1]:
            z = np.tanh(z @ w.T + b)
            hidden.append(z)
        w_last, b_last = self._layers[-1]
        phi = z @ w_last.T + b_last  # (M, p)
        W = m.W_of(m.a_at(xi)) * m.y_scale[None, :, None]  # (M, n_r, p): row i = s_i w_i(xi_k)
        W_xi = m.W_of(m.a_slope(xi)) * m.y_scale[None, :, None]
        F = np.zeros((M, N_STATE))
        A = np.zeros((M, N_STATE, N_STATE))
        B = np.zeros((M, N_STATE, N_U))
        F[:, self._rows] = np.einsum("mk,mik->mi", phi, W)
        B[:, self._rows, 2] = np.einsum("mk,mik->mi", phi, W_xi)
        n_r = len(self._rows)
        grad = (W.reshape(M * n_r, -1) @ w_last).reshape(M, n_r, -1)  # (M, n_r, last hidden)
        for (w, _), h in zip(self._layers[-2::-1], hidden[::-1]):  # one GEMM per layer for all points
            grad = ((grad * (1.0 - h * h)[:, None, :]).reshape(M * n_r, -1) @ w).reshape(M, n_r, -1)
        A[:, self._rows, :] = grad / m.x_std
        V, alpha, theta, q = X[:, 0], X[:, 1], X[:, 2], X[:, 3]
        if 2 in self._kinematic:
            F[:, 2] = q
            A[:, 2, 3] = 1.0
        if 4 in self._kinematic:
            gam = theta - alpha
            sg, cg = np.sin(gam), np.cos(gam)
            F[:, 4] = V * sg
            A[:, 4, 0], A[:, 4, 1], A[:, 4, 2] = sg, -V * cg, V * cg
        # g(x) and d (g(x) u) / dx in one pass: a complex step along V, alpha and h, all three in one batch
        # (the real part of each copy is g(x) itself, exactly)
        Xc = np.tile(X.astype(complex), (len(_G_STATES), 1))
        for c, j in enumerate(_G_STATES):
            Xc[c * M : (c + 1) * M, j] += 1j * _COMPLEX_STEP
        Gc = input_matrix(self.airframe, Xc)
        G = Gc[:M].real
        F += np.einsum("mij,mj->mi", G, U[:, :2])
        B[:, :, :2] = G
        dGu = np.einsum("cmij,mj->cmi", Gc.imag.reshape(len(_G_STATES), M, N_STATE, 2), U[:, :2]) / _COMPLEX_STEP
        A[:, :, list(_G_STATES)] += dGu.transpose(1, 2, 0)
        return F, A, B


def zoh(A: np.ndarray, B: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Phi (M, 5, 5), Gamma (M, 5, 5), Gamma B (M, 5, 3)) of the zero-order-hold step of length ``dt_s``
    (module docstring): the series Gamma = tau sum_k (A tau)^k / (k + 1)! in Horner form over tau = dt / 2^s,
    s the least with ||A tau||_1 <= 1/2 (the first omitted term then below 1e-13 of the kept ones), then s
    doublings Gamma(2 tau) = Gamma(tau) + Phi(tau) Gamma(tau), Phi(2 tau) = Phi(tau)^2."""
    n = A.shape[-1]
    norm = float(np.max(np.sum(np.abs(A), axis=-2))) * dt_s if A.size else 0.0
    squarings = max(0, int(math.ceil(math.log2(norm / 0.5)))) if norm > 0.5 else 0
    tau = dt_s / 2.0**squarings
    Atau = A * tau
    eye = np.broadcast_to(np.eye(n), A.shape)
    S = eye / math.factorial(ZOH_TERMS)
    for k in range(ZOH_TERMS - 1, 0, -1):
        S = eye / math.factorial(k) + Atau @ S
    Gamma = S * tau
    Phi = eye + A @ Gamma
    for _ in range(squarings):
        Gamma = Gamma + Phi @ Gamma
        Phi = Phi @ Phi
    return Phi, Gamma, Gamma @ B
