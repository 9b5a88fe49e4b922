"""Learned models for the variant airframes of a campaign: learned once per variant and campaign seed, cached.

A variant airframe (anything but the nominal one) is an aircraft the autopilot's file does not describe:
its model-based controllers fly a model learned from that plant, by the unknown-aircraft benchmark's
machinery (:func:`gcs_tools.bench.unknown.learn_model`: a short data campaign through the SITL, then
DAIML). The cache key is the variant's airframe file, the campaign seed and the learning sizes, so a
rerun, or another campaign with the same settings and cache, reuses the model. The learning job gets the
airframe file's text and returns the bundle's bytes, so it runs on any worker, a Ray node included; the
driver alone writes the cache (atomically).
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

    def key(self) -> str:
        what = json.dumps(
            {
                "airframe_sha256": hashlib.sha256(self.airframe_toml.encode()).hexdigest(),
                "campaign_seed": self.campaign_seed,
                **asdict(self.learning),
            },
            sort_keys=True,
        )
        stem = re.sub(r"[^A-Za-z0-9_.-]+", "_", self.airframe)[:40]
        return f"{stem}-seed{self.campaign_seed}-{hashlib.sha256(what.encode()).hexdigest()[:16]}"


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
