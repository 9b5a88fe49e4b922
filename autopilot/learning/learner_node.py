"""``morph-learner``: collects flight data from zenoh, adapts and retrains the model, publishes updates.

It serves one vehicle (``--sysid N``, repeatable) or every vehicle it hears
(``--fleet``, usually over a zenoh router). Per vehicle it keeps its own
buffers and base model: it starts from the model that vehicle flies (asked on
``model/current``; else ``--model`` or the shipped one), adapts that vehicle's
model to that vehicle's flight data, and follows that vehicle's verdicts. A
retrain learns from every served vehicle's data at once (plus ``--data``) and
is proposed to each of them; each vehicle judges it on its own flight.

Zenoh calls back on its own threads: callbacks only queue, the main thread
does the work, and a retrain runs on a worker thread so the learner keeps
buffering and heartbeating meanwhile. Stopping cancels a retrain at its next
progress report; a process is never left to exit with torch still running.

Nothing is proposed that the vehicle would refuse without flying it: every
candidate is screened first (:meth:`Learner.screen`: coverage, drift at the
envelope's trims, the current model's validation set); a withheld one is
counted in ``learner status`` (``withheld``, ``last_withheld``).

CPU share: retrains are spaced (``--retrain-min-interval``, wall seconds from
the end of one to the start of the next; a request that comes sooner waits),
the retrain thread runs at nice 10 below the learner's other work (Linux:
``os.setpriority`` on the thread; elsewhere it keeps the process's priority)
and torch uses one thread.

With ``--key-file`` it signs its updates and takes flight batches, verdicts
and retrain requests only when they are signed with the same key and newer
than the last of their kind from that vehicle (a retrain request also at most
RETRAIN_MAX_AGE_S old by this machine's clock); each refused kind is counted
in that vehicle's status and logged once per vehicle.
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import os
import queue
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from morph_core import runfile
from morph_core.airframe import load_airframe
from morph_core.cliargs import (
    OneLineParser,
    add_traceback_flag,
    add_version,
    non_negative_float,
    non_negative_int,
    positive_float,
    positive_int,
    run_guarded,
    system_id,
    zenoh_endpoint,
)
from morph_core.errors import MorphError
from morph_core.extras import require_extra

from .. import DEFAULT_AIRFRAME, data_path
from .bundle import BundleAuthError, BundleError, read_key, unpack_bundle
from .bus import (
    AuthError,
    Freshness,
    Keys,
    Presence,
    add_session_args,
    check_key_policy,
    listening_locators,
    open_json,
    open_session,
    session_endpoints,
    undeclare_all,
    unpack_flight_batch,
    wait_matching,
)
from .dataset import load_dataset
from .defaults import default_bundle_path
from .learner import Learner, LearnerConfig

log = logging.getLogger("learner")
DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
SUMMARY_PERIOD_S = 60.0  # routine adaptations are logged as one summary per vehicle per period
CANCEL_WAIT_S = 5.0
RETRAIN_MAX_AGE_S = 120.0  # a signed retrain request older than this is stale (or replayed after a restart)
RETRAIN_MIN_INTERVAL_S = 600.0  # wall seconds between the end of one retrain and the start of the next
RETRAIN_NICE = 10  # the retrain thread's niceness above the learner's


def lower_thread_priority(nice: int = RETRAIN_NICE) -> bool:
    """Make the calling thread ``nice`` steps less urgent (Linux: the thread id is a process id for
    ``setpriority``); False where that is not possible. Torch is held to one thread as well."""
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + nice))
        return True
    except (AttributeError, OSError) as exc:
        log.debug("retrain thread keeps its priority: %s", exc)
        return False


class RetrainCancelled(Exception):
    """Raised from the training progress callback when the learner stops."""


def sysid_of(key: str) -> int | None:
    """The system id in a key ``morph/<sysid>/...``; None for any other key."""
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != "morph" or not parts[1].isdigit():
        return None
    sysid = int(parts[1])
    return sysid if 1 <= sysid <= 255 else None


def pool_training_sets(groups: list[list[dict]]) -> list[dict]:
    """Training sets of several sources (vehicles, an offline dataset) merged per span."""
    by_span: dict[float, list[dict]] = {}
    for sets in groups:
        for d in sets:
            by_span.setdefault(round(float(d["xi"]), 6), []).append(d)
    return [
        {"xi": xi, **{k: np.concatenate([p[k] for p in parts]) for k in ("t", "x", "y")}}
        for xi, parts in sorted(by_span.items())
    ]


class Tally:
    """Routine proposals and verdicts since the last summary line."""

    def __init__(self):
        self.proposed = 0
        self.accepted = 0
        self.rejected: collections.Counter = collections.Counter()

    def line(self) -> str | None:
        if not (self.proposed or self.accepted or self.rejected):
            return None
        rejected = sum(self.rejected.values())
        why = "; ".join(f"{n}x {reason}" for reason, n in self.rejected.most_common(2))
        return f"{self.proposed} online adaptations proposed, {self.accepted} accepted, {rejected} rejected" + (
            f" ({why})" if why else ""
        )


class VehicleLearning:
    """One vehicle the learner serves: its learner core, update publisher, presence, open proposals, and
    (with a key) the newest revision taken on each of its topics and the count of refused messages."""

    def __init__(self, session: zenoh.Session, sysid: int, learner: Learner):
        self.sysid, self.keys, self.learner = sysid, Keys(sysid), learner
        self.updates = session.declare_publisher(
            self.keys.model_update, congestion_control=zenoh.CongestionControl.BLOCK
        )
        self.presence = Presence(session, self.keys, "learner")
        self.proposals: dict[str, tuple[str, bytes]] = {}  # digest -> (kind, bundle) awaiting a verdict
        self.published = 0
        self.synced = False
        self.tally = Tally()
        self.fresh = Freshness()
        self.refused: dict[str, int] = {}

    def close(self) -> None:
        undeclare_all(self.updates)
        self.presence.close()


class LearnerNode:
    """The learner on the bus for the vehicles in ``serve`` (None: every vehicle heard)."""

    def __init__(
        self,
        session: zenoh.Session,
        make_learner,
        serve: set[int] | None,
        offline: list[dict] | None = None,
        summary_period_s: float = SUMMARY_PERIOD_S,
        retrain_min_interval_s: float = RETRAIN_MIN_INTERVAL_S,
        clock=time.monotonic,
    ):
        self.session, self.make_learner, self.serve = session, make_learner, serve
        self.offline = offline or []
        self.vehicles: dict[int, VehicleLearning] = {}
        self.events: queue.Queue = queue.Queue(maxsize=10_000)
        self.dropped = 0
        self.bad_batches = 0
        self._reported: set[str] = set()
        self._stop = False
        self._cancel = threading.Event()
        self._training: threading.Thread | None = None
        self._trained: list = []
        self.retrain_min_interval_s = retrain_min_interval_s
        self.clock = clock
        self._last_retrain_end: float | None = None
        self._retrain_waiting: tuple[int | None] | None = None  # (iterations,) of a request that came too soon
        self.training_progress = ""
        self.last_error = ""
        self.summary_period_s = summary_period_s
        self._next_summary = time.monotonic() + summary_period_s
        self._subs = [
            session.declare_subscriber("morph/*/flight_data", lambda s: self._queue("data", s)),
            session.declare_subscriber("morph/*/model/status", lambda s: self._queue("status", s)),
            session.declare_subscriber("morph/*/learner/retrain", lambda s: self._queue("retrain", s)),
            session.liveliness().declare_subscriber("morph/*/alive/autopilot", self._on_autopilot, history=True),
        ]
        self._status_q = session.declare_queryable("morph/*/learner/status", self._answer_status)

    # --- zenoh threads: only queue ---------------------------------------------------------
    def _wanted(self, sysid: int | None) -> bool:
        return sysid is not None and (self.serve is None or sysid in self.serve)

    def _queue(self, kind: str, sample) -> None:
        sysid = sysid_of(sample.key_expr)
        if not self._wanted(sysid):
            return
        try:
            self.events.put_nowait((kind, sysid, bytes(sample.payload.to_bytes())))
        except queue.Full:
            self.dropped += 1

    def _on_autopilot(self, sample) -> None:
        sysid = sysid_of(sample.key_expr)
        if sample.kind == zenoh.SampleKind.PUT and self._wanted(sysid):
            try:
                self.events.put_nowait(("vehicle", sysid, b""))
            except queue.Full:
                self.dropped += 1

    def _answer_status(self, query) -> None:
        try:
            asked = zenoh.KeyExpr(str(query.key_expr))
            for sysid in sorted(list(self.vehicles)):
                key = Keys(sysid).learner_status
                if asked.intersects(zenoh.KeyExpr(key)):
                    query.reply(key, json.dumps(self.status(sysid)))
        except Exception:
            log.exception("answering a status query failed")

    # --- main thread ---------------------------------------------------------------------
    def status(self, sysid: int) -> dict:
        v = self.vehicles[sysid]
        return {
            **v.learner.status(),
            "sysid": sysid,
            "published": v.published,
            "dropped_events": self.dropped,
            "bad_batches": self.bad_batches,
            "training": self.training_progress if self._training else "",
            "last_error": self.last_error,
            "next_retrain_in_s": self.retrain_wait_s(),
            "fleet": sorted(self.vehicles),
            "signed": v.learner.key is not None,
            "refused": dict(v.refused),
        }

    def _refuse(self, v: VehicleLearning, kind: str, reason: str) -> None:
        """A message not signed with the key, or not fresh: dropped, counted, and logged once per vehicle and kind."""
        if kind not in v.refused:
            log.warning("vehicle %d: refused %s: %s (further ones are counted)", v.sysid, kind, reason)
        v.refused[kind] = v.refused.get(kind, 0) + 1

    def vehicle(self, sysid: int) -> VehicleLearning:
        """The vehicle's state, created (and synced with the vehicle's model) on first use."""
        v = self.vehicles.get(sysid)
        if v is None:
            v = VehicleLearning(self.session, sysid, self.make_learner(sysid))
            self.vehicles[sysid] = v
            self.sync_with_vehicle(v)
            log.info("serving vehicle %d (model %s)", sysid, v.learner.model.digest[:12])
        return v

    def sync_with_vehicle(self, v: VehicleLearning, timeout_s: float = 2.0) -> bool:
        """Adopt the model the vehicle flies now (if it answers)."""
        querier = self.session.declare_querier(v.keys.model_current, timeout=timeout_s)
        try:
            wait_matching(querier, timeout_s)
            for reply in querier.get():
                if reply.ok is None:
                    continue
                try:
                    meta, arrays, digest = unpack_bundle(bytes(reply.ok.payload.to_bytes()), v.learner.key)
                    v.learner.set_base(meta, arrays, digest)
                    v.synced = True
                    log.debug("vehicle %d: following its model %s", v.sysid, digest[:12])
                    return True
                except BundleError as exc:
                    log.warning("vehicle %d: its current model is unusable here: %s", v.sysid, exc)
        finally:
            querier.undeclare()
        return False

    def _propose(self, v: VehicleLearning, blob: bytes, kind: str) -> None:
        screened = v.learner.screen(blob, in_flight=kind == "online adaptation")
        if not screened.passed:
            log.log(
                logging.DEBUG if kind == "online adaptation" else logging.INFO,
                "vehicle %d: %s withheld, the vehicle would refuse it: %s",
                v.sysid,
                kind,
                screened.reason,
            )
            return
        digest = unpack_bundle(blob, v.learner.key)[2]
        v.proposals[digest] = (kind, blob)
        if len(v.proposals) > 16:  # verdicts that never came (vehicle away)
            v.proposals.pop(next(iter(v.proposals)))
        v.updates.put(blob)
        v.published += 1
        if kind == "online adaptation":
            v.tally.proposed += 1
            log.debug("vehicle %d: published %s %s", v.sysid, kind, digest[:12])
        else:
            log.info("vehicle %d: published %s %s", v.sysid, kind, digest[:12])

    def _on_status(self, v: VehicleLearning, payload: bytes) -> None:
        try:
            status = open_json(payload, v.learner.key, v.fresh, v.keys.model_status)
        except AuthError as exc:
            self._refuse(v, "model/status", str(exc))
            return
        except ValueError:
            return
        digest = str(status.get("digest", ""))
        accepted = status.get("accepted") is True
        kind, blob = v.proposals.pop(digest, (None, b""))
        if accepted:
            if kind is not None:
                v.learner.set_base(*unpack_bundle(blob, v.learner.key))
            elif digest != v.learner.model.digest:
                self.sync_with_vehicle(v)  # someone else's model: fetch it
        if kind == "online adaptation":
            if accepted:
                v.tally.accepted += 1
            else:
                v.tally.rejected[str(status.get("reason", "")).split(" (")[0]] += 1
        elif kind is not None:
            log.info(
                "vehicle %d %s our %s %s: %s",
                v.sysid,
                "accepted" if accepted else "rejected",
                kind,
                digest[:12],
                status.get("reason", ""),
            )

    def retrain_wait_s(self) -> float:
        """Wall seconds until a retrain may start (0: now)."""
        if self._last_retrain_end is None:
            return 0.0
        return max(0.0, self._last_retrain_end + self.retrain_min_interval_s - self.clock())

    def _start_retrain(self, iterations: int | None) -> None:
        if self._training is not None:
            log.info("retrain requested while one runs: ignored")
            return
        if not self.vehicles:
            log.info("retrain requested before any vehicle was heard: ignored")
            return
        wait = self.retrain_wait_s()
        if wait > 0:
            if self._retrain_waiting is None:
                log.info("retrain waits %.0f s (at least %.0f s between retrains)", wait, self.retrain_min_interval_s)
            self._retrain_waiting = (iterations,)
            return
        self._retrain_waiting = None
        learners = [v.learner for v in self.vehicles.values()]
        for learner in learners:
            learner.since_retrain = 0  # counted from this attempt: a failing one is not retried at once
        offline = [{k: d[k] for k in ("xi", "t", "x", "y")} for d in self.offline]
        sets = pool_training_sets([offline] + [learner.training_sets() for learner in learners])
        lead = learners[0]

        def progress(it, total, mse, ce):
            if self._cancel.is_set():
                raise RetrainCancelled()
            self.training_progress = f"{it + 1}/{total} mse {mse:.4g}"

        def work():
            lower_thread_priority()
            try:
                self._trained.append(lead.retrain(iterations, progress, sets=sets))
            except RetrainCancelled:
                pass
            except Exception as exc:  # report, keep the learner alive
                self.last_error = f"retrain failed: {exc}"
                log.error("%s", self.last_error)

        self._training = threading.Thread(target=work, name="retrain", daemon=True)
        self._training.start()
        log.info("retraining on %d vehicle(s)' data%s started", len(learners), " and --data" if offline else "")

    def _on_data(self, v: VehicleLearning, payload: bytes) -> None:
        """One flight batch off the bus; one that cannot be used is dropped, counted and reported once."""
        try:
            _, cols = unpack_flight_batch(payload, v.learner.key, v.fresh, v.keys.flight_data)
        except (AuthError, BundleAuthError) as exc:
            self._refuse(v, "flight_data", str(exc))
            return
        except (BundleError, ValueError, KeyError, MorphError) as exc:
            self._bad_batch(v, exc)
            return
        if any(np.ndim(c) != 1 for c in cols.values()):
            self._bad_batch(v, ValueError("columns must be one-dimensional"))
            return
        try:
            for blob in v.learner.add_batch(cols):
                self._propose(v, blob, "online adaptation")
        except Exception as exc:  # bytes from the bus never stop the learner
            self._bad_batch(v, exc)

    def _on_retrain(self, v: VehicleLearning, payload: bytes) -> None:
        """A retrain request from the ground; with a key only a signed, fresh and recent one starts a retrain."""
        key = v.learner.key
        try:
            request = open_json(payload or b"{}", key, v.fresh, v.keys.learner_retrain)
            if key is not None and time.time_ns() - request["revision"] > RETRAIN_MAX_AGE_S * 1e9:
                raise AuthError(f"a retrain request more than {RETRAIN_MAX_AGE_S:g} s old")
        except AuthError as exc:
            self._refuse(v, "learner/retrain", str(exc))
            return
        except ValueError:
            if key is not None:
                self._refuse(v, "learner/retrain", "not a signed JSON request")
                return
            request = {}
        iterations = request.get("iterations")
        if isinstance(iterations, (int, float)) and not isinstance(iterations, bool) and 0 < iterations < 1e7:
            self._start_retrain(int(iterations))
        else:
            self._start_retrain(None)

    def _bad_batch(self, v: VehicleLearning, exc: Exception) -> None:
        self.bad_batches += 1
        self.last_error = f"vehicle {v.sysid}: bad flight batch: {exc}"
        kind = type(exc).__name__
        if kind not in self._reported:
            self._reported.add(kind)
            log.warning("%s (dropped; further ones are counted in learner status)", self.last_error)

    def step(self, timeout_s: float = 0.1) -> None:
        try:
            kind, sysid, payload = self.events.get(timeout=timeout_s)
        except queue.Empty:
            kind = None
        if kind == "vehicle":
            v = self.vehicle(sysid)
            if not v.synced:
                self.sync_with_vehicle(v)
        elif kind == "data":
            self._on_data(self.vehicle(sysid), payload)
        elif kind == "status":
            self._on_status(self.vehicle(sysid), payload)
        elif kind == "retrain":
            self._on_retrain(self.vehicle(sysid), payload)
        self._after_training()
        now = time.monotonic()
        for v in self.vehicles.values():
            v.presence.tick(now, {"model": v.learner.model.digest})
        if now >= self._next_summary:
            self._next_summary = now + self.summary_period_s
            self.log_summary()

    def _after_training(self) -> None:
        if self._training is not None and not self._training.is_alive():
            self._training = None
            self._last_retrain_end = self.clock()
            if self._trained:
                blob = self._trained.pop()
                for v in self.vehicles.values():
                    self._propose(v, blob, "retrain")
        elif self._training is None and self.vehicles and self.retrain_wait_s() <= 0:
            cfg = next(iter(self.vehicles.values())).learner.config
            due = sum(v.learner.since_retrain for v in self.vehicles.values())
            if self._retrain_waiting is not None:
                self._start_retrain(self._retrain_waiting[0])
            elif cfg.retrain_every > 0 and due >= cfg.retrain_every:
                self._start_retrain(None)

    def log_summary(self) -> None:
        for v in self.vehicles.values():
            line = v.tally.line()
            if line:
                log.info(
                    "vehicle %d, last %.0f s: %s; model %s",
                    v.sysid,
                    self.summary_period_s,
                    line,
                    v.learner.model.digest[:12],
                )
            v.tally = Tally()

    def run(self) -> None:
        while not self._stop:
            self.step()

    def stop(self) -> None:
        self._stop = True

    def close(self) -> bool:
        """Undeclare everything and cancel a running retrain; False if it did not stop in time."""
        self._cancel.set()
        stopped = True
        if self._training is not None:
            self._training.join(CANCEL_WAIT_S)
            stopped = not self._training.is_alive()
        self.log_summary()
        undeclare_all(*self._subs, self._status_q)
        for v in self.vehicles.values():
            v.close()
        return stopped


def _parser() -> argparse.ArgumentParser:
    ap = OneLineParser(prog="morph-learner", description=__doc__.split("\n\n")[0])
    add_version(ap)
    ap.add_argument(
        "--sysid",
        type=system_id,
        action="append",
        default=None,
        help="a vehicle to serve, by MAVLink system id (keys morph/<sysid>/...; repeatable; "
        "default 1, or the only vehicle of a running morph-gcs sitl)",
    )
    ap.add_argument(
        "--fleet", action="store_true", help="serve every vehicle heard on the zenoh network (a fleet behind a router)"
    )
    ap.add_argument(
        "--zenoh-connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        type=zenoh_endpoint,
        help="the autopilot's zenoh endpoint or a router (repeatable; default: what a running "
        f"morph-gcs sitl wrote in its run file, else {DEFAULT_CONNECT})",
    )
    ap.add_argument(
        "--zenoh-listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        type=zenoh_endpoint,
        help="listen here too, so peers that learn of it can connect directly (repeatable; "
        "default tcp/127.0.0.1:0, a free loopback port)",
    )
    ap.add_argument(
        "--model",
        type=Path,
        default=None,
        help="model to start from when the vehicle does not answer (default: the shipped one)",
    )
    ap.add_argument(
        "--key-file",
        type=Path,
        default=None,
        metavar="FILE",
        help="shared HMAC key: sign updates; take only signed models, flight data, verdicts and "
        "retrain requests (required when zenoh reaches beyond this machine)",
    )
    add_session_args(ap, "--key-file")
    ap.add_argument("--airframe", type=Path, default=None, help="the known g(x) (default: the autopilot's airframe)")
    ap.add_argument(
        "--data", type=Path, default=None, help="an offline dataset (morph-gcs collect) to retrain with too"
    )
    ap.add_argument(
        "--buffer-dir",
        type=Path,
        default=None,
        help="append received flight data here (CSV per span; a subdirectory per vehicle when "
        "serving several) and reload it at start",
    )
    ap.add_argument(
        "--adapt-every",
        type=positive_float,
        default=10.0,
        metavar="S",
        help="seconds of new flight data at a span before it is re-adapted (default 10)",
    )
    ap.add_argument(
        "--retrain-every",
        type=non_negative_float,
        default=300.0,
        metavar="S",
        help="seconds of new flight data (all vehicles) before retraining by itself (0: only on request; default 300)",
    )
    ap.add_argument(
        "--retrain-min-interval",
        type=non_negative_float,
        default=RETRAIN_MIN_INTERVAL_S,
        metavar="S",
        help="wall seconds from the end of one retrain to the start of the next; a request that comes "
        f"sooner waits (default {RETRAIN_MIN_INTERVAL_S:g})",
    )
    ap.add_argument(
        "--iterations", type=positive_int, default=6000, help="DAIML iterations of a retrain (default 6000)"
    )
    ap.add_argument(
        "--classifier-iterations",
        type=non_negative_int,
        default=2000,
        help="classifier iterations of a retrain (default 2000)",
    )
    ap.add_argument("-v", "--verbose", action="store_true", help="log every proposal and verdict (debug level)")
    add_traceback_flag(ap)
    return ap


def _endpoints(args) -> tuple[tuple[str, ...] | None, tuple[str, ...] | None]:
    """(listen, connect): the flags; without them a free loopback port and the running SITL's endpoints (its
    run file) or DEFAULT_CONNECT; with ``--zenoh-config``, None for what the config file says."""
    connect: tuple[str, ...]
    if args.zenoh_config is not None or args.zenoh_connect:
        connect = (DEFAULT_CONNECT,)
    elif args.fleet:
        found = runfile.fleet_router()
        connect = (found,) if found else (DEFAULT_CONNECT,)
    else:
        endpoints = runfile.zenoh_endpoints(args.sysid[0] if args.sysid else None)
        connect = tuple(endpoints) if endpoints else (DEFAULT_CONNECT,)
    return session_endpoints(args, ("tcp/127.0.0.1:0",), connect)


def _serve(args) -> set[int] | None:
    if args.fleet:
        return None
    if args.sysid:
        return set(args.sysid)
    hit = runfile.find_vehicle(None) if not (args.zenoh_connect or args.zenoh_config) else None
    return {hit[1]["sysid"]} if hit else {1}


def _run(args) -> int:
    require_extra("learning", "morph-learner")  # its retrains train with torch: say so at start, not minutes in
    if args.fleet and args.sysid:
        raise MorphError("give --sysid or --fleet, not both")
    key = read_key(args.key_file)
    airframe = load_airframe(args.airframe or data_path(DEFAULT_AIRFRAME))
    model_path = args.model or default_bundle_path()
    try:
        base = unpack_bundle(model_path.read_bytes(), key)
    except BundleError as exc:
        raise MorphError(f"--model {model_path}: {exc}") from None
    config = LearnerConfig(
        adapt_every=max(1, int(args.adapt_every * 100)),
        retrain_every=max(0, int(args.retrain_every * 100)),
        iterations=args.iterations,
        classifier_iterations=args.classifier_iterations,
    )
    offline = load_dataset(args.data) if args.data else None
    serve = _serve(args)
    listen, connect = _endpoints(args)
    check_key_policy(listen, connect, args.zenoh_config, key, args.allow_unsigned_models, "morph-learner")
    one = serve is not None and len(serve) == 1

    def make_learner(sysid: int) -> Learner:
        buffers = args.buffer_dir if (args.buffer_dir is None or one) else args.buffer_dir / f"vehicle{sysid}"
        return Learner(airframe, base, config, key, buffers, None)

    session = open_session(
        listen=listen, connect=connect, mode=None if args.zenoh_config else "peer", config_file=args.zenoh_config
    )
    node = None
    finished = True
    try:
        node = LearnerNode(session, make_learner, serve, offline, retrain_min_interval_s=args.retrain_min_interval)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: node.stop())
        vehicles = [node.vehicle(s) for s in sorted(serve)] if serve is not None else []
        listening = " ".join(listening_locators(session))
        if serve is None:
            who = "every vehicle on the network (fleet)"
        else:
            who = "vehicle " + ", ".join(
                f"{v.sysid} on model {v.learner.model.digest[:12]}"
                + (" (the vehicle's)" if v.synced else " (vehicle not heard yet)")
                for v in vehicles
            )
        buffered = sum(sum(v.learner.buffers.counts().values()) for v in vehicles)
        joined = " ".join(connect) if connect else f"the endpoints of {args.zenoh_config}"
        print(
            f"morph-learner: connected to {joined}"
            + (f", listening on {listening}" if listening else "")
            + f"; serving {who}; buffered {buffered} samples; ready",
            flush=True,
        )
        node.run()
    finally:
        if node is not None:
            finished = node.close()
        session.close()
    batches = sum(v.learner.batches for v in node.vehicles.values())
    published = sum(v.published for v in node.vehicles.values())
    print(f"morph-learner: stopped; {batches} batches, {published} updates published", file=sys.stderr, flush=True)
    if not finished:
        # A retrain still inside torch: interpreter shutdown would abort in torch's C++ threads
        # ("terminate called without an active exception"). Everything is closed; leave at once.
        sys.stdout.flush()
        os._exit(0)
    return 0


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO, format="%(name)s: %(levelname)s: %(message)s"
    )
    return run_guarded("morph-learner", _run, args, show_traceback=args.traceback)


if __name__ == "__main__":
    sys.exit(main())
