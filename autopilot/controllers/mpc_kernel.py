"""The MPC's preparation phase compiled (numba): the learned model along a horizon, linearized and held.

One call does what :meth:`~autopilot.controllers.mpc_model.LearnedDynamics.along` does on numpy: at each of
the M points (x_k, u_k) the learned drift (the network's forward pass, a(xi) by the bundle's span map, the
geometric kinematic rows), its Jacobian (reverse mode, one BLAS product per layer for all points and
learned rows), d f / d xi, the known g(x) with the analytic Jacobian of g(x) u (the derivatives of the
atmosphere fit, the Mach number and the two input derivatives CLde, CMde written out), then the
zero-order-hold step by the same scaled series as :func:`~autopilot.controllers.mpc_model.zoh`, and the
affine term d. numpy's path costs a few dozen calls of ~5-20 us each; this is one.

The same numbers to rounding, not bit for bit (BLAS sums in another order, tanh by :mod:`morph_core.kernels.
fastmath` within 2 ulp): ``tests/test_mpc.py`` holds the tolerance. A flight on either path repeats exactly.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from morph_core.kernels.fastmath import tanh_inplace

N = 5
NU = 3
#: the airframe's constants of g(x), in this order
G_FIELDS = (
    "rho0",
    "hs_km",
    "nexp",
    "ac",
    "t0",
    "lapse",
    "area",
    "mass",
    "thr",
    "c_iy",
    "cl0",
    "clh",
    "clm",
    "cm0",
    "cmh",
    "cmm",
)


def g_constants(af) -> np.ndarray:
    """The airframe numbers :func:`morph_core.longitudinal.control_matrix` uses, in :data:`G_FIELDS` order."""
    cl, cm = af.aero["CLde"], af.aero["CMde"]
    return np.array(
        [
            af.rho0_kg_m3,
            af.h_scale_km,
            af.rho_exponent,
            af.a_coeff,
            af.T0_K,
            af.lapse_K_km,
            af.wing_area_m2,
            af.mass_kg,
            af.thrust_per_pct_N,
            af.chord_m / af.Iy_kg_m2,
            cl.const,
            cl.h_km,
            cl.mach,
            cm.const,
            cm.h_km,
            cm.mach,
        ],
        dtype=np.float64,
    )


@njit(cache=True, error_model="numpy")
def _span_terms(affine, xs, a_k, a0, a1, xi, a, slope):
    """a(xi) and d a / d xi by the bundle's span map (LearnedModel.a_at, a_slope)."""
    if affine:
        for j in range(a.size):
            a[j] = a0[j] + xi * a1[j]
            slope[j] = a1[j]
        return
    n = xs.size
    seg = np.searchsorted(xs, xi, side="right") - 1
    seg = min(max(seg, 0), n - 2)
    inside = 1.0 if xs[0] <= xi <= xs[n - 1] else 0.0
    for j in range(a.size):
        s = (a_k[seg + 1, j] - a_k[seg, j]) / (xs[seg + 1] - xs[seg])
        slope[j] = s * inside
        if xi <= xs[0]:
            a[j] = a_k[0, j]
        elif xi >= xs[n - 1]:
            a[j] = a_k[n - 1, j]
        else:
            a[j] = a_k[seg, j] + (xi - xs[seg]) * s


@njit(cache=True, error_model="numpy")
def _matmul(P, Q, out):
    n, m, k = P.shape[0], Q.shape[1], P.shape[1]
    for i in range(n):
        for j in range(m):
            s = 0.0
            for t in range(k):
                s += P[i, t] * Q[t, j]
            out[i, j] = s


@njit(cache=True, error_model="numpy")
def horizon(
    WT,
    Wf,
    bias,
    x_mean,
    x_std,
    ys,
    rows,
    kin_theta,
    kin_h,
    affine,
    xs,
    a_k,
    a0,
    a1,
    g,
    X,
    U,
    x_e,
    u_e,
    dt,
    terms,
    Phi,
    GB,
    d,
):
    """Phi (M, 5, 5), GB (M, 5, 3), d (M, 5) of the held steps about the points X (M, 5), U (M, 3) (absolute);
    d in deviations from (x_e, u_e). ``WT``/``Wf``: each layer's weights in x out and out x in, ``bias``."""
    M = X.shape[0]
    n_layers = len(WT)
    n_r = rows.size
    p = WT[n_layers - 1].shape[1]
    n_a = n_r * p
    F = np.zeros((M, N))
    A = np.zeros((M, N, N))
    B = np.zeros((M, N, NU))
    # --- network forward, hidden activations kept
    z = np.empty((M, N))
    for m in range(M):
        for j in range(N):
            z[m, j] = (X[m, j] - x_mean[j]) / x_std[j]
    hidden = []
    for li in range(n_layers):
        nxt = np.dot(z, WT[li])
        b = bias[li]
        for m in range(M):
            for j in range(nxt.shape[1]):
                nxt[m, j] += b[j]
        if li < n_layers - 1:
            flat = nxt.ravel()
            tanh_inplace(flat, np.empty(flat.size, dtype=np.int64))
            hidden.append(nxt)
        z = nxt
    phi = z
    # --- learned rows, their span column, and the reverse seed
    a = np.empty(n_a)
    slope = np.empty(n_a)
    seed = np.empty((M * n_r, p))
    for m in range(M):
        _span_terms(affine, xs, a_k, a0, a1, U[m, 2], a, slope)
        for i in range(n_r):
            f = 0.0
            fx = 0.0
            for k in range(p):
                w = ys[i] * a[i * p + k]
                seed[m * n_r + i, k] = w
                f += phi[m, k] * w
                fx += phi[m, k] * ys[i] * slope[i * p + k]
            F[m, rows[i]] = f
            B[m, rows[i], 2] = fx
    grad = np.dot(seed, Wf[n_layers - 1])
    for li in range(n_layers - 2, -1, -1):
        h = hidden[li]
        for r in range(M * n_r):
            m = r // n_r
            for j in range(grad.shape[1]):
                grad[r, j] *= 1.0 - h[m, j] * h[m, j]
        grad = np.dot(grad, Wf[li])
    for m in range(M):
        for i in range(n_r):
            for j in range(N):
                A[m, rows[i], j] = grad[m * n_r + i, j] / x_std[j]
    # --- kinematics and the known g(x) with the Jacobian of g(x) u
    rho0, hs_km, nexp, ac, t0, lapse = g[0], g[1], g[2], g[3], g[4], g[5]
    area, mass, thr, c_iy = g[6], g[7], g[8], g[9]
    cl0, clh, clm, cm0, cmh, cmm = g[10], g[11], g[12], g[13], g[14], g[15]
    for m in range(M):
        V, al, th, q, h = X[m, 0], X[m, 1], X[m, 2], X[m, 3], X[m, 4]
        de, dthr = U[m, 0], U[m, 1]
        if kin_theta:
            F[m, 2] = q
            A[m, 2, 3] = 1.0
        if kin_h:
            gam = th - al
            sg, cg = math.sin(gam), math.cos(gam)
            F[m, 4] = V * sg
            A[m, 4, 0] = sg
            A[m, 4, 1] = -V * cg
            A[m, 4, 2] = V * cg
        h_km = h / 1000.0
        base = 1.0 - h_km / hs_km
        rho = rho0 * base**nexp
        tk = t0 - lapse * h_km
        sound = ac * math.sqrt(tk)
        mach = V / sound
        cl = cl0 + clh * h_km + clm * mach
        cm = cm0 + cmh * h_km + cmm * mach
        sa, ca = math.sin(al), math.cos(al)
        g01 = thr * ca / mass
        g10 = -0.5 * rho * V * area * cl / mass
        g11 = -thr * sa / (mass * V)
        g30 = 0.5 * rho * V * V * area * c_iy * cm
        F[m, 0] += g01 * dthr
        F[m, 1] += g10 * de + g11 * dthr
        F[m, 3] += g30 * de
        B[m, 0, 1] = g01
        B[m, 1, 0] = g10
        B[m, 1, 1] = g11
        B[m, 3, 0] = g30
        drho = -rho * nexp / (1000.0 * hs_km * base)
        dmach = mach * lapse / (2000.0 * tk)
        A[m, 0, 1] += -thr * sa / mass * dthr
        A[m, 1, 0] += (-0.5 * rho * area / mass * (cl + V * clm / sound)) * de + thr * sa / (mass * V * V) * dthr
        A[m, 1, 1] += -thr * ca / (mass * V) * dthr
        A[m, 1, 4] += -0.5 * area * V / mass * (drho * cl + rho * (clh / 1000.0 + clm * dmach)) * de
        A[m, 3, 0] += c_iy * (rho * area * V * cm + 0.5 * rho * V * V * area * cmm / sound) * de
        A[m, 3, 4] += c_iy * 0.5 * area * V * V * (drho * cm + rho * (cmh / 1000.0 + cmm * dmach)) * de
    # --- the hold: Phi = e^(A dt), Gamma = int e^(A s) ds (scaled series, squarings), GB, d
    S = np.empty((N, N))
    T = np.empty((N, N))
    Gam = np.empty((N, N))
    P = np.empty((N, N))
    for m in range(M):
        Am = A[m]
        norm = 0.0
        for j in range(N):
            c = 0.0
            for i in range(N):
                c += abs(Am[i, j])
            norm = max(norm, c)
        norm *= dt
        sq = 0
        if norm > 0.5:
            sq = int(math.ceil(math.log2(norm / 0.5)))
        tau = dt / 2.0**sq
        fact = 1.0
        for k in range(2, terms + 1):
            fact *= k
        for i in range(N):
            for j in range(N):
                S[i, j] = (1.0 if i == j else 0.0) / fact
        for k in range(terms - 1, 0, -1):
            fact /= k + 1
            _matmul(Am, S, T)
            for i in range(N):
                for j in range(N):
                    S[i, j] = tau * T[i, j] + ((1.0 / fact) if i == j else 0.0)
        for i in range(N):
            for j in range(N):
                Gam[i, j] = S[i, j] * tau
        _matmul(Am, Gam, P)
        for i in range(N):
            P[i, i] += 1.0
        for _ in range(sq):
            _matmul(P, Gam, T)
            for i in range(N):
                for j in range(N):
                    Gam[i, j] += T[i, j]
            _matmul(P, P, T)
            P[:, :] = T
        Phi[m] = P
        _matmul(Gam, B[m], GB[m])
        for i in range(N):
            s = X[m, i] - x_e[i]
            for j in range(N):
                s += Gam[i, j] * F[m, j] - P[i, j] * (X[m, j] - x_e[j])
            for j in range(NU):
                s -= GB[m, i, j] * (U[m, j] - u_e[j])
            d[m, i] = s
