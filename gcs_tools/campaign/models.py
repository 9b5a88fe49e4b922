"""Learned models for the variant airframes of a campaign: learned once per variant and campaign seed, cached.

A variant airframe (anything but the nominal one) is an aircraft the autopilot's file does not describe:
its model-based controllers fly a model learned from that plant, by the unknown-aircraft benchmark's
machinery (:func:`gcs_tools.bench.unknown.learn_model`: a short data campaign through the SITL, then
DAIML). The cache key is the variant's airframe file, the campaign seed and the learning sizes, so a
rerun, or another campaign with the same settings and cache, reuses the model. The learning job gets the
airframe file's text and returns the bundle's bytes, so it runs on any worker, a Ray node included; the
driver alone writes the cache (atomically).

The reference a learned model is judged against (``--model truth``): a bundle of the same layout and
training, fitted not to flight data but to the variant's own equations of motion (its airframe file,
the plant's) sampled without noise over the data campaign's envelope (:func:`truth_model`). It is the
learned model with perfect, complete data: what the controllers would fly if learning were exact, as far
as the bundle's feature network can hold the aircraft (its held-out error is in the job's report).
"""

from __future__ import annotations

import hashlib
import json
import re
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

from morph_core.atomic import write_atomic

from ..bench.unknown_defaults import ITERATIONS, MINUTES_PER_SPAN, POLISH

#: what a variant's model is taught from: its flights ("learned") or its own equations ("truth")
MODEL_SOURCES = ("learned", "truth")
TRUTH_SAMPLES_PER_SPAN = 8000  # about 50 per covered (V, h, alpha) cell: the coverage map's threshold
# the spread of the truth samples about the variant's level trims (states and inputs), about what the
# campaign's excitation and the suite's manoeuvres reach: alpha, flight path, pitch rate, elevator, throttle
TRUTH_SPREAD = {"alpha_rad": 0.02, "gamma_rad": 0.04, "q_rad_s": 0.03, "elevator_rad": 0.02, "throttle_pct": 5.0}
TRUTH_SPEED_BELOW_M_S = 3.0  # the samples' airspeeds start this far below the plan's slowest leg


@dataclass(frozen=True)
class Learning:
    """How much a variant model is taught: the unknown-aircraft benchmark's sizes by default."""

    minutes_per_span: float = MINUTES_PER_SPAN
    iterations: int = ITERATIONS
    polish: int = POLISH


@dataclass(frozen=True)
class ModelJob:
    """One model to learn: the variant's name, its airframe file's text, the campaign seed, the sizes."""

    airframe: str
    airframe_toml: str
    campaign_seed: int
    learning: Learning
    source: str = "learned"  # MODEL_SOURCES

    def key(self) -> str:
        what = {
            "airframe_sha256": hashlib.sha256(self.airframe_toml.encode()).hexdigest(),
            "campaign_seed": self.campaign_seed,
            **asdict(self.learning),
        }
        if self.source != "learned":  # a learned model's key is the one it had before truth models existed
            what["source"] = self.source
        digest = hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()[:16]
        stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", self.airframe)[:40]
        tag = "" if self.source == "learned" else f"-{self.source}"
        return f"{stem}{tag}-seed{self.campaign_seed}-{digest}"


def learn(job: ModelJob) -> dict:
    """In a worker: learn the model; returns the bundle's bytes and the learning report."""
    from morph_core.airframe import load_airframe

    from ..bench.unknown import learn_model

    with tempfile.TemporaryDirectory(prefix="morph-campaign-learn-") as tmp_name:
        tmp = Path(tmp_name)
        plant_file = tmp / "airframe.toml"
        plant_file.write_text(job.airframe_toml)
        # the data campaign's seed: one per (variant, campaign seed), so variants do not share excitation;
        # below 10 000, as collect() flies span k with EXC_SEED = 100 seed + k, at most 1 000 000
        seed = int.from_bytes(hashlib.sha256(job.key().encode()).digest()[:4], "little") % 10_000
        if job.source == "truth":
            bundle, report = truth_model(load_airframe(plant_file), tmp, seed, job.learning)
        else:
            bundle, report = learn_model(
                plant_file,
                load_airframe(plant_file),
                tmp,
                seed,
                job.learning.minutes_per_span,
                job.learning.iterations,
                job.learning.polish,
            )
        return {"bundle": bundle.read_bytes(), "report": {**report, "data_seed": seed}}


def truth_samples(airframe, xi: float, n: int, rng) -> dict | None:
    """``n`` samples of ``airframe``'s own equations at span ``xi`` over the data campaign plan's envelope
    (its bands' altitudes by their shares, airspeeds from a little below its slowest leg to its fastest),
    states and inputs spread about the airframe's level trims (:data:`TRUTH_SPREAD`); y = x' - g(x) u with
    the autopilot's file's g, as the flight data have it. None where the airframe trims nowhere."""
    import numpy as np

    from autopilot import DEFAULT_AIRFRAME, data_path
    from morph_core.airframe import load_airframe
    from morph_core.errors import TrimError
    from morph_core.longitudinal import control_matrix, derivatives
    from morph_core.trim import trim_level

    from ..learning.plan import load_plan

    plan = load_plan()
    design = load_airframe(data_path(DEFAULT_AIRFRAME))
    speeds = np.arange(plan.airspeed_min_m_s - TRUTH_SPEED_BELOW_M_S, plan.airspeed_max_m_s + 1e-9, 1.0)
    grid = []  # (share of a band's point, trim) over a 1 m/s x 100 m grid of each band
    for band in plan.bands:
        alts = np.arange(band.alt_min_m, band.alt_max_m + 1e-9, 100.0)
        trims = []
        for v in speeds:
            for h in alts:
                try:
                    trims.append(trim_level(airframe, float(v), float(h), xi))
                except TrimError:
                    continue
        grid += [(band.share / len(trims), t) for t in trims]
    if not grid:
        return None
    weight = np.array([w for w, _ in grid])
    pick = rng.choice(len(grid), size=n, p=weight / weight.sum())
    trim = np.array([[*grid[i][1].state, grid[i][1].elevator_rad, grid[i][1].throttle_pct] for i in pick])
    s = TRUTH_SPREAD
    alpha = trim[:, 1] + rng.normal(0.0, s["alpha_rad"], n)
    x = np.column_stack(
        [
            trim[:, 0] + rng.uniform(-0.5, 0.5, n),
            alpha,
            alpha + rng.normal(0.0, s["gamma_rad"], n),  # theta: the flight path angle's spread
            rng.normal(0.0, s["q_rad_s"], n),
            trim[:, 4] + rng.uniform(-50.0, 50.0, n),
        ]
    )
    u = np.column_stack(
        [
            trim[:, 5] + rng.normal(0.0, s["elevator_rad"], n),
            np.clip(trim[:, 6] + rng.normal(0.0, s["throttle_pct"], n), 0.0, 100.0),
        ]
    )
    xdot = np.column_stack(derivatives(airframe, tuple(x.T), u[:, 0], u[:, 1], xi, lib=np))
    g = control_matrix(design, tuple(x.T), lib=np)
    gu = np.column_stack([np.broadcast_to(row[0] * u[:, 0] + row[1] * u[:, 1], (n,)) for row in g])
    return {
        "t": np.arange(n) * 0.01,  # one "sortie" of independent samples: held-out blocks are a random quarter
        "x": x,
        "u": u,
        "xi": np.full(n, float(xi)),
        # rounded to float32: against exact values the floor (the truth scored on its own samples) would be
        # zero on a row the variant shares with the file, and the model/floor ratio of the report infinite,
        # which a bundle's strict-JSON metrics refuse; 1e-7 relative, far below any model's error
        "xdot": xdot.astype(np.float32).astype(float),
        "y": (xdot - gu).astype(np.float32).astype(float),
    }


def truth_model(airframe, workdir: Path, seed: int, learning: Learning) -> tuple[Path, dict]:
    """The bundle of ``airframe``'s own equations (module docstring): DAIML on :func:`truth_samples` at the
    data campaign's spans, with the learned models' iterations. Returns the bundle's path and what it took
    (the held-out nRMSE is against exact derivatives: the fit's own error to the truth)."""
    import time

    import numpy as np

    from autopilot.learning.daiml import DaimlConfig
    from autopilot.learning.dataset import save_span

    from ..learning.collect import DEFAULT_SPANS
    from ..learning.train import train

    t0 = time.monotonic()
    rng = np.random.default_rng(seed)
    data = workdir / "truth-data"
    samples = 0
    for xi in DEFAULT_SPANS:
        d = truth_samples(airframe, xi, TRUTH_SAMPLES_PER_SPAN, rng)
        if d is None:
            continue
        save_span(data, float(xi), d, {"source": "the airframe's own equations (truth model)"}, "derivative")
        samples += len(d["t"])
    out: dict = {"source": "truth", "collect_wall_s": time.monotonic() - t0, "samples": samples}
    t0 = time.monotonic()
    bundle = workdir / "model.morph"
    cfg = DaimlConfig(iterations=learning.iterations, polish_iterations=learning.polish, classifier_iterations=0)
    # the floor is left on the autopilot's file: against exact derivatives the true-g floor is zero, and a
    # ratio to it infinite (a bundle's metrics are strict JSON); the held-out error is itself the error to truth
    report = train(data, bundle, cfg, log=lambda s: None, reference=False)
    out["train_wall_s"] = time.monotonic() - t0
    out["model"] = {
        "held_out_nrmse_to_truth": report["held_out"]["summary"]["adapted"],
        "g_residual": report.get("g_residual"),
        "coverage": report.get("coverage"),
    }
    return bundle, out


class ModelCache:
    """``root/<key>.morph`` with ``root/<key>.json`` beside it (the job and its report, and the bundle's
    SHA-256, written last: a bundle without it, or with another digest, is learned again)."""

    def __init__(self, root: Path):
        self.root = Path(root)

    def path(self, job: ModelJob) -> Path:
        return self.root / f"{job.key()}.morph"

    def get(self, job: ModelJob) -> Path | None:
        bundle, meta = self.path(job), self.root / f"{job.key()}.json"
        try:
            info = json.loads(meta.read_text())
            digest = hashlib.sha256(bundle.read_bytes()).hexdigest()
        except (OSError, ValueError, UnicodeDecodeError):
            return None
        return bundle if isinstance(info, dict) and info.get("bundle_sha256") == digest else None

    def put(self, job: ModelJob, learned: dict) -> Path:
        bundle = self.path(job)
        write_atomic(bundle, learned["bundle"])
        meta = {
            "airframe": job.airframe,
            "campaign_seed": job.campaign_seed,
            "learning": asdict(job.learning),
            "report": learned["report"],
            "bundle_sha256": hashlib.sha256(learned["bundle"]).hexdigest(),
        }
        write_atomic(self.root / f"{job.key()}.json", json.dumps(meta, indent=1, default=str).encode())
        return bundle


def cached_model(job: ModelJob, cache: ModelCache, log=lambda line: None) -> Path:
    """The bundle of ``job`` from ``cache``, learned here (and cached) when it is not there."""
    found = cache.get(job)
    if found is not None:
        return found
    log(f"{job.airframe}: building its {job.source} model (cached in {cache.root})")
    return cache.put(job, learn(job))
