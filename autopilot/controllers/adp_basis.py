"""The ADP critic's basis: polynomial monomials of the scaled tracking error.

The critic is V(e) = W^T sigma(e) with sigma_j(e) = prod_i z_i^(E_ji), z = e / s,
e = x_n - x_e the tracking error [V, alpha, theta, q, h] (m/s, rad, rad, rad/s, m)
and s a scale per state (the same units), so that every monomial is O(1) over
the errors a flight sees and no weight is orders of magnitude from another.

Degrees (``degree``):

- 2: the 15 quadratic monomials z_i z_j (i <= j): V = e^T P e exactly, so on a
  linear model the ideal weights are the CARE solution (:func:`weights_from_matrix`);
- 3: those plus the 35 cubic monomials: a value that is not symmetric in e (a slow
  aircraft is worse off than a fast one by the same error);
- 4: those plus the 70 quartic monomials: the next even term, so V can grow
  faster than quadratically far from the trim (120 weights in all).

Monomials of degree 3 and more have zero gradient and zero Hessian at e = 0, so
the linearization of any actor about the trim depends on the quadratic weights
alone (:func:`matrix_from_weights`); the stability check uses that.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import numpy as np

from morph_core.errors import ConfigurationError

DEGREES = (2, 3, 4)


class BasisError(ConfigurationError):
    """A basis was asked for with an unsupported degree, scale or shape."""


def monomial_exponents(n: int, degree: int, lowest: int = 2) -> np.ndarray:
    """Exponent rows (p, n) of every monomial of total degree lowest..degree, lowest degree first."""
    rows = []
    for d in range(lowest, degree + 1):
        for combo in itertools.combinations_with_replacement(range(n), d):
            e = [0] * n
            for i in combo:
                e[i] += 1
            rows.append(e)
    return np.array(rows, dtype=np.int64)


class PolynomialForm:
    """sum_d T_d[z, ..., z] with z = e / s and T_d symmetric: its gradient costs a few tiny products."""

    def __init__(self, scale: np.ndarray, tensors: list[np.ndarray]):
        self.scale = scale
        self.tensors = tensors  # degrees 2, 3, ... in order

    def gradient(self, e: np.ndarray) -> np.ndarray:
        """d/de of the form at one error e (n,)."""
        z = e / self.scale
        g = np.zeros_like(z)
        for T in self.tensors:
            d, v = T.ndim, T
            for _ in range(d - 1):
                v = v @ z
            g = g + d * v
        return g / self.scale

    def times_gradient(self, M: np.ndarray) -> GradientMap:
        """e -> M grad(e) for a fixed matrix M (m, n), with the scales and M folded into the tensors."""
        terms = []
        for T in self.tensors:
            d = T.ndim
            Te = d * T
            for axis in range(d):  # z = e / s on every index
                shape = [1] * d
                shape[axis] = -1
                Te = Te / self.scale.reshape(shape)
            terms.append(np.tensordot(M, Te, axes=(1, 0)))  # (m, n, ..., n): d - 1 trailing indices
        return GradientMap(terms)


class GradientMap:
    """e -> sum_d K_d[e, ..., e]: a vector polynomial of one error, evaluated by tiny products."""

    def __init__(self, terms: list[np.ndarray]):
        self.terms = terms

    def __call__(self, e: np.ndarray) -> np.ndarray:
        # Horner: ((K_4 e + K_3) e + K_2) e, one product per degree
        v = self.terms[-1]
        for K in self.terms[-2::-1]:
            v = v @ e + K
        return v @ e


class PolynomialBasis:
    """sigma(e) and its gradient d sigma / d e for one error or a batch of them.

    Every monomial of degree 0..degree is computed once per error as a parent
    monomial of one degree less times one z_i; the gradient of a basis monomial
    with respect to z_i is E_ji times a monomial of one degree less, so it is a
    single gather from that table.
    """

    def __init__(self, scale: Sequence[float] | np.ndarray, degree: int = 2):
        scale = np.asarray(scale, dtype=float)
        if scale.ndim != 1 or not np.all(np.isfinite(scale)) or np.any(scale <= 0):
            raise BasisError(f"basis scales must be positive and finite, got {scale}")
        if degree not in DEGREES:
            raise BasisError(f"basis degree must be one of {DEGREES}, got {degree}")
        n = self.n = len(scale)
        self.scale = scale
        self.degree = degree
        table = monomial_exponents(n, degree, lowest=0)  # every monomial up to the degree
        index = {tuple(row): k for k, row in enumerate(table)}
        # build each monomial of degree >= 1 from a parent (one power less of its last variable)
        self._levels = []
        for d in range(1, degree + 1):
            ks = [k for k, row in enumerate(table) if row.sum() == d]
            var = [int(np.flatnonzero(table[k])[-1]) for k in ks]
            parent = [index[tuple(table[k] - np.eye(n, dtype=np.int64)[v])] for k, v in zip(ks, var)]
            self._levels.append((np.array(ks), np.array(parent), np.array(var)))
        self._n_table = len(table)
        self._basis_rows = np.array([k for k, row in enumerate(table) if row.sum() >= 2])
        self.E = table[self._basis_rows]
        self.p = len(self.E)
        self.n_quadratic = n * (n + 1) // 2
        # gradient: d sigma_j / d z_i = E_ji * (monomial E_j - e_i), or 0 where E_ji = 0
        self._grad_coef = self.E.astype(float)  # (p, n)
        lower = np.zeros((self.p, n), dtype=np.int64)
        for j, row in enumerate(self.E):
            for i in range(n):
                lower[j, i] = index[tuple(row - np.eye(n, dtype=np.int64)[i])] if row[i] else 0
        self._grad_index = lower
        self._grad_coef_scaled = self._grad_coef / scale  # chain rule: z = e / s
        self._quad_ij = [tuple(np.repeat(np.arange(n), row)) for row in self.E[: self.n_quadratic]]
        # For :meth:`form`: per degree, each tensor entry's monomial and its share 1 / (permutations)
        self._tensor_index = {}
        for d in range(2, degree + 1):
            monomial, flat, share = [], [], []
            for j, row in enumerate(self.E):
                if row.sum() != d:
                    continue
                perms = set(itertools.permutations(np.repeat(np.arange(n), row)))
                for idx in perms:
                    monomial.append(j)
                    flat.append(int(np.ravel_multi_index(idx, (n,) * d)))
                    share.append(1.0 / len(perms))
            self._tensor_index[d] = (np.array(monomial), np.array(flat), np.array(share))

    def _monomials(self, Z: np.ndarray) -> np.ndarray:
        """Every monomial of degree 0..degree at each z: (M, table size)."""
        T = np.empty((len(Z), self._n_table))
        T[:, 0] = 1.0
        for ks, parent, var in self._levels:
            T[:, ks] = T[:, parent] * Z[:, var]
        return T

    def values(self, e) -> np.ndarray:
        """sigma(e): (p,) for one error, (M, p) for a batch (M, n)."""
        Z, one = self._scaled(e)
        out = self._monomials(Z)[:, self._basis_rows]
        return out[0] if one else out

    def gradients(self, e) -> np.ndarray:
        """d sigma / d e: (p, n) for one error, (M, p, n) for a batch; units 1 / (unit of e_i)."""
        Z, one = self._scaled(e)
        G = self._monomials(Z)[:, self._grad_index] * self._grad_coef_scaled
        return G[0] if one else G

    def gradient_dot(self, e, w) -> np.ndarray:
        """grad sigma(e)^T w = d (w^T sigma) / d e for one error: (n,)."""
        return self.gradients(e).T @ w

    def form(self, w) -> PolynomialForm:
        """w^T sigma as symmetric tensors, for fast gradients at single errors (the actor)."""
        w = np.asarray(w, dtype=float)
        if w.shape != (self.p,):
            raise BasisError(f"weights must have {self.p} entries, got shape {w.shape}")
        tensors = []
        for d, (monomial, flat, share) in sorted(self._tensor_index.items()):
            T = np.zeros(self.n**d)
            T[flat] = w[monomial] * share  # every entry belongs to exactly one monomial
            tensors.append(T.reshape((self.n,) * d))
        return PolynomialForm(self.scale, tensors)

    def _scaled(self, e) -> tuple[np.ndarray, bool]:
        e = np.asarray(e, dtype=float)
        one = e.ndim == 1
        Z = np.atleast_2d(e)
        if Z.ndim != 2 or Z.shape[1] != self.n:
            raise BasisError(f"errors must have {self.n} components, got shape {e.shape}")
        return Z / self.scale, one

    def weights_from_matrix(self, P: np.ndarray) -> np.ndarray:
        """Weights with w^T sigma(e) = e^T P e (P symmetric, units of e), higher-order weights 0."""
        P = np.asarray(P, dtype=float)
        if P.shape != (self.n, self.n):
            raise BasisError(f"P must be {self.n}x{self.n}, got {P.shape}")
        Pz = self.scale[:, None] * 0.5 * (P + P.T) * self.scale[None, :]
        w = np.zeros(self.p)
        for k, (i, j) in enumerate(self._quad_ij):
            w[k] = Pz[i, i] if i == j else 2.0 * Pz[i, j]
        return w

    def matrix_from_weights(self, w) -> np.ndarray:
        """The symmetric P of the quadratic part: w^T sigma(e) = e^T P e + O(|e|^3)."""
        w = np.asarray(w, dtype=float)
        if w.shape != (self.p,):
            raise BasisError(f"weights must have {self.p} entries, got shape {w.shape}")
        Pz = np.zeros((self.n, self.n))
        for k, (i, j) in enumerate(self._quad_ij):
            if i == j:
                Pz[i, i] += w[k]
            else:
                Pz[i, j] += 0.5 * w[k]
                Pz[j, i] += 0.5 * w[k]
        return Pz / self.scale[:, None] / self.scale[None, :]

    def describe(self) -> str:
        kinds = {2: "quadratic", 3: "quadratic + cubic", 4: "quadratic + cubic + quartic"}
        return f"{kinds[self.degree]} monomials of e/s, {self.p} weights"
