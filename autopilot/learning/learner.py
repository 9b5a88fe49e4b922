"""What the learner does with flight data, free of any transport (so it can be tested alone).

- ``SpanBuffers``: raw flight-log rows kept per span bin (the nearest span of the
  model's conditions), bounded, optionally appended to CSV files so a restarted
  learner keeps what it had.
- Online adaptation: when a bin has enough new samples, a is refitted (ridge
  least squares, microseconds per sample) on its most recent window, and a
  bundle with that span's a_k replaced is proposed.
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
from .dataset import samples_from_flight, span_key
from .evaluate import adapt_a
from .model import LearnedModel

_SPAN = COLUMNS.index("span")
_TIME = COLUMNS.index("time_s")
_REQUIRED = [COLUMNS.index(c) for c in REQUIRED_COLUMNS]
_SF = [COLUMNS.index(c) for c in SPECIFIC_FORCE_COLUMNS]


def _pad_to_columns(rows: np.ndarray) -> np.ndarray:
    """Rows of an older flight log (no specific-force columns, which come last) widened with NaN."""
    if rows.shape[1] == len(REQUIRED_COLUMNS) and list(COLUMNS[:len(REQUIRED_COLUMNS)]) == list(REQUIRED_COLUMNS):
        rows = np.hstack([rows, np.full((len(rows), len(SPECIFIC_FORCE_COLUMNS)), np.nan)])
    return rows


class SpanBuffers:
    """Flight rows per span bin, each bin capped at ``capacity`` rows (oldest dropped)."""

    def __init__(self, bins: np.ndarray, capacity: int = 60_000, directory: Path | None = None):
        self.bins = np.asarray(bins, dtype=float)
        self.capacity = capacity
        self.directory = directory
        self._rings = [FlightRing(capacity) for _ in self.bins]
        self.received = np.zeros(len(self.bins), dtype=int)     # rows ever received per bin
        if directory is not None:
            directory.mkdir(parents=True, exist_ok=True)
            self._load()

    def _path(self, k: int) -> Path:
        return self.directory / f"flight_{span_key(float(self.bins[k]))}.csv"

    def _load(self) -> None:
        for k in range(len(self.bins)):
            path = self._path(k)
            if path.exists() and path.stat().st_size:
                rows = _pad_to_columns(np.loadtxt(path, delimiter=",", ndmin=2))
                rows = rows[np.all(np.isfinite(rows[:, _REQUIRED]), axis=1)] if rows.shape[1] == len(COLUMNS) \
                    else rows[:0]
                self._rings[k].extend(rows)
                self.received[k] = len(rows)

    def bin_of(self, span) -> np.ndarray:
        return np.abs(np.asarray(span)[:, None] - self.bins[None, :]).argmin(axis=1)

    def add(self, cols: dict[str, np.ndarray]) -> np.ndarray:
        """Append a batch; returns how many rows went to each bin.

        A batch without the specific-force columns (an older autopilot) is kept with NaN there.
        """
        n = len(np.asarray(cols["time_s"]))
        rows = np.column_stack([np.asarray(cols[c], dtype=float).reshape(n) if c in cols or c in REQUIRED_COLUMNS
                                else np.full(n, np.nan) for c in COLUMNS])
        rows = rows[np.all(np.isfinite(rows[:, _REQUIRED]), axis=1)]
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
        rows and only those within ``near`` of the bin's span. The specific-force columns are
        left out unless every selected row has them (then the derivative measures every row)."""
        rows = self._rings[k].rows()
        if last is not None:
            rows = rows[-last:]
        if near is not None:
            rows = rows[np.abs(rows[:, _SPAN] - self.bins[k]) <= near]
        rows = rows[np.argsort(rows[:, _TIME], kind="stable")]
        with_sf = bool(np.all(np.isfinite(rows[:, _SF])))
        return {c: rows[:, i] for i, c in enumerate(COLUMNS) if with_sf or c not in SPECIFIC_FORCE_COLUMNS}

    def counts(self) -> dict[str, int]:
        return {span_key(float(x)): len(r) for x, r in zip(self.bins, self._rings)}


@dataclass
class LearnerConfig:
    adapt_every: int = 1000          # new rows in a bin before it is re-adapted (10 s at 100 Hz)
    adapt_window: int = 3000         # the most recent rows used for the fit
    adapt_min_samples: int = 300     # usable samples (after differentiation) needed for a fit
    span_tolerance: float = 0.05     # rows farther than this from the bin's span are not used to adapt it
    retrain_every: int = 30_000      # new rows (all bins) before a retrain starts by itself (0: only on request)
    retrain_min_samples: int = 1000  # usable samples a bin needs to take part in a retrain
    iterations: int | None = None    # meta-iterations of a retrain (None: the preset's)
    classifier_iterations: int = 2000
    adapt_ridge: float = 0.1         # weight of the pull towards the bin's current a_k (normalized units)
    margin: float = DEFAULT_MARGIN   # how much worse than the current model on its validation set (MDL_MARGIN)


def with_a(meta: dict, arrays: dict, k: int, a_k: np.ndarray, info: dict, key: bytes | None) -> bytes:
    """A bundle equal to (meta, arrays) but with condition k's a replaced.

    The span map becomes "interpolate", so the adapted a_k is what flies at its span (a line
    refitted through it would move it, and every other span's a with it).
    """
    arrays = dict(arrays)
    a = np.array(arrays["a"], dtype=float)
    a[k] = a_k
    arrays["a"] = a
    meta = dict(meta)
    if isinstance(meta.get("layout"), dict):
        meta["layout"] = {**meta["layout"], "span_map": "interpolate"}
    return pack_bundle({**meta, "update": info}, arrays, key)


class Learner:
    """Turns flight batches into proposed bundles. ``base`` is the model the vehicle flies."""

    def __init__(self, airframe: Airframe, base: tuple[dict, dict, str], config: LearnerConfig = LearnerConfig(),
                 key: bytes | None = None, buffer_dir: Path | None = None, offline: list[dict] | None = None):
        self.airframe, self.config, self.key = airframe, config, key
        self.offline = offline or []
        self.set_base(*base)
        self.buffers = SpanBuffers(self.model.xi, directory=buffer_dir)
        self._since_adapt = np.zeros(len(self.model.xi), dtype=int)
        self.since_retrain = 0
        self.batches = 0
        self.adaptations = 0
        self.retrains = 0
        self.withheld = 0                # candidates the vehicle would refuse: never proposed
        self.last_withheld = ""
        self.last_adaptation: dict | None = None
        self.envelope = Envelope(airframe)

    def set_base(self, meta: dict, arrays: dict, digest: str) -> None:
        self.meta, self.arrays = meta, arrays
        self.model = LearnedModel(meta, arrays, digest)

    def add_batch(self, cols: dict[str, np.ndarray]) -> list[bytes]:
        """Buffer one batch; return the bundles (if any) an online adaptation proposes."""
        counts = self.buffers.add(cols)
        self.batches += 1
        self._since_adapt += counts
        self.since_retrain += int(counts.sum())
        proposals = []
        for k in np.flatnonzero(self._since_adapt >= self.config.adapt_every):
            self._since_adapt[k] = 0
            blob = self.adapt(int(k))
            if blob is not None:
                proposals.append(blob)
        return proposals

    def adapt(self, k: int) -> bytes | None:
        cfg = self.config
        cols = self.buffers.columns(k, last=cfg.adapt_window, near=cfg.span_tolerance)
        if len(cols["time_s"]) < cfg.adapt_min_samples:
            return None
        try:
            s = samples_from_flight(cols, self.airframe)
        except MorphError:
            return None
        n = len(s["t"])
        if n < cfg.adapt_min_samples:
            return None
        # pulled towards this span's current a_k: steady flight pins down only some directions of a
        a_k = adapt_a(self.model, s["x"], s["y"], prior=self.model.a[k], weight=cfg.adapt_ridge)
        if not np.all(np.isfinite(a_k)):
            return None
        xi = float(self.model.xi[k])
        info = {"kind": "online adaptation", "xi": xi, "samples": n, "parent": self.model.digest,
                "flight_time_s": [float(s["t"][0]), float(s["t"][-1])], "created": time.strftime("%Y-%m-%dT%H:%M:%S")}
        self.adaptations += 1
        self.last_adaptation = {"xi": xi, "samples": n, "change": float(np.linalg.norm(a_k - self.model.a[k]))}
        return with_a(self.meta, self.arrays, k, a_k, info, self.key)

    def screen(self, blob: bytes) -> Check:
        """Whether the vehicle flying ``self.model`` would take ``blob`` on the checks that need no flight;
        a refusal is counted (``withheld``) with its reason."""
        try:
            meta, arrays, digest = unpack_bundle(blob, self.key)
            verdict = offline_verdict(candidate_model(meta, arrays, digest), self.model, self.envelope,
                                      self.config.margin)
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
        from .daiml import ALL_ROWS, DaimlConfig, export_arrays, train_daiml   # torch only when retraining

        self.since_retrain = 0          # counted from this attempt, so a failing one is not retried at once
        sets = self.training_sets() if sets is None else sets
        if len(sets) < 2:
            raise MorphError(f"retraining needs data at two spans at least, have {len(sets)}")
        # the layout of the model being flown: a retrain never changes what is learned
        rows, p = tuple(self.model.learned_rows), self.model.p
        preset = "paper" if rows == ALL_ROWS and p == 5 else "dynamic"
        its = iterations or self.config.iterations
        cfg = DaimlConfig.preset(preset, rows=rows, features=p, classifier_iterations=self.config.classifier_iterations,
                                 **({"iterations": its} if its else {}))
        result = train_daiml(sets, cfg, progress=progress)
        meta, arrays = export_arrays(result, span_map="affine" if cfg.span_structure == "affine" else "interpolate")
        arrays.update(carried_validation(self.arrays))      # judged on the same held-out data as its parent
        if "validation" in self.meta:
            meta["validation"] = self.meta["validation"]
        meta.update({"version": 1, "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
                     "update": {"kind": "retrain", "parent": self.model.digest,
                                "samples": {f"{d['xi']:g}": int(len(d["t"])) for d in sets}}})
        self.retrains += 1
        return pack_bundle(meta, arrays, self.key)

    def status(self) -> dict:
        return {"model": self.model.digest, "batches": self.batches, "buffered": self.buffers.counts(),
                "received": {span_key(float(x)): int(n) for x, n in zip(self.buffers.bins, self.buffers.received)},
                "adaptations": self.adaptations, "retrains": self.retrains,
                "withheld": self.withheld, "last_withheld": self.last_withheld,
                "since_retrain": self.since_retrain, "last_adaptation": self.last_adaptation}

