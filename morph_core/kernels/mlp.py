"""A tanh network's forward pass on a batch of states, compiled (``LearnedModel.features``).

The ADP controller's learning step evaluates the learned model on its batch of errors (25
states online, 201 in pre-convergence) for the drift and for its span column: numpy does two
passes of five small products and four tanh calls each; this does one pass, with numba's BLAS
products and the vectorized tanh of :mod:`.fastmath` (at most 2 ulp from the C library's),
so the features agree with numpy's to rounding.

Layout (:class:`Network`): one float buffer with the input normalization (mean, std), then
per layer W^T (in x out, contiguous) and b; one int array with the layer count, the widths and
the offsets.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .fastmath import tanh_inplace


class Network:
    """Buffers of one network ((W, b) per layer, W out x in; tanh on all but the last layer)."""

    def __init__(self, layers, x_mean, x_std):
        chunks = [np.asarray(x_mean, dtype=np.float64).ravel(), np.asarray(x_std, dtype=np.float64).ravel()]
        widths = [layers[0][0].shape[1]] + [w.shape[0] for w, _ in layers]
        offsets, at = [], chunks[0].size + chunks[1].size
        for w, b in layers:
            wt = np.ascontiguousarray(np.asarray(w, dtype=np.float64).T).ravel()
            offsets.append(at)
            chunks += [wt, np.asarray(b, dtype=np.float64).ravel()]
            at += wt.size + len(b)
        self.net = np.concatenate(chunks)
        self.lay = np.array([len(layers), *widths, *offsets], dtype=np.int64)
        self.p = widths[-1]

    def __call__(self, X: np.ndarray) -> np.ndarray:
        """Features (M, p) of states X (M, n), a new array."""
        return forward(self.net, self.lay, np.ascontiguousarray(X, dtype=np.float64))


@njit(cache=True, error_model="numpy")
def forward(net, lay, X):
    n_layers = lay[0]
    widths = lay[1 : n_layers + 2]
    offsets = lay[n_layers + 2 :]
    M, n = X.shape
    z = np.empty((M, n))
    for i in range(M):
        for j in range(n):
            z[i, j] = (X[i, j] - net[j]) / net[n + j]
    width_max = 0
    for li in range(n_layers + 1):
        width_max = max(width_max, widths[li])
    bits = np.empty(M * width_max, dtype=np.int64)
    for li in range(n_layers):
        wi, wo = widths[li], widths[li + 1]
        o = offsets[li]
        WT = net[o : o + wi * wo].reshape((wi, wo))
        b = net[o + wi * wo : o + wi * wo + wo]
        nxt = np.empty((M, wo))
        np.dot(z, WT, nxt)
        for i in range(M):
            for j in range(wo):
                nxt[i, j] += b[j]
        if li < n_layers - 1:
            tanh_inplace(nxt.ravel(), bits)
        z = nxt
    return z
