"""Run files: how tools find a running ``morph-gcs sitl`` without being told its ports.

``morph-gcs sitl`` writes one JSON file per launcher process into the run
directory and removes it when it stops:

    <run dir>/sitl-<pid>.json
    {"format": "morph-sitl-run", "version": 1, "pid": ..., "started": "...",
     "router": "tcp/127.0.0.1:PORT" or null,
     "vehicles": [{"instance": 0, "sysid": 1, "sim": "udpin:...", "client": "udpin:127.0.0.1:14540",
                   "gcs": [[url, listening or null], ...], "zenoh": ["tcp/127.0.0.1:7447"],
                   "state_dir": "..."}, ...]}

The run directory is ``$MORPH_RUN_DIR`` if set, else ``$XDG_RUNTIME_DIR/morph-sitl``,
else ``/tmp/morph-sitl-<uid>``. Readers skip files of launchers that are gone
(and delete them) and files they cannot parse: a run file is a hint, never a
reason to fail.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

from .atomic import write_atomic
from .errors import MorphError

RUN_DIR_ENV = "MORPH_RUN_DIR"
FORMAT = "morph-sitl-run"
VERSION = 1


class RunFileError(MorphError):
    """Run files do not say unambiguously where a vehicle is."""


def run_dir() -> Path:
    explicit = os.environ.get(RUN_DIR_ENV)
    if explicit:
        return Path(explicit)
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    if runtime and Path(runtime).is_dir():
        return Path(runtime) / "morph-sitl"
    return Path(tempfile.gettempdir()) / f"morph-sitl-{os.getuid()}"


def write_run_file(vehicles: list[dict], router: str | None) -> Path:
    directory = run_dir()
    directory.mkdir(parents=True, exist_ok=True, mode=0o700)
    path = directory / f"sitl-{os.getpid()}.json"
    doc = {
        "format": FORMAT,
        "version": VERSION,
        "pid": os.getpid(),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "router": router,
        "vehicles": vehicles,
    }
    write_atomic(path, (json.dumps(doc, indent=2) + "\n").encode())
    return path


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _valid(doc) -> bool:
    if not (isinstance(doc, dict) and doc.get("format") == FORMAT and doc.get("version") == VERSION):
        return False
    if not isinstance(doc.get("pid"), int) or isinstance(doc.get("pid"), bool) or doc["pid"] <= 0:
        return False
    if doc.get("router") is not None and not isinstance(doc["router"], str):
        return False
    vehicles = doc.get("vehicles")
    if not isinstance(vehicles, list):
        return False
    for v in vehicles:
        if not isinstance(v, dict) or not isinstance(v.get("sysid"), int) or isinstance(v.get("sysid"), bool):
            return False
        if not isinstance(v.get("zenoh", []), list) or not all(isinstance(e, str) for e in v.get("zenoh", [])):
            return False
        if v.get("client") is not None and not isinstance(v["client"], str):
            return False
    return True


def live_runs() -> list[dict]:
    """Every readable run file of a launcher still running, oldest first."""
    directory = run_dir()
    runs = []
    try:
        paths = sorted(directory.glob("sitl-*.json"))
    except OSError:
        return []
    for path in paths:
        try:
            doc = json.loads(path.read_bytes())
        except (OSError, ValueError):
            continue
        if not _valid(doc):
            continue
        if not _alive(doc["pid"]):
            try:
                path.unlink()
            except OSError:
                pass
            continue
        doc["path"] = str(path)
        runs.append(doc)
    return runs


def find_vehicle(sysid: int | None) -> tuple[dict, dict] | None:
    """(run, vehicle) of the running SITL vehicle with ``sysid`` (None: the only one); None if none runs.

    Raises RunFileError when the answer is ambiguous (two launchers run that
    system id, or several vehicles run and none was named).
    """
    found = [(run, v) for run in live_runs() for v in run["vehicles"] if sysid is None or v["sysid"] == sysid]
    if not found:
        return None
    if len(found) > 1:
        what = f"vehicle {sysid}" if sysid is not None else "vehicles " + ", ".join(str(v["sysid"]) for _, v in found)
        pids = sorted({run["pid"] for run, _ in found})
        raise RunFileError(
            f"running SITLs (launcher pids {', '.join(map(str, pids))}) have {what}: "
            + ("give the endpoint explicitly" if sysid is not None else "say which with --sysid")
        )
    return found[0]


def zenoh_endpoints(sysid: int | None) -> list[str] | None:
    """Where to join zenoh for vehicle ``sysid``: its SITL's router if there is one, else its own endpoints."""
    hit = find_vehicle(sysid)
    if hit is None:
        return None
    run, vehicle = hit
    if run.get("router"):
        return [run["router"]]
    return list(vehicle.get("zenoh", [])) or None


def fleet_router() -> str | None:
    """The router of the only running fleet SITL (several: ambiguous)."""
    routers = [run for run in live_runs() if run.get("router")]
    if len(routers) > 1:
        raise RunFileError(
            f"several running SITLs have a zenoh router (launcher pids "
            f"{', '.join(str(r['pid']) for r in routers)}): give --zenoh-connect"
        )
    return routers[0]["router"] if routers else None
