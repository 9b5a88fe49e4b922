"""Where the ADP controller extrapolates its Bellman errors: simulated experience.

The extrapolation errors are N virtual aircraft flown through the model by the
current actor: every iteration evaluates the Bellman error at their errors, then
moves each by one Euler step of the model's closed loop, e <- e + h (F(e) + G(e) mu(e))
(F, G and mu are what the Bellman error needed anyway, so the flight is free).
A virtual aircraft is started again after ``EPISODE_ITERATIONS`` steps, or when it
leaves ``RESEED_BOUND`` basis scales or stops being finite, from a new seeded
error. Samples drawn independently in a ball pair angle-of-attack and pitch
errors that no flight produces (a 0.1 rad flight-path error is 4 m/s of climb)
and left the quadratic part of the critic poorly pinned; flown errors keep the
combinations the closed loop visits, down to small errors late in an episode.

Starts come from a table of normal deviates drawn once from the seed, read in
order: lockstep runs repeat exactly.

Pre-convergence schedule (fraction f of the pre-convergence iterations done):

- f < ``NEAR_FRACTION``: errors within ``NEAR_RADIUS`` of the full radius, where the
  dynamics are nearly linear and the higher-order monomials too small to be
  identified: only the quadratic weights learn (their ideal values there are the
  CARE solution), and the errors are drawn independently rather than flown, since
  flights of a poor early actor follow its slow modes and excite little else. A
  zero start also anneals the discount (see :mod:`.adp`);
- up to ``GROW_END``: the radius grows geometrically to the full one and every
  weight learns;
- then: the full radius.

Online, even-numbered virtual aircraft start around the trim (the pre-convergence
radius) and odd-numbered ones around the current error (the online radius).
"""

from __future__ import annotations

import numpy as np

EPISODE_ITERATIONS = 100  # iterations a virtual aircraft flies before it starts again
VIRTUAL_STEP_S = 0.05  # Euler step of the virtual flights (s of model time)
RESEED_BOUND = 4.0  # basis scales: a virtual aircraft beyond this starts again
NEAR_FRACTION = 0.5  # first part of pre-convergence: near the trim, quadratic weights only
NEAR_RADIUS = 0.05  # ... within this fraction of the full radius
GROW_END = 0.8  # the radius has grown to the full one by this fraction
TABLE_ROWS = 1 << 14


class Experience:
    """The virtual aircraft of one learner: their errors, ages and where they start."""

    def __init__(self, n: int, scale, radius_pre: float, radius: float, seed: int):
        self.n = n
        self.scale = np.asarray(scale, dtype=float)
        self.radius_pre, self.radius = radius_pre, radius
        self.table = np.random.default_rng(seed).standard_normal((TABLE_ROWS, len(self.scale)))
        self.row = 0
        self.errors = np.zeros((n, len(self.scale)))
        self.age = (np.arange(n) * EPISODE_ITERATIONS) // n  # staggered, so starts spread out
        self._started = False

    @staticmethod
    def radius_factor(f: float) -> float:
        """Fraction of the full pre-convergence radius at pre-convergence fraction f."""
        if f < NEAR_FRACTION:
            return NEAR_RADIUS
        if f >= GROW_END:
            return 1.0
        return NEAR_RADIUS ** (1.0 - (f - NEAR_FRACTION) / (GROW_END - NEAR_FRACTION))

    def batch(self, e: np.ndarray, f: float | None) -> np.ndarray:
        """Row 0 the current error, then the virtual aircraft's errors (near the trim: errors drawn
        independently). ``f``: the pre-convergence fraction, or None online."""
        if f is not None and f < NEAR_FRACTION:
            return np.vstack([e, self._draw(self.n) * (self.radius_pre * NEAR_RADIUS * self.scale)])
        if not self._started:
            self._start(np.ones(self.n, dtype=bool), e, f)
            self._started = True
        return np.vstack([e, self.errors])

    def advance(self, edot: np.ndarray, e: np.ndarray, f: float | None) -> None:
        """One Euler step of every virtual aircraft with its closed-loop rates (N, n); restarts."""
        if f is not None and f < NEAR_FRACTION:
            return  # the near-trim errors were drawn, not flown
        self.errors = self.errors + VIRTUAL_STEP_S * edot
        self.age += 1
        with np.errstate(invalid="ignore"):
            z = np.abs(self.errors / self.scale).max(axis=1)
        self._start((self.age >= EPISODE_ITERATIONS) | ~np.isfinite(z) | (z > RESEED_BOUND), e, f)

    def snapshot(self) -> tuple:
        """Everything a flight of the virtual aircraft changes (the table is the seed's), for :meth:`restore`."""
        return self.errors.copy(), self.age.copy(), self.row, self._started

    def restore(self, snap: tuple) -> None:
        errors, age, self.row, self._started = snap
        self.errors, self.age = errors.copy(), age.copy()

    def _draw(self, k: int) -> np.ndarray:
        """The next k rows of the table of normal deviates."""
        if self.row + k > TABLE_ROWS:
            self.row = 0
        self.row += k
        return self.table[self.row - k : self.row]

    def _start(self, which: np.ndarray, e: np.ndarray, f: float | None) -> None:
        idx = np.flatnonzero(which)
        if not len(idx):
            return
        Z = self._draw(len(idx))
        if f is not None:
            new = Z * (self.radius_pre * self.radius_factor(f) * self.scale)
        else:
            around_trim = (idx % 2 == 0)[:, None]
            new = np.where(around_trim, Z * (self.radius_pre * self.scale), e + Z * (self.radius * self.scale))
        self.errors[idx] = new
        self.age[idx] = 0
