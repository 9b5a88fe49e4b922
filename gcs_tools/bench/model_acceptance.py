"""The bad-bundle corpus against a real vehicle: every kind given as ``--model`` at start and pushed over
zenoh to a vehicle on the ground; how many were accepted and the reason each was refused.

The vehicle has a model key (``--model-key-file``), flies ``csdre_paper`` with the classifier span
estimator (:data:`.bundle_corpus.VEHICLE_PARAMS`) and starts on the shipped model signed with the key,
so its revision floor is that bundle's: the replayed bundle was signed just before it. A good bundle
(the same model, re-signed) is given both ways too, and must be accepted.
"""

from __future__ import annotations

import json
import socket
import time
from pathlib import Path

import zenoh

from autopilot.learning.bundle import pack_bundle, read_bundle, unpack_bundle
from autopilot.learning.bus import Keys
from autopilot.learning.defaults import default_bundle_path
from autopilot.model_link import FLOOR_FILE

from ..learning.bus_tools import Bus, matching, verdict
from ..sitl.launch import AutopilotProcess, ChildError
from .bundle_corpus import KINDS, VEHICLE_PARAMS, bad_bundles, good_bundle

KEY = b"bench: the loop's shared model key"


def _vehicle_args(key_file: Path, *more: str) -> list[str]:
    args = ["--no-default-gcs", "--gcs", "udpin:127.0.0.1:0", "--model-key-file", str(key_file), *more]
    for p in VEHICLE_PARAMS:
        args += ["--param", p]
    return args


def _at_start(workdir: Path, key_file: Path, sim_port: int, name: str, blob: bytes, floor: int) -> dict:
    """``blob`` as --model of a vehicle whose state directory has accepted revision ``floor`` already."""
    state = workdir / "start" / name.replace(" ", "_")
    state.mkdir(parents=True, exist_ok=True)
    (state / FLOOR_FILE).write_text(json.dumps({"revision_floor": floor}))
    path = state.parent / f"{state.name}.morph"
    path.write_bytes(blob)
    try:
        with AutopilotProcess(sim_port, state, "--no-zenoh", *_vehicle_args(key_file, "--model", str(path))):
            return {"accepted": True, "reason": "started"}
    except ChildError as exc:
        reason = str(exc).split("error: ", 1)[-1]
        return {"accepted": False, "reason": reason.split(f"{path}: ", 1)[-1]}


class _Pusher:
    """Publishes updates to one vehicle and waits for the verdict that follows each."""

    def __init__(self, session: zenoh.Session, sysid: int = 1):
        self.keys = Keys(sysid)
        self.verdicts: list[dict] = []
        self._sub = session.declare_subscriber(self.keys.model_status, self._on_status)
        self._pub = session.declare_publisher(self.keys.model_update, congestion_control=zenoh.CongestionControl.BLOCK)

    def _on_status(self, sample) -> None:
        v = verdict(bytes(sample.payload.to_bytes()), KEY)
        if v is not None:
            self.verdicts.append(v)

    def push(self, blob: bytes, timeout_s: float = 30.0) -> dict:
        n = len(self.verdicts)
        deadline = time.monotonic() + timeout_s
        while not matching(self._pub) and time.monotonic() < deadline:
            time.sleep(0.02)
        self._pub.put(blob)
        while len(self.verdicts) <= n and time.monotonic() < deadline:
            time.sleep(0.02)
        if len(self.verdicts) <= n:
            return {"accepted": None, "reason": f"no verdict within {timeout_s:g} s"}
        v = self.verdicts[n]
        return {"accepted": v["accepted"], "reason": v["reason"]}

    def close(self) -> None:
        self._sub.undeclare()
        self._pub.undeclare()


def run(workdir: Path) -> dict:
    """Rows {kind: {"at_start": {...}, "over_zenoh": {...}}} and the totals."""
    workdir.mkdir(parents=True, exist_ok=True)
    key_file = workdir / "loop.key"
    key_file.write_bytes(KEY)
    meta, arrays, _ = unpack_bundle(default_bundle_path().read_bytes())
    older = pack_bundle({**meta, "note": "corpus: signed before the vehicle's model"}, arrays, KEY)
    initial = workdir / "initial.morph"
    initial.write_bytes(pack_bundle({**meta, "note": "corpus: the vehicle's model"}, arrays, KEY))
    floor = read_bundle(initial.read_bytes()).revision
    corpus = bad_bundles(meta, arrays, KEY, older)
    rows: dict[str, dict] = {kind: {} for kind in KINDS}
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as no_plant:  # a sim port nobody answers on
        no_plant.bind(("127.0.0.1", 0))
        port = no_plant.getsockname()[1]
        for kind, blob in corpus.items():
            rows[kind]["at_start"] = _at_start(workdir, key_file, port, kind, blob, floor)
        good_start = _at_start(workdir, key_file, port, "good", good_bundle(meta, arrays, KEY), floor)
        with AutopilotProcess(port, workdir / "zenoh_state", *_vehicle_args(key_file, "--model", str(initial))) as ap:
            bus = Bus(tuple(ap.zenoh_locators), key=KEY)
            with bus.join() as session:
                pusher = _Pusher(session)
                try:
                    for kind, blob in corpus.items():
                        rows[kind]["over_zenoh"] = pusher.push(blob)
                    good_zenoh = pusher.push(good_bundle(meta, arrays, KEY))
                finally:
                    pusher.close()
            alive = ap.alive()
    accepted = sum(bool(r[way]["accepted"]) for r in rows.values() for way in r)
    return {
        "kinds": rows,
        "good": {"at_start": good_start, "over_zenoh": good_zenoh},
        "bad_accepted": accepted,
        "bad_total": 2 * len(rows),
        "vehicle_alive": alive,
        "vehicle": {"params": list(VEHICLE_PARAMS), "signed": True},
    }


def markdown(r: dict) -> list[str]:
    lines = ["| bad bundle | as --model at start | over zenoh, on the ground |", "| --- | --- | --- |"]

    def cell(v: dict) -> str:
        return ("accepted" if v["accepted"] else "refused") + f": {v['reason']}".replace("|", "/")

    for kind, row in r["kinds"].items():
        lines.append(f"| {kind} | {cell(row['at_start'])} | {cell(row['over_zenoh'])} |")
    g = r["good"]
    lines.append(f"| (good: the same model re-signed) | {cell(g['at_start'])} | {cell(g['over_zenoh'])} |")
    lines += [
        "",
        f"Bad bundles accepted: {r['bad_accepted']} of {r['bad_total']}; good one accepted both ways: "
        f"{bool(g['at_start']['accepted']) and bool(g['over_zenoh']['accepted'])}; vehicle alive after: "
        f"{r['vehicle_alive']}.",
    ]
    return lines
