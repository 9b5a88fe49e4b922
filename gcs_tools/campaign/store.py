"""The campaign's store: one JSON file per finished cell, written atomically the moment it is flown.

``DIR/cells/<key>.json`` holds the cell, its metrics and a SHA-256 of both, so a rerun skips it. A
file that cannot be read back whole (truncated, garbage, another key, a wrong digest) is reported once
and the cell flown again; a killed writer's temp files are removed. Floats go through JSON's repr, which
round-trips exactly: what is read back is bit for bit what the worker computed.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path

from morph_core.atomic import write_atomic

from .cells import Cell

FORMAT = "morph-campaign-cell/1"


def _digest(cell: dict, metrics: dict) -> str:
    body = json.dumps({"cell": cell, "metrics": metrics}, sort_keys=True, allow_nan=True)
    return hashlib.sha256(body.encode()).hexdigest()


def _scalar(name: str, v):
    """Metrics are flat scalars (the tidy table's columns); numpy scalars become Python ones."""
    if isinstance(v, (bool, str)) or v is None:
        return v
    if hasattr(v, "item"):  # numpy scalar
        v = v.item()
    if isinstance(v, (int, float)):
        return v
    raise TypeError(f"metric {name!r} is a {type(v).__name__}, not a scalar")


def clean_metrics(metrics) -> dict:
    out = {str(k): _scalar(str(k), v) for k, v in dict(metrics).items()}
    for need in ("J", "failed", "failure_reason"):
        if need not in out:
            raise KeyError(f"the flight's metrics lack {need!r}")
    out["failed"] = bool(out["failed"])
    out["failure_reason"] = "" if out["failure_reason"] is None else str(out["failure_reason"])
    if out["J"] is None:
        out["J"] = math.nan
    return out


class CellStore:
    """Finished cells under ``root/cells``; ``problems`` lists each unreadable entry once."""

    def __init__(self, root: Path):
        self.dir = Path(root) / "cells"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.problems: list[str] = []
        self._reported: set[str] = set()
        for stale in self.dir.glob(".*.tmp"):  # a killed writer's half file; the real one is intact
            try:
                stale.unlink()
            except OSError:
                pass

    def path(self, key: str) -> Path:
        return self.dir / f"{key}.json"

    def put(self, key: str, cell: Cell, metrics: dict, extra: dict | None = None) -> None:
        c = dataclasses.asdict(cell)
        m = clean_metrics(metrics)
        entry = {"format": FORMAT, "key": key, "cell": c, "metrics": m, "sha256": _digest(c, m), **(extra or {})}
        write_atomic(self.path(key), json.dumps(entry, allow_nan=True, indent=1).encode())

    def get(self, key: str, cell: Cell) -> dict | None:
        """The stored metrics of ``cell``, or None: not flown yet, or unusable (reported once)."""
        p = self.path(key)
        if not p.exists():
            return None
        why = None
        try:
            entry = json.loads(p.read_bytes())
            if not isinstance(entry, dict) or entry.get("format") != FORMAT:
                why = "not a cell entry"
            elif entry.get("key") != key or entry.get("cell") != dataclasses.asdict(cell):
                why = "holds another cell"
            elif not isinstance(entry.get("metrics"), dict) or entry.get("sha256") != _digest(
                entry["cell"], entry["metrics"]
            ):
                why = "its digest does not match its content"
            else:
                clean_metrics(entry["metrics"])
                return entry
        except (OSError, ValueError, UnicodeDecodeError) as exc:
            why = f"unreadable ({type(exc).__name__})"
        except (KeyError, TypeError) as exc:
            why = f"incomplete ({exc})"
        if key not in self._reported:
            self._reported.add(key)
            self.problems.append(f"{p.name}: {why}")
        return None
