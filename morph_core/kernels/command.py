"""Command evaluation of the linear-feedback controllers and of the ADP actor, compiled.

Per step these are a few dozen multiply-adds; on numpy each operation costs a call
(``K @ (x - x_e)`` alone is about 3.5 us), so they are loops here, called with the state
as given (a tuple or a float array) and a constant buffer per controller:

- :func:`affine`: u = u_0 - K (x - x_e) for K of ``rows`` (2 or 3) x 5 (the LQRs);
- :func:`game`: the coordinated controller's u = u_e - K_u (x - x_e) and, in manifold mode with
  the linear span map, xi = xi_e + w^T (c_ref + delta) + b - xi_of(c_ref), delta = -K_a (x - x_e),
  clipped to [0, 1] (NaN stays NaN; a non-finite delta gives xi_e, as SdcModel.span_command's
  refusal does in the controller);
- :func:`polynomial`: the ADP actor's u_e + sum_d K_d[e, ..., e] by Horner's rule
  (adp_basis.GradientMap), degrees 2..4.

The same results to rounding: numpy's products sum in BLAS's order, these in index order.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

N = 5


@njit(cache=True, error_model="numpy")
def affine(cb, x):
    """cb = [rows, x_e (5), u_0 (rows), K (rows x 5, row major)]; returns 3 values (NaN past ``rows``)."""
    rows = int(cb[0])
    e0, e1, e2, e3, e4 = x[0] - cb[1], x[1] - cb[2], x[2] - cb[3], x[3] - cb[4], x[4] - cb[5]
    out0 = out1 = out2 = math.nan
    for r in range(rows):
        k = 6 + rows + r * N
        v = cb[6 + r] - (cb[k] * e0 + cb[k + 1] * e1 + cb[k + 2] * e2 + cb[k + 3] * e3 + cb[k + 4] * e4)
        if r == 0:
            out0 = v
        elif r == 1:
            out1 = v
        else:
            out2 = v
    return out0, out1, out2


def affine_buffer(x_e, u_0, K) -> np.ndarray:
    """The buffer of :func:`affine`."""
    K = np.asarray(K, dtype=float)
    return np.concatenate(([float(K.shape[0])], np.asarray(x_e, dtype=float), np.asarray(u_0, dtype=float), K.ravel()))


@njit(cache=True, error_model="numpy")
def _py_min(a, b):
    return b if b < a else a


@njit(cache=True, error_model="numpy")
def _py_max(a, b):
    return b if b > a else a


@njit(cache=True, error_model="numpy")
def game(cb, Ku, Ka, with_span, x):
    """cb = [x_e (5), u_e (2), xi_e, b, bias, r, w (r), c_ref (r)] (:func:`game_buffer`); ``Ka``: (r, 5),
    read if ``with_span``. Returns (elevator, throttle, span)."""
    e = (x[0] - cb[0], x[1] - cb[1], x[2] - cb[2], x[3] - cb[3], x[4] - cb[4])
    u0 = cb[5] - (Ku[0, 0] * e[0] + Ku[0, 1] * e[1] + Ku[0, 2] * e[2] + Ku[0, 3] * e[3] + Ku[0, 4] * e[4])
    u1 = cb[6] - (Ku[1, 0] * e[0] + Ku[1, 1] * e[1] + Ku[1, 2] * e[2] + Ku[1, 3] * e[3] + Ku[1, 4] * e[4])
    xi_e = cb[7]
    if not with_span:
        return u0, u1, xi_e
    r = int(cb[10])
    s = 0.0
    for i in range(r):
        delta = -(Ka[i, 0] * e[0] + Ka[i, 1] * e[1] + Ka[i, 2] * e[2] + Ka[i, 3] * e[3] + Ka[i, 4] * e[4])
        if not math.isfinite(delta):
            return u0, u1, xi_e
        s += cb[11 + i] * (cb[11 + r + i] + delta)
    xi = s + cb[8] + cb[9]
    return u0, u1, _py_min(_py_max(xi, 0.0), 1.0)


def game_buffer(x_e, u_e, xi_e: float, line_coef, bias: float, c_ref) -> np.ndarray:
    """The buffer of :func:`game`: ``line_coef`` = (w, b) of xi ~ w^T c + b, ``bias`` added after it."""
    w = np.asarray(line_coef, dtype=float)
    return np.concatenate(
        (
            np.asarray(x_e, dtype=float),
            np.asarray(u_e, dtype=float),
            [float(xi_e), w[-1], float(bias), float(len(w) - 1)],
            w[:-1],
            np.asarray(c_ref, dtype=float),
        )
    )


@njit(cache=True, error_model="numpy")
def polynomial(cb, x):
    """cb = [m, top, x_e (5), u_e (m), K_2 (m x 5), K_3 (m x 5 x 5), ... K_top]; returns 3 values
    u_e + ((K_top e + K_(top-1)) e + ... + K_2) e (NaN past m), each product contracting the last
    index with e = x - x_e: adp_basis.GradientMap's Horner scheme, row by row."""
    m = int(cb[0])
    top = int(cb[1])
    e = np.empty(N)
    for k in range(N):
        e[k] = x[k] - cb[2 + k]
    o_u = 7
    offs = np.zeros(top + 1, dtype=np.int64)
    at = o_u + m
    size = m * N
    for d in range(2, top + 1):
        offs[d] = at
        at += size
        size *= N
    acc = np.empty(N ** (top - 1))
    out = np.full(3, math.nan)
    for i in range(m):
        n_d = N ** (top - 1)
        base = offs[top] + i * n_d
        for j in range(n_d):
            acc[j] = cb[base + j]
        for d in range(top, 1, -1):
            length = n_d // N  # contract the last index with e
            for j in range(length):
                s = 0.0
                for k in range(N):
                    s += acc[j * N + k] * e[k]
                acc[j] = s
            if d > 2:  # then add K_(d-1)'s row
                n_d = length
                base = offs[d - 1] + i * n_d
                for j in range(n_d):
                    acc[j] += cb[base + j]
        out[i] = cb[o_u + i] + acc[0]
    return out[0], out[1], out[2]


def polynomial_buffer(x_e, u_e, terms) -> np.ndarray:
    """The buffer of :func:`polynomial` from adp_basis.GradientMap.terms (degrees 2.. in order)."""
    terms = [np.asarray(K, dtype=float) for K in terms]
    m = terms[0].shape[0]
    return np.concatenate(
        (
            [float(m), float(len(terms) + 1)],
            np.asarray(x_e, dtype=float),
            np.asarray(u_e, dtype=float),
            *[K.ravel() for K in terms],
        )
    )
