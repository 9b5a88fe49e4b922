"""What the learner does with flight data, free of any transport (so it can be tested alone).

- ``SpanBuffers``: raw flight-log rows kept per span bin (the nearest span of the
  model's conditions), bounded, optionally appended to CSV files so a restarted
  learner keeps what it had.
- Online adaptation: every ``adapt_every`` new rows, the model's whole span map (the line
  a(xi) = a0 + xi a1 of an affine bundle, the a_k of an interpolated one) and its g residual
  are refitted (ridge least squares towards the current ones) to the most recent
  ``adapt_window`` rows at whatever spans they were flown, each sample predicted at its own
  span (:func:`.evaluate.adapt_span_map`), and that bundle is proposed. The vehicle judges it
  on its own recent flight: the spans actually flown.
- Retraining: DAIML on everything buffered (plus an optional offline dataset),
  on request or when enough new data has come. A retrain keeps the current bundle's
  validation set (an adaptation keeps every array but a).
- Screening (:meth:`Learner.screen`): every candidate passes the vehicle's offline checks
  (:func:`.acceptance.offline_verdict`: coverage, drift at the envelope's trims, the
  current model's validation set) before it is proposed.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from morph_core.airframe import Airframe
from morph_core.errors import MorphError

from ..flightlog import COLUMNS, REQUIRED_COLUMNS, SPECIFIC_FORCE_COLUMNS, FlightRing
from .acceptance import DEFAULT_MARGIN, Check, Envelope, candidate_model, carried_validation, offline_verdict
from .bundle import BundleError, pack_bundle, unpack_bundle
from .dataset import row_inputs, samples_from_flight, span_key
from .evaluate import PRIOR_WEIGHT, adapt_span_map, span_basis, span_coefficients
from .model import LearnedModel

_SPAN = COLUMNS.index("span")
_TIME = COLUMNS.index("time_s")
_REQUIRED = [COLUMNS.index(c) for c in REQUIRED_COLUMNS]
_SF = [COLUMNS.index(c) for c in SPECIFIC_FORCE_COLUMNS]


def _pad_to_columns(rows: np.ndarray) -> np.ndarray:
    """Rows of an older flight log (no specific-force columns, which come last) widened with NaN."""
    if rows.shape[1] == len(REQUIRED_COLUMNS) and list(COLUMNS[: len(REQUIRED_COLUMNS)]) == list(REQUIRED_COLUMNS):
        rows = np.hstack([rows, np.full((len(rows), len(SPECIFIC_FORCE_COLUMNS)), np.nan)])
    return rows


def flight_rows(cols: dict[str, np.ndarray]) -> np.ndarray:
    """A flight batch's columns as rows in COLUMNS order, rows lacking a required value dropped; missing
    specific-force columns (an older autopilot) are NaN."""
    n = len(np.asarray(cols["time_s"]))
    rows = np.column_stack(
        [
            np.asarray(cols[c], dtype=float).reshape(n) if c in cols or c in REQUIRED_COLUMNS else np.full(n, np.nan)
            for c in COLUMNS
        ]
    )
    return rows[np.all(np.isfinite(rows[:, _REQUIRED]), axis=1)]


def rows_as_columns(rows: np.ndarray) -> dict[str, np.ndarray]:
    """Rows in time order as flight-log columns; the specific-force columns are left out unless every row
    has them (then the derivative measures every row)."""
    rows = rows[np.argsort(rows[:, _TIME], kind="stable")]
    with_sf = bool(np.all(np.isfinite(rows[:, _SF])))
    return {c: rows[:, i] for i, c in enumerate(COLUMNS) if with_sf or c not in SPECIFIC_FORCE_COLUMNS}


class SpanBuffers:
    """Flight rows per span bin, each bin capped at ``capacity`` rows (oldest dropped)."""

    def __init__(self, bins: np.ndarray, capacity: int = 60_000, directory: Path | None = None):
        self.bins = np.asarray(bins, dtype=float)
        self.capacity = capacity
        self.directory = directory
        self._rings = [FlightRing(capacity) for _ in self.bins]
        self.received = np.zeros(len(self.bins), dtype=int)  # rows ever received per bin
        if directory is not None:
            directory.mkdir(parents=True, exist_ok=True)
            self._load()

    def _path(self, k: int) -> Path:
        assert self.directory is not None  # callers write files only with a directory
        return self.directory / f"flight_{span_key(float(self.bins[k]))}.csv"

    def _load(self) -> None:
        for k in range(len(self.bins)):
            path = self._path(k)
            if path.exists() and path.stat().st_size:
                rows = _pad_to_columns(np.loadtxt(path, delimiter=",", ndmin=2))
                rows = (
                    rows[np.all(np.isfinite(rows[:, _REQUIRED]), axis=1)] if rows.shape[1] == len(COLUMNS) else rows[:0]
                )
                self._rings[k].extend(rows)
                self.received[k] = len(rows)

    def bin_of(self, span) -> np.ndarray:
        return np.abs(np.asarray(span)[:, None] - self.bins[None, :]).argmin(axis=1)

    def add(self, cols: dict[str, np.ndarray]) -> np.ndarray:
        """Append a batch; returns how many rows went to each bin.

        A batch without the specific-force columns (an older autopilot) is kept with NaN there.
        """
        return self.add_rows(flight_rows(cols))

    def add_rows(self, rows: np.ndarray) -> np.ndarray:
        """:meth:`add` for rows in COLUMNS order (:func:`flight_rows`)."""
        counts = np.zeros(len(self.bins), dtype=int)
        if not len(rows):
            return counts
        which = self.bin_of(rows[:, _SPAN])
        for k in np.unique(which):
            part = rows[which == k]
            self._rings[k].extend(part)
            self.received[k] += len(part)
            counts[k] = len(part)
            if self.directory is not None:
                with self._path(k).open("a") as fh:
                    np.savetxt(fh, part, delimiter=",", fmt="%.17g")
        return counts

    def rows(self, k: int) -> np.ndarray:
        return self._rings[k].rows()

    def columns(self, k: int, last: int | None = None, near: float | None = None) -> dict[str, np.ndarray]:
        """Bin k's rows in time order as flight-log columns; optionally only the last ``last``
        rows and only those within ``near`` of the bin's span (:func:`rows_as_columns`)."""
        rows = self._rings[k].rows()
        if last is not None:
            rows = rows[-last:]
        if near is not None:
            rows = rows[np.abs(rows[:, _SPAN] - self.bins[k]) <= near]
        return rows_as_columns(rows)

    def counts(self) -> dict[str, int]:
        return {span_key(float(x)): len(r) for x, r in zip(self.bins, self._rings)}


@dataclass
class LearnerConfig:
    adapt_every: int = 1000  # new rows (any span) before the span map is re-adapted (10 s at 100 Hz)
    adapt_window: int = 6000  # the most recent rows used for the fit (60 s: what the vehicle judges on)
    adapt_min_samples: int = 300  # usable samples (after differentiation) needed for a fit
    span_tolerance: float = 0.05  # a retrain's span sets take the rows within this of their span
    retrain_every: int = 30_000  # new rows (all bins) before a retrain starts by itself (0: only on request)
    retrain_min_samples: int = 1000  # usable samples a bin needs to take part in a retrain
    iterations: int | None = None  # meta-iterations of a retrain (None: the preset's)
    classifier_iterations: int = 2000
    adapt_ridge: float = PRIOR_WEIGHT  # pull towards the current span map and g residual (normalized units)
    margin: float = DEFAULT_MARGIN  # how much worse than the current model on its validation set (MDL_MARGIN)


def with_span_map(
    meta: dict, arrays: dict, model: LearnedModel, theta: np.ndarray, c: np.ndarray, info: dict, key: bytes | None
) -> bytes:
    """A bundle equal to (meta, arrays) but with the span map's coefficients ``theta`` (:func:`.evaluate.span_basis`)
    and, for a model that learns one, the g residual ``c``. The a_k become a(xi_k) of the new map, so the
    bundle's own map (a line through points on a line, or the points themselves) flies exactly ``theta``."""
    arrays = dict(arrays)
    arrays["a"] = span_basis(model, model.xi) @ theta
    if model.learns_g:
        arrays["g.residual"] = np.asarray(c, dtype=float)
    return pack_bundle({**meta, "update": info}, arrays, key)


class Learner:
    """Turns flight batches into proposed bundles. ``base`` is the model the vehicle flies."""

    def __init__(
        self,
        airframe: Airframe,
        base: tuple[dict, dict, str],
        config: LearnerConfig | None = None,
        key: bytes | None = None,
        buffer_dir: Path | None = None,
        offline: list[dict] | None = None,
    ):
        config = config if config is not None else LearnerConfig()  # a fresh one each: it is mutable
        self.airframe, self.config, self.key = airframe, config, key
        self.offline = offline or []
        self.set_base(*base)
        self.buffers = SpanBuffers(self.model.xi, directory=buffer_dir)
        self.recent = FlightRing(config.adapt_window)  # the last rows at any span: what adapts
        self._since_adapt = 0
        self.since_retrain = 0
        self.batches = 0
        self.adaptations = 0
        self.retrains = 0
        self.withheld = 0  # candidates the vehicle would refuse: never proposed
        self.last_withheld = ""
        self.last_adaptation: dict | None = None
        self.envelope = Envelope(airframe)

    def set_base(self, meta: dict, arrays: dict, digest: str) -> None:
        self.meta, self.arrays = meta, arrays
        self.model = LearnedModel(meta, arrays, digest)

    def add_batch(self, cols: dict[str, np.ndarray]) -> list[bytes]:
        """Buffer one batch; return the bundles (if any) an online adaptation proposes."""
        rows = flight_rows(cols)
        counts = self.buffers.add_rows(rows)
        self.recent.extend(rows)
        self.batches += 1
        self._since_adapt += len(rows)
        self.since_retrain += int(counts.sum())
        if self._since_adapt < self.config.adapt_every:
            return []
        self._since_adapt = 0
        blob = self.adapt()
        return [] if blob is None else [blob]

    def adapt(self) -> bytes | None:
        """The span map and g residual refitted to the recent rows (module docstring), as a bundle; None when
        they hold too few usable samples."""
        cfg = self.config
        if len(self.recent) < cfg.adapt_min_samples:
            return None
        try:
            s = samples_from_flight(rows_as_columns(self.recent.rows()), self.airframe)
        except MorphError:
            return None
        n = len(s["t"])
        if n < cfg.adapt_min_samples:
            return None
        theta, c = adapt_span_map(self.model, s["x"], s["y"], s["xi"], row_inputs(s), self.airframe, cfg.adapt_ridge)
        if not (np.all(np.isfinite(theta)) and np.all(np.isfinite(c))):
            return None
        spans = [float(s["xi"].min()), float(s["xi"].max())]
        info = {
            "kind": "online adaptation",
            "span_map": self.model.span_map,
            "spans": spans,
            "samples": n,
            "parent": self.model.digest,
            "flight_time_s": [float(s["t"].min()), float(s["t"].max())],
            "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
        }
        self.adaptations += 1
        self.last_adaptation = {
            "spans": spans,
            "samples": n,
            "change": float(np.linalg.norm(theta - span_coefficients(self.model))),
            "g_residual": [float(v) for v in c],
        }
        return with_span_map(self.meta, self.arrays, self.model, theta, c, info, self.key)

    def screen(self, blob: bytes, in_flight: bool = False) -> Check:
        """Whether the vehicle flying ``self.model`` would take ``blob`` on the checks that need no flight
        (``in_flight``: an online adaptation, which the vehicle judges on its recent flight); a refusal is
        counted (``withheld``) with its reason."""
        try:
            meta, arrays, digest = unpack_bundle(blob, self.key)
            verdict = offline_verdict(
                candidate_model(meta, arrays, digest),
                self.model,
                self.envelope,
                self.config.margin,
                flight_judged=in_flight,
            )
        except BundleError as exc:
            verdict = Check(str(exc))
        if not verdict.passed:
            self.withheld += 1
            self.last_withheld = verdict.reason
        return verdict

    def retrain_due(self) -> bool:
        return self.config.retrain_every > 0 and self.since_retrain >= self.config.retrain_every

    def training_sets(self) -> list[dict]:
        """One dataset per span: buffered flight samples plus the offline dataset's, if any."""
        sets: dict[float, list[dict]] = {}
        for d in self.offline:
            sets.setdefault(round(float(d["xi"]), 6), []).append({k: d[k] for k in ("t", "x", "y")})
        for k, xi in enumerate(self.buffers.bins):
            cols = self.buffers.columns(k, near=self.config.span_tolerance)
            if len(cols["time_s"]) < self.config.retrain_min_samples:
                continue
            try:
                s = samples_from_flight(cols, self.airframe)
            except MorphError:
                continue
            if len(s["t"]) >= self.config.retrain_min_samples:
                sets.setdefault(round(float(xi), 6), []).append({k2: s[k2] for k2 in ("t", "x", "y")})
        out = []
        for xi, parts in sorted(sets.items()):
            out.append({"xi": xi, **{k: np.concatenate([p[k] for p in parts]) for k in ("t", "x", "y")}})
        return out

    def retrain(self, iterations: int | None = None, progress=None, sets: list[dict] | None = None) -> bytes:
        """DAIML on the buffered data, or on ``sets`` (a fleet's pooled data); runs for minutes at full
        size: call it off the bus threads."""
        from .daiml import ALL_ROWS, DaimlConfig, export_arrays, train_daiml  # torch only when retraining

        self.since_retrain = 0  # counted from this attempt, so a failing one is not retried at once
        sets = self.training_sets() if sets is None else sets
        if len(sets) < 2:
            raise MorphError(f"retraining needs data at two spans at least, have {len(sets)}")
        # the layout of the model being flown: a retrain never changes what is learned
        rows, p = tuple(self.model.learned_rows), self.model.p
        preset = "paper" if rows == ALL_ROWS and p == 5 else "dynamic"
        its = iterations or self.config.iterations
        cfg = DaimlConfig.preset(
            preset,
            rows=rows,
            features=p,
            classifier_iterations=self.config.classifier_iterations,
            **({"iterations": its} if its else {}),
        )
        result = train_daiml(sets, cfg, progress=progress)
        meta, arrays = export_arrays(result, span_map="affine" if cfg.span_structure == "affine" else "interpolate")
        arrays.update(carried_validation(self.arrays))  # judged on the same held-out data as its parent
        if "validation" in self.meta:
            meta["validation"] = self.meta["validation"]
        meta.update(
            {
                "version": 1,
                "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
                "update": {
                    "kind": "retrain",
                    "parent": self.model.digest,
                    "samples": {f"{d['xi']:g}": int(len(d["t"])) for d in sets},
                },
            }
        )
        self.retrains += 1
        return pack_bundle(meta, arrays, self.key)

    def status(self) -> dict:
        return {
            "model": self.model.digest,
            "batches": self.batches,
            "buffered": self.buffers.counts(),
            "received": {span_key(float(x)): int(n) for x, n in zip(self.buffers.bins, self.buffers.received)},
            "adaptations": self.adaptations,
            "retrains": self.retrains,
            "withheld": self.withheld,
            "last_withheld": self.last_withheld,
            "since_retrain": self.since_retrain,
            "last_adaptation": self.last_adaptation,
        }
