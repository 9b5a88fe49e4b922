"""The ADP learner's Bellman errors and update laws, compiled (``adp_learning.ActorCritic``).

One iteration of the learning step on a batch of M errors (25 online, 201 in pre-convergence)
with p basis weights (50 for the cubic basis): the monomials and their gradients (M x p x n),
the actor's output, the closed-loop error rates, the regressors and the Bellman errors
(:func:`bellman`), then the critic's recursive least squares (a p x p information matrix and one
solve) and the actor's law (:func:`update`). On numpy each of these is a few dozen small array
operations with their temporaries; here they are loops over the batch.

The same results to rounding: the monomials and their gradients are the same products as
numpy's gathers (bit for bit); sums run in index order where numpy's products sum in BLAS's
order; the solve is LAPACK's (``np.linalg.solve``, LU with partial pivoting, as numpy's).

The model's airframe parts on a batch of states (``adp_model``): g(x) (:func:`control_matrix`,
``longitudinal.control_matrix`` term by term) and the airframe model's drift and span column
(:func:`airframe_drift`, the physics kernel's derivatives at xi = 0 and 1), with the airframe
constants of :func:`.physics.airframe_constants`.

Basis tables (:func:`basis_tables` in ``adp_learning``): ``levels`` (L x 3: monomial, parent,
variable, in the order numpy builds them), ``basis_rows`` (p), ``grad_index`` and
``grad_coef`` (p x n, the coefficients already divided by the scales), ``scale`` (n).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .physics import _C, _CLDE, _CMDE, _IY, _M, _S, _T, _atmosphere, _fit, derivatives


@njit(cache=True, error_model="numpy")
def _monomials(E, scale, n_table, levels):
    M, n = E.shape
    T = np.empty((M, n_table))
    for i in range(M):
        T[i, 0] = 1.0
        for r in range(levels.shape[0]):
            T[i, levels[r, 0]] = T[i, levels[r, 1]] * (E[i, levels[r, 2]] / scale[levels[r, 2]])
    return T


@njit(cache=True, error_model="numpy")
def _r_inv_gt(G, grad_va, R_inv, s, gtv, out):
    """out = R^-1 G_s^T grad_va_s (m,) for batch row s; gtv is scratch (m,)."""
    n, m = G.shape[1], G.shape[2]
    for a in range(m):
        acc = 0.0
        for i in range(n):
            acc += G[s, i, a] * grad_va[s, i]
        gtv[a] = acc
    for a in range(m):
        acc = 0.0
        for b in range(m):
            acc += R_inv[a, b] * gtv[b]
        out[a] = acc


@njit(cache=True, error_model="numpy")
def _quadratic(X, s, W):
    """x_s^T W x_s for batch row s, as numpy's ((X @ W) * X).sum(axis=1)."""
    out = 0.0
    for i in range(X.shape[1]):
        acc = 0.0
        for k in range(X.shape[1]):
            acc += X[s, k] * W[k, i]
        out += acc * X[s, i]
    return out


@njit(cache=True, error_model="numpy")
def bellman(E, F, G, Wc, Wa, Q, R, R_inv, discount, scale, n_table, levels, basis_rows, grad_index, grad_coef):
    """delta (M,), omega (M, p), grads (M, p, n), grad_va (M, n), mu (M, m), edot (M, n):
    ``ActorCritic.bellman`` for errors E (M, n), model values F (M, n) and G (M, n, m)."""
    M, n = E.shape
    m = G.shape[2]
    p = basis_rows.shape[0]
    T = _monomials(E, scale, n_table, levels)
    grads = np.empty((M, p, n))
    grad_va = np.zeros((M, n))
    mu = np.empty((M, m))
    edot = np.empty((M, n))
    omega = np.zeros((M, p))
    delta = np.empty(M)
    gtv = np.empty(m)
    u = np.empty(m)
    for s in range(M):
        for j in range(p):
            for i in range(n):
                gr = T[s, grad_index[j, i]] * grad_coef[j, i]
                grads[s, j, i] = gr
                grad_va[s, i] += gr * Wa[j]
        _r_inv_gt(G, grad_va, R_inv, s, gtv, u)
        for a in range(m):
            mu[s, a] = -0.5 * u[a]
        for i in range(n):
            acc = 0.0
            for a in range(m):
                acc += G[s, i, a] * mu[s, a]
            edot[s, i] = F[s, i] + acc
        for j in range(p):
            acc = 0.0
            for i in range(n):
                acc += grads[s, j, i] * edot[s, i]
            omega[s, j] = acc
        if discount != 0.0:
            for j in range(p):
                omega[s, j] = omega[s, j] - discount * T[s, basis_rows[j]]
        r = _quadratic(E, s, Q) + _quadratic(mu, s, R)
        v = 0.0
        for j in range(p):
            v += omega[s, j] * Wc[j]
        delta[s] = v + r
    return delta, omega, grads, grad_va, mu, edot


@njit(cache=True, error_model="numpy")
def update(delta, omega, grads, grad_va, G, Wc, Wa, info, R_inv, current, k, beta, ka1, gains):
    """One iteration of the update laws (``ActorCritic.update``); gains = [kc, ka2, nu, gamma_max].
    Returns the new (Wc, Wa, info)."""
    M, p = omega.shape
    n = grads.shape[2]
    m = G.shape[2]
    kc, ka2, nu, gamma_max = gains[0], gains[1], gains[2], gains[3]
    c_ext = 1.0 / max(M - 1, 1)
    wgt = np.empty(M)
    for s in range(M):
        acc = 0.0
        for j in range(p):
            acc += omega[s, j] * omega[s, j]
        c = (1.0 if current else 0.0) if s == 0 else c_ext
        wgt[s] = c / (1.0 + nu * acc)
    omw = np.empty((p, M))  # omega^T scaled by the weights, as numpy's (om.T * wgt)
    for s in range(M):
        for j in range(p):
            omw[j, s] = omega[s, j] * wgt[s]
    new = np.dot(omw, np.ascontiguousarray(omega))  # BLAS, as numpy's product
    for a in range(p):
        for b in range(p):
            new[a, b] = (1.0 - beta) * info[a, b] + new[a, b]
        new[a, a] += beta / gamma_max
    sym = np.empty((p, p))
    for a in range(p):
        for b in range(p):
            sym[a, b] = 0.5 * (new[a, b] + new[b, a])
    rhs = np.zeros(k)
    for j in range(k):
        acc = 0.0
        for s in range(M):
            acc += omega[s, j] * (wgt[s] * delta[s])
        rhs[j] = acc
    step = np.zeros(p)
    lhs = np.ascontiguousarray(sym[:k, :k])
    if np.isfinite(lhs).all() and np.isfinite(rhs).all():
        step[:k] = np.linalg.solve(lhs, rhs)
    else:  # numba's solve refuses them; numpy's LAPACK returns NaN, which the safeguard then catches
        step[:k] = np.nan
    # the actor's cross term kc sum_i c_i G_sigma,i W_a omega_i^T W_c / (4 rho_i)
    cross = np.zeros(p)
    gtv = np.empty(m)
    u = np.empty(m)
    v = np.empty(n)
    for s in range(M):
        _r_inv_gt(G, grad_va, R_inv, s, gtv, u)
        for i in range(n):
            acc = 0.0
            for a in range(m):
                acc += G[s, i, a] * u[a]
            v[i] = acc
        ow = 0.0
        for j in range(p):
            ow += omega[s, j] * Wc[j]
        f = wgt[s] * ow / 4.0
        for j in range(p):
            acc = 0.0
            for i in range(n):
                acc += grads[s, j, i] * v[i]
            cross[j] += f * acc
    Wc_new = np.empty(p)
    Wa_new = np.empty(p)
    for j in range(p):
        Wc_new[j] = Wc[j] - step[j]
        d = -ka1 * (Wa[j] - Wc[j]) - ka2 * Wa[j] + kc * cross[j]
        Wa_new[j] = Wa[j] + (d if j < k else 0.0)
    return Wc_new, Wa_new, sym


@njit(cache=True, error_model="numpy")
def control_matrix(c, X):
    """g(x) (M, 5, 2) of states X (M, 5): longitudinal.control_matrix, term by term."""
    M = X.shape[0]
    out = np.zeros((M, 5, 2))
    m, T = c[_M], c[_T]
    for s in range(M):
        V, alpha, h = X[s, 0], X[s, 1], X[s, 4]
        rho, sound = _atmosphere(c, h)
        h_km = h / 1000.0
        mach = V / sound
        qbar_S = 0.5 * rho * V * V * c[_S]
        out[s, 0, 1] = T * math.cos(alpha) / m
        out[s, 1, 0] = -qbar_S * _fit(c, _CLDE, h_km, mach, 0.0) / (m * V)
        out[s, 1, 1] = -T * math.sin(alpha) / (m * V)
        out[s, 3, 0] = qbar_S * c[_C] * _fit(c, _CMDE, h_km, mach, 0.0) / c[_IY]
    return out


@njit(cache=True, error_model="numpy")
def airframe_drift(c, X, xi):
    """f(x, xi) with zero inputs and d f / d xi = f(x, 1) - f(x, 0) (exact: f is affine in xi),
    both (M, 5): AirframeAdpModel.drift_and_span_column."""
    M = X.shape[0]
    f = np.empty((M, 5))
    d = np.empty((M, 5))
    for s in range(M):
        a = derivatives(c, X[s, 0], X[s, 1], X[s, 2], X[s, 3], X[s, 4], 0.0, 0.0, 0.0)
        b = derivatives(c, X[s, 0], X[s, 1], X[s, 2], X[s, 3], X[s, 4], 0.0, 0.0, 1.0)
        for i in range(5):
            f[s, i] = a[i] + xi * (b[i] - a[i])
            d[s, i] = b[i] - a[i]
    return f, d
