"""tanh for compiled loops, vectorized: the network's activations are most of the SDC model's work.

numba's ``np.tanh``/``math.tanh`` call the C library once per element (about 17 ns
here); the SDC factorization evaluates 800 of them per control step (5 points x 160 units),
which made tanh alone 14 us of a 24 us kernel. This one is written so that LLVM turns the
loop into AVX2 code (both branches computed, then selected; the power of two built from its
bits in a first pass): 800 in about 2.5 us.

Accuracy (measured by ``tests/test_kernels.py`` against ``math.tanh`` on 10^6 points over
[-40, 40] and the special values): at most 2 ulp, as numpy's own SIMD tanh (which the numpy
path uses) differs from the C library's by up to 3 ulp. NaN stays NaN, +-inf gives +-1,
-0.0 stays -0.0.

Method: |x| < 0.625: x + x^3 P(x^2) / Q(x^2), the rational approximation of the Cephes
library (relative error 2.5e-16 there); otherwise 1 - 2 / (e^(2|x|) + 1) with the sign of x,
e^y = 2^n e^r, n = round(y / ln 2), r = y - n ln 2 (two-part ln 2), e^r by the Cephes Pade
form 1 + 2 r P(r^2) / (Q(r^2) - r P(r^2)); 2|x| is capped at 40, where tanh is 1 in double.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# |x| < 0.625
_P0, _P1, _P2 = -9.64399179425052238628e-1, -9.92877231001918586564e1, -1.61468768441708447952e3
_Q0, _Q1, _Q2 = 1.12811678491632931402e2, 2.23548839060100448583e3, 4.84406305325125486048e3
# e^r, |r| <= ln 2 / 2
_EP0, _EP1, _EP2 = 1.26177193074810590878e-4, 3.02994407707441961300e-2, 9.99999999999999999910e-1
_EQ0, _EQ1, _EQ2, _EQ3 = (
    3.00198505138664455042e-6,
    2.52448340349684104192e-3,
    2.27265548208155028766e-1,
    2.00000000000000000009e0,
)
_LOG2E = 1.4426950408889634073599
_LN2_HI = 6.93145751953125e-1
_LN2_LO = 1.42860682030941723212e-6
_SMALL = 0.625
_CAP = 40.0


@njit(cache=True, error_model="numpy")  # no zero-division checks: they stop the vectorizer
def tanh_inplace(v, scratch):
    """v <- tanh(v) for a contiguous 1-D float64 array; ``scratch``: an int64 array at least as long."""
    n = v.size
    for i in range(n):  # pass 1: the bits of 2^round(2|x| / ln 2)
        y = 2.0 * abs(v[i])
        y = y if y < _CAP else _CAP
        scratch[i] = (np.int64(math.floor(y * _LOG2E + 0.5)) + 1023) << 52
    pow2 = scratch[:n].view(np.float64)
    for i in range(n):
        x = v[i]
        a = abs(x)
        z = x * x
        small = x + x * z * ((_P0 * z + _P1) * z + _P2) / (((z + _Q0) * z + _Q1) * z + _Q2)
        y = 2.0 * a
        y = y if y < _CAP else _CAP
        k = math.floor(y * _LOG2E + 0.5)
        r = y - k * _LN2_HI - k * _LN2_LO
        rr = r * r
        px = r * ((_EP0 * rr + _EP1) * rr + _EP2)
        e = (1.0 + 2.0 * px / ((((_EQ0 * rr + _EQ1) * rr + _EQ2) * rr + _EQ3) - px)) * pow2[i]
        big = math.copysign(1.0 - 2.0 / (e + 1.0), x)
        v[i] = big if a >= _SMALL else math.copysign(small, x)  # NaN: the small branch, NaN; -0.0 kept
