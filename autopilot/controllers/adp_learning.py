"""Actor-critic update laws with Bellman-error extrapolation ("simulation of experience").

The model-based reinforcement learning of Greene, Bell, Nivison and Dixon
(IEEE TAC 68(5), 2023), on the tracking error e with the dynamics
e' = F(e) + G(e) mu of :class:`~.adp_model.ErrorDynamics`:

- critic V(e) = W_c^T sigma(e); actor mu(e) = -1/2 R^-1 G(e)^T grad sigma(e)^T W_a;
- Bellman error at any error e_i, through the model:
  delta_i = W_c^T omega_i + r(e_i, mu_i), omega_i = grad sigma(e_i) (F(e_i) + G(e_i) mu_i),
  r = e^T Q e + mu^T R mu;
- every iteration evaluates delta at the current error and at N errors sampled
  around it (the extrapolation) and moves the weights by the paper's laws,

  critic:  W_c' = -eta_c Gamma sum_i c_i omega_i delta_i / rho_i,
           Gamma' = beta Gamma - eta_c Gamma (sum_i c_i omega_i omega_i^T / rho_i) Gamma,
  actor:   W_a' = -k_a1 (W_a - W_c) - k_a2 W_a + eta_c sum_i c_i G_sigma,i W_a omega_i^T W_c / (4 rho_i),
           G_sigma,i = grad sigma_i G_i R^-1 G_i^T grad sigma_i^T,

  with c_0 = 1 for the current error and c_i = 1 / N for the extrapolated ones
  (the paper's eta_c1 = eta_c, eta_c2 = N eta_c), rho_i = 1 + nu omega_i^T omega_i.

Discretization. One iteration is one step of the laws with the time step folded
into the gains. The critic is written for the scaled gain eta_c Gamma, whose
inverse H obeys H' = -beta H + sum_i c_i omega_i omega_i^T / rho_i exactly; one
iteration is H <- (1 - beta) H + sum_i ..., W_c <- W_c - H^-1 sum_i c_i omega_i delta_i / rho_i:
recursive least squares on the Bellman errors with forgetting factor 1 - beta,
which never loses positive definiteness whatever the step and does not depend on
eta_c. What is forgotten is replaced by beta / gamma_max I, so the scaled gain
stays below max(gamma_0, gamma_max) even when the regressors stop exciting, as
the paper bounds Gamma. eta_c is left in the actor's cross term only: that term
comes from the paper's stability proof, and it moves the fixed point of the
actor away from the critic by O(eta_c / k_a1) (on the aircraft's linearization,
eta_c = 1e-4 left the weights 8 % from the CARE solution, 1e-5 0.25 %).

Everything here is deterministic given the inputs; the sampling of the
extrapolation errors belongs to the caller.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from morph_core import kernels
from morph_core.errors import ConfigurationError

from .adp_basis import PolynomialBasis


class AdpLearningError(ConfigurationError):
    """Update-law settings or shapes that cannot work."""


@dataclass(frozen=True)
class AdpGains:
    """Per-iteration gains of the update laws (module docstring)."""

    kc: float = 1e-6  # eta_c: the critic gain (in the actor's cross term; module docstring)
    ka1: float = 0.003  # actor, pull towards the critic
    ka2: float = 0.0  # actor, leakage
    beta: float = 0.003  # forgetting of the critic's least squares
    nu: float = 1e-3  # normalization of the regressors
    gamma_max: float = 1e10  # bound on the scaled critic gain eta_c Gamma
    gamma0: float = 1e3  # its initial value (times I)

    def __post_init__(self) -> None:
        for name in ("kc", "ka1", "ka2", "nu"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise AdpLearningError(f"ADP gain {name} must be finite and >= 0, got {v}")
        if not 0.0 <= self.beta < 1.0:
            raise AdpLearningError(f"ADP forgetting beta must be in [0, 1), got {self.beta}")
        if not self.ka1 <= 1.0:
            raise AdpLearningError(f"ADP actor gain ka1 must be at most 1 per iteration, got {self.ka1}")
        if not (self.gamma_max > 0 and self.gamma0 > 0):
            raise AdpLearningError(f"ADP gain bounds must be positive, got {self.gamma_max}, {self.gamma0}")


@dataclass(frozen=True)
class BellmanBatch:
    """The Bellman errors at one batch of errors, and what the updates need of them."""

    delta: np.ndarray  # (M,) Bellman errors, units of the cost rate
    omega: np.ndarray  # (M, p) regressors
    grads: np.ndarray  # (M, p, n) grad sigma at each error
    grad_va: np.ndarray  # (M, n) grad of the actor's value, grad sigma^T W_a
    G: np.ndarray  # (M, n, m) input matrices
    mu: np.ndarray  # (M, m) actor outputs
    edot: np.ndarray  # (M, n) F + G mu: the model's closed-loop error rate


class ActorCritic:
    """Critic and actor weights, the critic's gain, and one iteration of the update laws."""

    def __init__(
        self, basis: PolynomialBasis, Q: np.ndarray, R: np.ndarray, gains: AdpGains, w_critic=None, w_actor=None
    ):
        n, p = basis.n, basis.p
        Q, R = np.asarray(Q, dtype=float), np.asarray(R, dtype=float)
        if Q.shape != (n, n) or R.ndim != 2 or R.shape[0] != R.shape[1]:
            raise AdpLearningError(f"Q must be {n}x{n} and R square, got {Q.shape} and {R.shape}")
        if not (np.allclose(Q, Q.T) and np.allclose(R, R.T)):
            raise AdpLearningError("Q and R must be symmetric")
        if np.linalg.eigvalsh(Q).min() < -1e-12 or np.linalg.eigvalsh(R).min() <= 0:
            raise AdpLearningError("Q must be positive semidefinite and R positive definite")
        self.basis, self.Q, self.R, self.gains = basis, Q, R, gains
        self.R_inv = np.linalg.inv(R)
        self.Wc = np.zeros(p) if w_critic is None else np.array(w_critic, dtype=float)
        self.Wa = np.zeros(p) if w_actor is None else np.array(w_actor, dtype=float)
        if self.Wc.shape != (p,) or self.Wa.shape != (p,):
            raise AdpLearningError(f"weights must have {p} entries")
        self.info = np.eye(p) / gains.gamma0  # H = (eta_c Gamma)^-1
        self.iterations = 0
        # compiled (MORPH_COMPILED): the Bellman errors and the laws in two kernel calls per iteration
        self._tables = basis_tables(basis) if kernels.enabled() else None
        self._gains = np.array([gains.kc, gains.ka2, gains.nu, gains.gamma_max])

    # --- the actor ------------------------------------------------------------------
    def actor(self, grad_va: np.ndarray, G: np.ndarray) -> np.ndarray:
        """mu = -1/2 R^-1 G^T grad V_a for one error ((n,), (n, m)) or a batch ((M, n), (M, n, m))."""
        if grad_va.ndim == 1:
            return -0.5 * self.R_inv @ (G.T @ grad_va)
        return -0.5 * (G.transpose(0, 2, 1) @ grad_va[:, :, None])[:, :, 0] @ self.R_inv.T

    # --- Bellman errors --------------------------------------------------------------
    def bellman(self, E: np.ndarray, F: np.ndarray, G: np.ndarray, discount: float = 0.0) -> BellmanBatch:
        """Bellman errors at errors E (M, n) with model values F (M, n), G (M, n, m); with a discount
        lambda > 0 those of the discounted problem, delta - lambda V."""
        if self._tables is not None:  # the same numbers to rounding
            from morph_core.kernels.adp import bellman

            out = bellman(E, F, G, self.Wc, self.Wa, self.Q, self.R, self.R_inv, float(discount), *self._tables)
            delta, omega, grads, grad_va, mu, edot = out
            return BellmanBatch(delta, omega, grads, grad_va, G, mu, edot)
        grads = self.basis.gradients(E)  # (M, p, n)
        grad_va = grads.transpose(0, 2, 1) @ self.Wa  # (M, n)
        mu = self.actor(grad_va, G)
        edot = F + (G @ mu[:, :, None])[:, :, 0]
        omega = (grads @ edot[:, :, None])[:, :, 0]  # (M, p)
        if discount:
            omega = omega - discount * self.basis.values(E)
        r = ((E @ self.Q) * E).sum(axis=1) + ((mu @ self.R) * mu).sum(axis=1)
        return BellmanBatch(omega @ self.Wc + r, omega, grads, grad_va, G, mu, edot)

    # --- one iteration of the update laws -----------------------------------------
    def update(
        self,
        batch: BellmanBatch,
        current: bool = True,
        active: int | None = None,
        beta: float | None = None,
        ka1: float | None = None,
    ) -> None:
        """One iteration on batch rows 1.. (the extrapolation points, weight 1 / N each) and,
        with ``current``, row 0 (the current error, weight 1). With ``active``
        only the first that many weights learn (the others keep their values); ``beta`` and
        ``ka1`` override the forgetting factor and the actor gain for this iteration."""
        g = self.gains
        beta = g.beta if beta is None else beta
        ka1 = g.ka1 if ka1 is None else ka1
        k = self.basis.p if active is None else active
        if self._tables is not None:  # the same numbers to rounding
            from morph_core.kernels.adp import update

            b = batch
            self.Wc, self.Wa, self.info = update(
                b.delta, b.omega, b.grads, b.grad_va, b.G, self.Wc, self.Wa, self.info, self.R_inv,
                bool(current), int(k), float(beta), float(ka1), self._gains,
            )  # fmt: skip
            self.iterations += 1
            return
        c = np.full(len(batch.delta), 1.0 / max(len(batch.delta) - 1, 1))
        c[0] = 1.0 if current else 0.0
        om, delta = batch.omega, batch.delta
        wgt = c / (1.0 + g.nu * (om * om).sum(axis=1))
        info = (1.0 - beta) * self.info + (om.T * wgt) @ om
        info[np.diag_indices_from(info)] += beta / g.gamma_max
        self.info = 0.5 * (info + info.T)
        step = np.zeros(self.basis.p)
        step[:k] = np.linalg.solve(self.info[:k, :k], om[:, :k].T @ (wgt * delta))
        # the actor's cross term eta_c sum_i c_i G_sigma,i W_a omega_i^T W_c / (4 rho_i)
        G = batch.G
        v = G @ (self.R_inv @ (G.transpose(0, 2, 1) @ batch.grad_va[:, :, None]))  # G R^-1 G^T grad V_a
        g_sigma_wa = (batch.grads @ v)[:, :, 0]  # G_sigma W_a (M, p)
        cross = g.kc * (wgt * (om @ self.Wc) / 4.0) @ g_sigma_wa
        Wc_old = self.Wc
        self.Wc = Wc_old - step
        dWa = -ka1 * (self.Wa - Wc_old) - g.ka2 * self.Wa + cross
        dWa[k:] = 0.0
        self.Wa = self.Wa + dWa
        self.iterations += 1

    def weights_finite(self) -> bool:
        return bool(np.all(np.isfinite(self.Wc)) and np.all(np.isfinite(self.Wa)) and np.all(np.isfinite(self.info)))


def basis_tables(basis: PolynomialBasis) -> tuple:
    """The basis as the arrays of :mod:`morph_core.kernels.adp` (scale, table size, levels,
    basis rows, gradient gather and coefficients)."""
    levels = np.concatenate([np.stack([ks, parent, var], axis=1) for ks, parent, var in basis._levels])
    return (
        np.ascontiguousarray(basis.scale, dtype=float),
        int(basis._n_table),
        np.ascontiguousarray(levels, dtype=np.int64),
        np.ascontiguousarray(basis._basis_rows, dtype=np.int64),
        np.ascontiguousarray(basis._grad_index, dtype=np.int64),
        np.ascontiguousarray(basis._grad_coef_scaled, dtype=float),
    )
