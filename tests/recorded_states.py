"""States the compiled-path tests compare the numpy path at: the paper scenario's start and three far
from trim (low and slow, fast and high, and a hair off the 40 m/s trim)."""

import numpy as np

X0 = np.array([35.0, 0.1968, 0.1729, 0.0, 4990.0])  # the paper scenario's x_n(0)
FAR = [
    np.array([25.0, 0.30, 0.50, 0.30, 4000.0]),
    np.array([60.0, -0.05, -0.20, -0.40, 7000.0]),
    np.array([40.0, 0.1257, 0.1257, 0.0, 5000.0]) + 1e-9,
]
