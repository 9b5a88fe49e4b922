"""Where the shipped default bundle lives, and how it was made."""

from __future__ import annotations

from pathlib import Path

from morph_core.errors import MorphError

from .. import data_path

DEFAULT_BUNDLE = "default_model.morph"
REGENERATE = (
    "morph-gcs collect --out data/campaign --minutes-per-span 5 --seed 0",
    "morph-gcs train --data data/campaign --out autopilot/data/default_model.morph --report out/train",
)


def default_bundle_path() -> Path:
    path = data_path(DEFAULT_BUNDLE)
    if not path.exists():
        raise MorphError(f"no default bundle at {path}; make one with: {' && '.join(REGENERATE)}")
    return path
