"""The learned model at run time, in numpy (a single state costs microseconds, not a torch call).

f(x_n, a) = Phi(x_n) a in physical units, with Phi(x) = blockdiag(s_i phi(x~)^T),
x~ = (x_n - mean) / std and s the output scale. Built from a bundle only.
"""
from __future__ import annotations

import numpy as np

from .bundle import BundleError, load_bundle, unpack_bundle

N = 5


class LearnedModel:
    def __init__(self, meta: dict, arrays: dict[str, np.ndarray], digest: str = ""):
        self.meta, self.digest = meta, digest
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
        n = len(self.xi)
        sizes = [self.phi_layers[0][0].shape[1]] + [w.shape[0] for w, _ in self.phi_layers]
        if sizes[0] != N or sizes[-1] != N:
            raise BundleError(f"phi must map 5 -> ... -> 5, bundle has {sizes}")
        for name, v, shape in (("norm.x_mean", self.x_mean, (N,)), ("norm.x_std", self.x_std, (N,)),
                               ("norm.y_scale", self.y_scale, (N,)), ("a", self.a, (n, N * N)), ("xi", self.xi, (n,))):
            if v.shape != shape:
                raise BundleError(f"array {name!r} has shape {v.shape}, expected {shape}")
        if np.any(self.x_std <= 0) or np.any(self.y_scale <= 0):
            raise BundleError("normalization scales must be positive")
        if self.rho_layers and (self.rho_layers[0][0].shape[1] != 2 * N or self.rho_layers[-1][0].shape[0] != n):
            raise BundleError("classifier must map 10 -> ... -> number of spans")

    @staticmethod
    def _layers(arrays, prefix):
        layers, i = [], 0
        while f"{prefix}.{i}.weight" in arrays:
            w, b = arrays[f"{prefix}.{i}.weight"], arrays[f"{prefix}.{i}.bias"]
            if w.ndim != 2 or b.shape != (w.shape[0],) or (layers and layers[-1][0].shape[0] != w.shape[1]):
                raise BundleError(f"{prefix} layer {i}: shapes {w.shape}, {b.shape} do not chain")
            layers.append((w, b))
            i += 1
        if not layers:
            raise BundleError(f"bundle has no {prefix} layers")
        return layers

    @classmethod
    def from_file(cls, path, key: bytes | None = None) -> "LearnedModel":
        return cls(*load_bundle(path, key))

    @classmethod
    def from_bytes(cls, blob: bytes, key: bytes | None = None) -> "LearnedModel":
        return cls(*unpack_bundle(blob, key))

    def features(self, x) -> np.ndarray:
        """phi(x~) for one state (5,) or a batch (M, 5)."""
        z = (np.asarray(x, dtype=float) - self.x_mean) / self.x_std
        last = len(self.phi_layers) - 1
        for i, (w, b) in enumerate(self.phi_layers):
            z = z @ w.T + b
            if i < last:
                z = np.tanh(z)
        return z

    def Phi(self, x) -> np.ndarray:
        """The 5 x 25 regressor for one state, physical units."""
        p = self.features(x)
        out = np.zeros((N, N * N))
        for i in range(N):
            out[i, i * N:(i + 1) * N] = self.y_scale[i] * p
        return out

    def f(self, x, a) -> np.ndarray:
        """Phi(x) a for states (M, 5) or one state."""
        W = np.asarray(a, dtype=float).reshape(N, N).T     # columns w_i
        return (self.features(x) @ W) * self.y_scale

    def a_at(self, xi) -> np.ndarray:
        """a for span(s) ``xi``: piecewise linear between the adapted a_k, held beyond the ends.

        One span gives (25,); an array of spans gives (M, 25).
        """
        order = np.argsort(self.xi)
        xs, A = self.xi[order], self.a[order]
        q = np.atleast_1d(np.asarray(xi, dtype=float))
        out = np.stack([np.interp(q, xs, A[:, j]) for j in range(A.shape[1])], axis=-1)
        return out[0] if np.ndim(xi) == 0 else out

    def f_as_flown(self, x, xi) -> np.ndarray:
        """Phi(x) a(xi) per sample, with a interpolated at each sample's span (M x 5)."""
        W = self.a_at(np.asarray(xi, dtype=float)).reshape(-1, N, N)       # rows: output i
        return np.einsum("mk,mik->mi", self.features(x), W) * self.y_scale

    def xi_estimate(self, f, x) -> float:
        """Classifier estimate sum_k xi_k rho_k([f; x]) (f physical, scaled like training)."""
        if not self.rho_layers:
            raise BundleError("this bundle has no classifier")
        z = np.concatenate([np.asarray(f) / self.y_scale, (np.asarray(x) - self.x_mean) / self.x_std])
        last = len(self.rho_layers) - 1
        for i, (w, b) in enumerate(self.rho_layers):
            z = z @ w.T + b
            if i < last:
                z = np.tanh(z)
        p = np.exp(z - z.max())
        p /= p.sum()
        return float(p @ self.xi)
