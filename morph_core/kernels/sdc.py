"""The SDC factorization at one state, compiled (the work of ``SdcModel.at``).

One call computes, for the estimated state x_n and the trim set on the model: the network's
forward pass at the Gauss-Legendre nodes x_e + s_k x and at x_n, the reverse pass that sums
w_k d(Phi a_e)/dx over the nodes (only the learned rows: the others are zero), the airframe's
g(x) u_e part with its Jacobian, the known kinematic rows, the rank-one correction that
makes A(x) x = F(x) hold, B_u and B_a. :mod:`autopilot.controllers.sdc` documents the method;
this module only does the same arithmetic in one compiled call.

The same results to rounding, not bit for bit: the products go through BLAS (numba's
``np.dot``) and tanh through :mod:`.fastmath` instead of numpy's own kernels, so sums are
taken in another order and tanh differs by at most 2 ulp. ``tests/test_kernels.py`` holds
the tolerance.

Data: every constant (network weights with the input normalization folded in, node
positions and weights, output maps, the airframe's g constants) and every trim-dependent
piece sit in one float buffer ``net`` at offsets kept in one int array ``lay``
(:class:`SdcKernel` builds both), so a call passes four arrays. ``work`` holds the
activations, the reverse-mode gradients and the outputs.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .fastmath import tanh_inplace

N = 5  # states
# lay: scalars, then widths, learned rows, offsets (in this order)
L_LAYERS, L_NODES, L_P, L_NR, L_MANIFOLD, L_MA, L_KNOWN, L_NORMALIZED = range(8)
_N_SCALARS = 8
OFFSETS = (
    "s",
    "w",
    "W1T",
    "c1",
    "W1tile",
    "WoutT",
    "bout",
    "ce",
    "lamw",
    "xe",
    "ue",
    "g",
    "metric",
    "invvar",
    "ys",
    "em",
    "hidT",
    "hidb",
    "hidW",
)
(
    O_S,
    O_W,
    O_W1T,
    O_C1,
    O_W1TILE,
    O_WOUTT,
    O_BOUT,
    O_CE,
    O_LAMW,
    O_XE,
    O_UE,
    O_G,
    O_METRIC,
    O_INVVAR,
    O_YS,
    O_EM,
    O_HIDT,
    O_HIDB,
    O_HIDW,
) = range(len(OFFSETS))
G_FIELDS = (
    "rho0",
    "hs_km",
    "nexp",
    "ac",
    "t0",
    "lapse",
    "half_s",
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
RANK_ONE_MIN_NORM = 1e-6  # the same threshold as the numpy path (sdc.RANK_ONE_MIN_NORM)
# outputs at the head of work: A, Bu, then Ba (5 x m_a), F, p, x
W_A, W_BU, W_BA = 0, N * N, N * N + 2 * N
_SMALL = 32  # work floats for the small vectors of one call


class SdcKernel:
    """Buffers of one SDC model for :func:`sdc_at` (constant parts at build, trim parts by :meth:`set_trim`).

    ``hidden``: [(W, b)] of the tanh layers, the first with the input normalization folded
    in (W is out x in); ``w_out``, ``b_out``: the output layer; ``s`` (nodes + 1), ``w``
    (nodes): Gauss-Legendre nodes on [0, 1] with x_n itself last, and their weights;
    ``rows``: the learned rows; ``ys``: their output scales; ``e_manifold``: (p, 5 r)
    features -> Phi D (manifold mode) or None (paper mode); ``known``: geometry for the
    kinematic rows; ``metric_w``, ``inv_var``, ``normalized``: the rank-one metric;
    ``g``: the airframe constants in ``G_FIELDS`` order.
    """

    def __init__(
        self,
        hidden,
        w_out,
        b_out,
        s,
        w,
        rows,
        ys,
        e_manifold,
        known: bool,
        metric_w,
        inv_var,
        normalized: bool,
        g,
        m_a: int,
    ):
        f64 = lambda a: np.ascontiguousarray(a, dtype=np.float64)
        widths = [W.shape[0] for W, _ in hidden]
        nodes = len(w)
        parts: dict[str, np.ndarray] = {
            "s": f64(s),
            "w": f64(w),
            "W1T": f64(hidden[0][0].T),
            "c1": np.zeros(widths[0]),
            "W1tile": f64(np.tile(hidden[0][0], (nodes, 1))),
            "WoutT": f64(w_out.T),
            "bout": f64(b_out),
            "ce": np.zeros((w_out.shape[0], N)),
            "lamw": np.zeros((len(rows), nodes, widths[-1])),
            "xe": np.zeros(N),
            "ue": np.zeros(2),
            "g": f64(g),
            "metric": f64(metric_w),
            "invvar": f64(inv_var),
            "ys": f64(ys),
            "em": f64(e_manifold) if e_manifold is not None else np.zeros(1),
            "hidT": np.concatenate([f64(W.T).ravel() for W, _ in hidden[1:]] or [np.zeros(0)]),
            "hidb": np.concatenate([f64(b).ravel() for _, b in hidden[1:]] or [np.zeros(0)]),
            "hidW": np.concatenate([f64(W).ravel() for W, _ in hidden[1:]] or [np.zeros(0)]),
        }
        offsets, chunks, at = [], [], 0
        for name in OFFSETS:
            a = parts[name].ravel()
            offsets.append(at)
            chunks.append(a)
            at += a.size
        self.net = np.concatenate(chunks)
        self._off = dict(zip(OFFSETS, offsets))
        self.p = w_out.shape[0]
        self.m_a = m_a
        scalars = [len(hidden), nodes, self.p, len(rows), int(e_manifold is not None), m_a, int(known), int(normalized)]
        self.lay = np.array(scalars + widths + list(rows) + offsets, dtype=np.int64)
        rows_ = nodes + 1
        n_r = len(rows)
        size = (
            W_BA
            + N * m_a
            + N
            + self.p
            + N  # outputs
            + 2 * rows_ * sum(widths)  # activations, then 1 - h^2
            + 2 * n_r * nodes * max(widths)  # reverse-mode gradients, two alternating
            + _SMALL  # small vectors (g part, rank-one, offsets)
            + max(rows_ * max(widths), 1)
        )  # tanh's scratch (int64 bits)
        self.work = np.zeros(size)
        o = W_BA + N * m_a
        self.A = self.work[W_A:W_BU].reshape(N, N)
        self.Bu = self.work[W_BU:W_BA].reshape(N, 2)
        self.Ba = self.work[W_BA:o].reshape(N, m_a)
        self.F = self.work[o : o + N]
        self.features = self.work[o + N : o + N + self.p]
        self.x = self.work[o + N + self.p : o + 2 * N + self.p]

    def _part(self, name: str, size: int) -> np.ndarray:
        return self.net[self._off[name] : self._off[name] + size]

    def set_trim(self, c1, ce, lam_w, x_e, u_e) -> None:
        """The trim's pieces: first layer at x_e, features -> rates with a_e, its reverse seed
        (learned rows, nodes, last width; node weights folded in), x_e and u_e."""
        for name, value in (("c1", c1), ("ce", ce), ("lamw", lam_w), ("xe", x_e), ("ue", u_e)):
            v = np.asarray(value, dtype=np.float64).ravel()
            self._part(name, v.size)[:] = v

    def at(self, x_n: np.ndarray) -> None:
        """Fill :attr:`A`, :attr:`Bu`, :attr:`Ba`, :attr:`F`, :attr:`features`, :attr:`x` for x_n (a float64 (5,))."""
        sdc_at(self.net, self.lay, x_n, self.work)


@njit(cache=True, error_model="numpy")
def _g_part(net, off, nodes, x, out_g, out_j):
    """g(x_n) nonzeros and sum_k w_k d(g u_e)/dx at the nodes (sdc.SdcModel._g_part, term by term)."""
    o_g = off[O_G]
    rho0, hs_km, nexp, ac, t0, lapse = net[o_g], net[o_g + 1], net[o_g + 2], net[o_g + 3], net[o_g + 4], net[o_g + 5]
    half_s, mass, thr, c_iy = net[o_g + 6], net[o_g + 7], net[o_g + 8], net[o_g + 9]
    cl0, clh, clm, cm0, cmh, cmm = (
        net[o_g + 10],
        net[o_g + 11],
        net[o_g + 12],
        net[o_g + 13],
        net[o_g + 14],
        net[o_g + 15],
    )
    o_s, o_w, o_xe, o_ue = off[O_S], off[O_W], off[O_XE], off[O_UE]
    de, dt = net[o_ue], net[o_ue + 1]
    ve, ae, he = net[o_xe], net[o_xe + 1], net[o_xe + 4]
    xv, xa, xh = x[0], x[1], x[4]
    j01 = j10 = j11 = j14 = j30 = j34 = 0.0
    qs = cl = cmd = sa = ca = v = 0.0
    for k in range(nodes + 1):
        s = net[o_s + k]
        v, al, h_km = ve + s * xv, ae + s * xa, (he + s * xh) / 1000.0
        base = 1.0 - h_km / hs_km
        rho = rho0 * base**nexp
        tm = t0 - lapse * h_km
        sound = ac * math.sqrt(tm)
        mach = v / sound
        cl = cl0 + clh * h_km + clm * mach
        cmd = cm0 + cmh * h_km + cmm * mach
        qs = half_s * rho * v * v
        sa, ca = math.sin(al), math.cos(al)
        if k == nodes:  # the last point is x_n itself: g for B_u and F
            break
        w = net[o_w + k]
        dlnrho = -nexp / (1000.0 * hs_km * base)
        dmach_dh = mach * lapse / (2000.0 * tm)
        p = qs / v
        j01 -= w * thr * dt * sa / mass
        j10 += w * (-(de / mass) * (p / v * cl + p * clm / sound) + thr * dt * sa / (mass * v * v))
        j11 -= w * thr * dt * ca / (mass * v)
        j14 -= w * (de / mass) * p * (dlnrho * cl + clh / 1000.0 + clm * dmach_dh)
        j30 += w * c_iy * de * (2.0 * p * cmd + qs * cmm / sound)
        j34 += w * c_iy * de * qs * (dlnrho * cmd + cmh / 1000.0 + cmm * dmach_dh)
    out_g[0] = thr * ca / mass
    out_g[1] = -qs * cl / (mass * v)
    out_g[2] = -thr * sa / (mass * v)
    out_g[3] = qs * c_iy * cmd
    out_j[0], out_j[1], out_j[2], out_j[3], out_j[4], out_j[5] = j01, j10, j11, j14, j30, j34


@njit(cache=True, error_model="numpy")
def sdc_at(net, lay, xn, work):
    """A, B_u, B_a, F, the features at x_n and x = x_n - x_e into the head of ``work``."""
    n_layers, nodes, P, n_r = lay[L_LAYERS], lay[L_NODES], lay[L_P], lay[L_NR]
    manifold, m_a, known, normalized = lay[L_MANIFOLD], lay[L_MA], lay[L_KNOWN], lay[L_NORMALIZED]
    widths = lay[_N_SCALARS : _N_SCALARS + n_layers]
    rows = lay[_N_SCALARS + n_layers : _N_SCALARS + n_layers + n_r]
    off = lay[_N_SCALARS + n_layers + n_r :]
    pts = nodes + 1
    s = net[off[O_S] : off[O_S] + pts]
    wq = net[off[O_W] : off[O_W] + nodes]
    xe = net[off[O_XE] : off[O_XE] + N]
    w0 = widths[0]
    w_last = widths[n_layers - 1]

    # outputs
    A = work[W_A:W_BU].reshape((N, N))
    Bu = work[W_BU:W_BA].reshape((N, 2))
    o = W_BA + N * m_a
    Ba = work[W_BA:o].reshape((N, m_a))
    F = work[o : o + N]
    p = work[o + N : o + N + P]
    x = work[o + N + P : o + 2 * N + P]
    at = o + 2 * N + P
    for j in range(N):
        x[j] = xn[j] - xe[j]

    # activations of every layer at the nodes and x_n (rows), then 1 - h^2 beside them
    total = 0
    for li in range(n_layers):
        total += pts * widths[li]
    H = work[at : at + total]
    D = work[at + total : at + 2 * total]
    at += 2 * total
    gmax = 0
    for li in range(n_layers):
        gmax = max(gmax, widths[li])
    gsize = n_r * nodes * gmax
    GA = work[at : at + gsize]
    GB = work[at + gsize : at + 2 * gsize]
    at += 2 * gsize
    small = work[at : at + _SMALL]  # no allocation per call: gv (4), jv (6), wx (5), res (5)
    gv, jv, wx, res = small[0:4], small[4:10], small[10:15], small[15:20]
    at += _SMALL
    bits = work[at:].view(np.int64)

    # forward, layer 0: outer(s, x @ W1^T) + c1
    W1T = net[off[O_W1T] : off[O_W1T] + N * w0].reshape((N, w0))
    c1 = net[off[O_C1] : off[O_C1] + w0]
    h = H[0 : pts * w0].reshape((pts, w0))
    for i in range(w0):
        z = 0.0
        for j in range(N):
            z += x[j] * W1T[j, i]
        for k in range(pts):
            h[k, i] = s[k] * z + c1[i]
    tanh_inplace(H[0 : pts * w0], bits)
    h_at = 0
    t_at = off[O_HIDT]
    b_at = off[O_HIDB]
    for li in range(1, n_layers):
        wi, wo = widths[li - 1], widths[li]
        prev = H[h_at : h_at + pts * wi].reshape((pts, wi))
        nxt = H[h_at + pts * wi : h_at + pts * wi + pts * wo].reshape((pts, wo))
        WT = net[t_at : t_at + wi * wo].reshape((wi, wo))
        np.dot(prev, WT, nxt)
        b = net[b_at : b_at + wo]
        for k in range(pts):
            for i in range(wo):
                nxt[k, i] += b[i]
        tanh_inplace(H[h_at + pts * wi : h_at + pts * wi + pts * wo], bits)
        h_at += pts * wi
        t_at += wi * wo
        b_at += wo
    last = H[h_at : h_at + pts * w_last].reshape((pts, w_last))
    WoutT = net[off[O_WOUTT] : off[O_WOUTT] + w_last * P].reshape((w_last, P))
    bout = net[off[O_BOUT] : off[O_BOUT] + P]
    for c in range(P):
        z = 0.0
        for i in range(w_last):
            z += last[nodes, i] * WoutT[i, c]
        p[c] = z + bout[c]
    ce = net[off[O_CE] : off[O_CE] + P * N].reshape((P, N))
    for r in range(N):
        z = 0.0
        for c in range(P):
            z += p[c] * ce[c, r]
        F[r] = z
    for i in range(total):
        D[i] = 1.0 - H[i] * H[i]

    # reverse: G (learned row, node, unit), seeded with lam w_k at the last layer
    lamw = net[off[O_LAMW] : off[O_LAMW] + n_r * nodes * w_last]
    d_last = D[h_at : h_at + pts * w_last].reshape((pts, w_last))
    g = GA[0 : n_r * nodes * w_last].reshape((n_r * nodes, w_last))
    for o_ in range(n_r):
        for k in range(nodes):
            for i in range(w_last):
                g[o_ * nodes + k, i] = lamw[(o_ * nodes + k) * w_last + i] * d_last[k, i]
    cur, spare = GA, GB
    w_at = off[O_HIDW]
    # the non-transposed weights of layers 1.. are stored in order; walk them backwards
    for li in range(1, n_layers):
        w_at += widths[li] * widths[li - 1]
    d_at = h_at
    for li in range(n_layers - 1, 0, -1):
        wo, wi = widths[li], widths[li - 1]
        src = cur[0 : n_r * nodes * wo].reshape((n_r * nodes, wo))
        dst = spare[0 : n_r * nodes * wi].reshape((n_r * nodes, wi))
        w_at -= wo * wi
        W = net[w_at : w_at + wo * wi].reshape((wo, wi))
        np.dot(src, W, dst)
        d_at -= pts * wi
        d_prev = D[d_at : d_at + pts * wi].reshape((pts, wi))
        for o_ in range(n_r):
            for k in range(nodes):
                for i in range(wi):
                    dst[o_ * nodes + k, i] *= d_prev[k, i]
        cur, spare = spare, cur
    W1tile = net[off[O_W1TILE] : off[O_W1TILE] + nodes * w0 * N].reshape((nodes * w0, N))
    first = cur[0 : n_r * nodes * w0].reshape((n_r, nodes * w0))
    A_net = spare[0 : n_r * N].reshape((n_r, N))
    np.dot(first, W1tile, A_net)
    for i in range(N * N):
        work[W_A + i] = 0.0
    for o_ in range(n_r):
        for j in range(N):
            A[rows[o_], j] = A_net[o_, j]

    # the airframe's g(x) u_e part
    _g_part(net, off, nodes, x, gv, jv)
    g01, g10, g11, g30 = gv[0], gv[1], gv[2], gv[3]
    A[0, 1] += jv[0]
    A[1, 0] += jv[1]
    A[1, 1] += jv[2]
    A[1, 4] += jv[3]
    A[3, 0] += jv[4]
    A[3, 4] += jv[5]
    for i in range(2 * N):
        work[W_BU + i] = 0.0
    Bu[0, 1] = g01
    Bu[1, 0] = g10
    Bu[1, 1] = g11
    Bu[3, 0] = g30
    ue = net[off[O_UE] : off[O_UE] + 2]
    de, dt = ue[0], ue[1]
    F[0] += g01 * dt
    F[1] += g10 * de + g11 * dt
    F[3] += g30 * de

    if known:  # theta' = q and h' = V sin(theta - alpha), and their line integrals, exactly
        V_e, gam_e = xe[0], xe[2] - xe[1]
        F[2] = xe[3] + x[3]
        F[4] = (V_e + x[0]) * math.sin(gam_e + x[2] - x[1]) - V_e * math.sin(gam_e)
        for j in range(N):
            A[2, j] = 0.0
        A[2, 3] = 1.0
        sin_w = 0.0
        vcos_w = 0.0
        for k in range(nodes):
            V = V_e + s[k] * x[0]
            gam = gam_e + s[k] * (x[2] - x[1])
            sin_w += wq[k] * math.sin(gam)
            vcos_w += wq[k] * (V * math.cos(gam))
        A[4, 0], A[4, 1], A[4, 2], A[4, 3], A[4, 4] = sin_w, -vcos_w, vcos_w, 0.0, 0.0

    # rank-one correction: A x = F to rounding
    metric = net[off[O_METRIC] : off[O_METRIC] + N]
    invvar = net[off[O_INVVAR] : off[O_INVVAR] + N]
    xwx = 0.0
    size2 = 0.0
    for j in range(N):
        wx[j] = metric[j] * x[j]
        xwx += x[j] * wx[j]
        size2 += x[j] * (invvar[j] * x[j])
    if normalized:
        size2 = xwx
    if size2 > RANK_ONE_MIN_NORM * RANK_ONE_MIN_NORM:
        for i in range(N):
            ax = 0.0
            for j in range(N):
                ax += A[i, j] * x[j]
            res[i] = (F[i] - ax) / xwx
        for i in range(N):
            for j in range(N):
                A[i, j] += res[i] * wx[j]

    # B_a: Phi(x_n) (paper: block diagonal on the learned rows) or Phi(x_n) D
    for i in range(N * m_a):
        work[W_BA + i] = 0.0
    ys = net[off[O_YS] : off[O_YS] + n_r]
    if manifold:
        em = net[off[O_EM] : off[O_EM] + P * N * m_a].reshape((P, N * m_a))
        for col in range(N * m_a):
            z = 0.0
            for c in range(P):
                z += p[c] * em[c, col]
            work[W_BA + col] = z
    else:
        for o_ in range(n_r):
            for c in range(P):
                Ba[rows[o_], o_ * P + c] = ys[o_] * p[c]
    if known:
        for j in range(m_a):
            Ba[2, j] = 0.0
            Ba[4, j] = 0.0
