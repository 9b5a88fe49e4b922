"""Where a learned model has data: the (V, h, alpha, xi) cells its training flights visited.

The envelope is cut into cells of ``CELL`` (airspeed 2.5 m/s, altitude 500 m, alpha 0.03 rad, span
0.2: one training span per cell), aligned on multiples of the cell size. A cell with at least
``MIN_SAMPLES`` training samples is covered. The distance of a flight condition to the data is the
Euclidean norm, in cell sizes, of its distance to the box of the nearest covered cell (0 inside one):
a trim a cell or two (5 m/s, 1000 m, 0.06 rad) away from everything flown is a modest extrapolation of a
smooth network, farther it is a guess; a short campaign's legs leave gaps of a cell between them, and along
the trim line V and alpha move together, so one step in each is already 1.4 cells (with a reach of one, a
1.5 min/span campaign refused the paper's own target, 1.01 cells from its data). :data:`REACH` is where
the vehicle draws the line: a target whose learned trim is
farther than that from the data is refused (:func:`autopilot.learned_trim.learned_trim_level`,
:mod:`autopilot.flyable`), with the nearest covered condition in the reason.

A bundle carries its coverage (``coverage.cells``: (K, 4) integer cell indices as floats,
``coverage.counts``: (K,), ``meta["coverage"]``: the cell size, the threshold and the reach); a bundle
without one (older ones) has no coverage, and nothing is refused on this ground.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TypeGuard

import numpy as np

from .bundle import BundleError

DIMENSIONS = ("airspeed_m_s", "alt_m", "alpha_rad", "xi")
CELL = (2.5, 500.0, 0.03, 0.2)  # m/s, m, rad, -
MIN_SAMPLES = 50  # 0.5 s at 100 Hz: a cell flown through once, not grazed
REACH = 2.0  # cells: farther than this from every covered cell is "outside"
# a cell's centre is (index + OFFSET) * size: airspeed, altitude and alpha cells start at multiples of their
# size, a span cell is centred on a training span (0, 0.2, ... 1)
OFFSET = np.array([0.5, 0.5, 0.5, 0.0])


@dataclass(frozen=True)
class Coverage:
    cells: np.ndarray  # (K, 4) integer indices of the covered cells (floor(value / cell))
    counts: np.ndarray  # (K,) samples in each
    cell: tuple[float, float, float, float] = CELL
    reach: float = REACH
    min_samples: int = MIN_SAMPLES

    @classmethod
    def from_samples(
        cls, x: np.ndarray, xi, cell=CELL, min_samples: int = MIN_SAMPLES, reach: float = REACH
    ) -> Coverage:
        """From states (M, 5) and the span of each (M,) or one span."""
        x = np.asarray(x, dtype=float).reshape(-1, 5)
        xi = np.broadcast_to(np.asarray(xi, dtype=float), (len(x),))
        pts = np.column_stack([x[:, 0], x[:, 4], x[:, 1], xi])
        idx = _index(pts, cell)
        if not len(idx):
            return cls(np.zeros((0, 4)), np.zeros(0), tuple(cell), reach, min_samples)
        cells, counts = np.unique(idx, axis=0, return_counts=True)
        keep = counts >= min_samples
        return cls(cells[keep].astype(float), counts[keep].astype(float), tuple(cell), reach, min_samples)

    @classmethod
    def from_datasets(cls, datasets: list[dict], **kw) -> Coverage:
        """From one dict per span (``x``, and ``xi_actual`` per sample or the held ``xi``)."""
        xs = [d["x"] for d in datasets]
        xis = [np.broadcast_to(np.asarray(d.get("xi_actual", d["xi"]), dtype=float), (len(d["x"]),)) for d in datasets]
        return cls.from_samples(np.vstack(xs), np.concatenate(xis), **kw)

    @classmethod
    def from_bundle(cls, meta: dict, arrays: dict) -> Coverage | None:
        if "coverage.cells" not in arrays:
            return None
        info = meta.get("coverage") if isinstance(meta, dict) else None
        cells, counts = arrays["coverage.cells"], arrays.get("coverage.counts")
        if not isinstance(info, dict) or counts is None:
            raise BundleError("bundle coverage needs coverage.cells, coverage.counts and meta.coverage")
        cell, reach, min_samples = info.get("cell"), info.get("reach"), info.get("min_samples")
        if (
            not isinstance(cell, list)
            or len(cell) != 4
            or not all(_positive(v) for v in cell)
            or not _positive(reach)
            or not (isinstance(min_samples, int) and min_samples >= 1)
        ):
            raise BundleError(
                f"bundle coverage: cell must be 4 positive sizes, reach positive and min_samples a "
                f"positive integer, got {info!r}"
            )
        if (
            cells.ndim != 2
            or cells.shape[1] != 4
            or counts.shape != (len(cells),)
            or np.any(cells != np.round(cells))
            or np.any(np.abs(cells) > 1e6)
        ):
            raise BundleError(f"bundle coverage: cells must be (K, 4) whole numbers with K counts, got {cells.shape}")
        return cls(
            np.asarray(cells, dtype=float),
            np.asarray(counts, dtype=float),
            (float(cell[0]), float(cell[1]), float(cell[2]), float(cell[3])),
            float(reach),
            int(min_samples),
        )

    def to_bundle(self) -> tuple[dict, dict[str, np.ndarray]]:
        """(meta["coverage"], the arrays) for a bundle."""
        meta = {
            "cell": [float(v) for v in self.cell],
            "reach": float(self.reach),
            "min_samples": int(self.min_samples),
            "dimensions": list(DIMENSIONS),
            "units": ["m/s", "m", "rad", "-"],
        }
        return meta, {
            "coverage.cells": np.asarray(self.cells, dtype=float).reshape(-1, 4),
            "coverage.counts": np.asarray(self.counts, dtype=float),
        }

    def distance(
        self, airspeed_m_s: float, alt_m: float, alpha_rad: float, xi: float
    ) -> tuple[float, np.ndarray | None]:
        """(distance in cells to the nearest covered cell's box, that cell's centre (V, h, alpha, xi) or None)."""
        if not len(self.cells):
            return math.inf, None
        p = np.array([airspeed_m_s, alt_m, alpha_rad, xi], dtype=float)
        size = np.asarray(self.cell)
        centres = (self.cells + OFFSET) * size
        gap = np.maximum(np.abs(p - centres) / size - 0.5, 0.0)
        d = np.sqrt((gap**2).sum(axis=1))
        k = int(np.argmin(d))
        return float(d[k]), centres[k]

    def outside(self, airspeed_m_s: float, alt_m: float, alpha_rad: float, xi: float) -> str:
        """ "" when the condition is within reach of the data, else why not (one line)."""
        d, near = self.distance(airspeed_m_s, alt_m, alpha_rad, xi)
        if d <= self.reach:
            return ""
        where = f"V = {airspeed_m_s:.1f} m/s, h = {alt_m:.0f} m, alpha = {alpha_rad:.3f} rad, xi = {xi:.2f}"
        if near is None:
            return f"{where} is outside the learned model's data (the model records no coverage cells)"
        return (
            f"{where} is {d:.1f} cells from the learned model's data (the vehicle flies within {self.reach:g}); "
            f"the nearest flown: V = {near[0]:.1f} m/s, h = {near[1]:.0f} m, alpha = {near[2]:.3f} rad, "
            f"xi = {near[3]:.1f}: fly a campaign there (morph-gcs collect) or use the file's trims (TRIM_SRC 0)"
        )

    def summary(self) -> list[dict]:
        """Per span cell and altitude cell: the airspeed and alpha ranges covered and the samples."""
        size = np.asarray(self.cell)
        out = []
        for xi_i in np.unique(self.cells[:, 3]):
            for h_i in np.unique(self.cells[self.cells[:, 3] == xi_i, 1]):
                m = (self.cells[:, 3] == xi_i) & (self.cells[:, 1] == h_i)
                c = self.cells[m]
                out.append(
                    {
                        "xi": float(xi_i * size[3]),
                        "alt_m": [float(h_i * size[1]), float((h_i + 1) * size[1])],
                        "airspeed_m_s": [float(c[:, 0].min() * size[0]), float((c[:, 0].max() + 1) * size[0])],
                        "alpha_rad": [float(c[:, 2].min() * size[2]), float((c[:, 2].max() + 1) * size[2])],
                        "cells": int(m.sum()),
                        "samples": int(self.counts[m].sum()),
                    }
                )
        return out


def _index(pts: np.ndarray, cell) -> np.ndarray:
    size = np.asarray(cell, dtype=float)
    ok = np.all(np.isfinite(pts), axis=1)
    return np.floor(pts[ok] / size + 0.5 - OFFSET).astype(np.int64)


def _positive(v: object) -> TypeGuard[float]:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0
