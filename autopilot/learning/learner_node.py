"""``morph-learner``: collects flight data from zenoh, adapts and retrains the model, publishes updates.

It starts from the model the vehicle flies (asked on ``model/current``; else
``--model`` or the shipped one) and follows the vehicle's verdicts on
``model/status``. Zenoh calls back on its own threads: callbacks only queue,
the main thread does the work, and a retrain runs on a worker thread so the
learner keeps buffering and heartbeating meanwhile.

With ``--key-file`` it signs its updates and takes flight batches, verdicts
and retrain requests only when they are signed with the same key and newer
than the last of their kind (a retrain request also at most
RETRAIN_MAX_AGE_S old by this machine's clock); each refused kind is counted
in its status and logged once.
"""
from __future__ import annotations

import argparse
import json
import logging
import queue
import signal
import sys
import threading
import time
from pathlib import Path

import zenoh

from morph_core.airframe import load_airframe
from morph_core.errors import MorphError

from .. import DEFAULT_AIRFRAME, data_path
from .bundle import BundleAuthError, BundleError, read_key, unpack_bundle
from .bus import (AuthError, Freshness, Keys, Presence, add_session_args, check_key_policy, listening_locators,
                  one_line, open_json, session_endpoints, undeclare_all, unpack_flight_batch, wait_matching,
                  zenoh_config)
from .dataset import load_dataset
from .defaults import default_bundle_path
from .learner import Learner, LearnerConfig

log = logging.getLogger("learner")
DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
RETRAIN_MAX_AGE_S = 120.0      # a signed retrain request older than this is stale (or replayed after a restart)


class LearnerNode:
    def __init__(self, session: zenoh.Session, keys: Keys, learner: Learner):
        self.session, self.keys, self.learner = session, keys, learner
        self.events: queue.Queue = queue.Queue(maxsize=10_000)
        self.dropped = 0
        self._stop = False
        self._training: threading.Thread | None = None
        self._trained: list = []
        self.training_progress = ""
        self.published = 0
        self.last_error = ""
        self.fresh = Freshness()
        self.refused: dict[str, int] = {}
        self._proposals: dict[str, tuple[str, bytes]] = {}     # digest -> (kind, bundle) awaiting a verdict
        self._subs = [
            session.declare_subscriber(keys.flight_data, lambda s: self._queue("data", s)),
            session.declare_subscriber(keys.model_status, lambda s: self._queue("status", s)),
            session.declare_subscriber(keys.learner_retrain, lambda s: self._queue("retrain", s)),
        ]
        self._status_q = session.declare_queryable(keys.learner_status, self._answer_status)
        self._updates = session.declare_publisher(keys.model_update, congestion_control=zenoh.CongestionControl.BLOCK)
        self.presence = Presence(session, keys, "learner")

    def _queue(self, kind: str, sample) -> None:
        try:
            self.events.put_nowait((kind, bytes(sample.payload.to_bytes())))
        except queue.Full:
            self.dropped += 1

    def _answer_status(self, query) -> None:
        try:
            query.reply(self.keys.learner_status, json.dumps(self.status()))
        except Exception:
            log.exception("answering a status query failed")

    def status(self) -> dict:
        return {**self.learner.status(), "published": self.published, "dropped_events": self.dropped,
                "training": self.training_progress if self._training else "", "last_error": self.last_error,
                "signed": self.learner.key is not None, "refused": dict(self.refused)}

    def _refuse(self, kind: str, reason: str) -> None:
        if kind not in self.refused:
            log.warning("refused %s: %s (further ones are counted)", kind, reason)
        self.refused[kind] = self.refused.get(kind, 0) + 1

    def sync_with_vehicle(self, timeout_s: float = 2.0) -> bool:
        """Adopt the model the vehicle flies now (if it answers)."""
        querier = self.session.declare_querier(self.keys.model_current, timeout=timeout_s)
        try:
            wait_matching(querier, timeout_s)
            for reply in querier.get():
                if reply.ok is None:
                    continue
                try:
                    meta, arrays, digest = unpack_bundle(bytes(reply.ok.payload.to_bytes()), self.learner.key)
                    self.learner.set_base(meta, arrays, digest)
                    log.info("following the vehicle's model %s", digest[:12])
                    return True
                except BundleError as exc:
                    log.warning("the vehicle's current model is unusable here: %s", exc)
        finally:
            querier.undeclare()
        return False

    def _propose(self, blob: bytes, kind: str) -> None:
        digest = unpack_bundle(blob, self.learner.key)[2]
        self._proposals[digest] = (kind, blob)
        if len(self._proposals) > 16:          # verdicts that never came (vehicle away)
            self._proposals.pop(next(iter(self._proposals)))
        self._updates.put(blob)
        self.published += 1
        log.info("published %s %s", kind, digest[:12])

    def _on_status(self, payload: bytes) -> None:
        try:
            status = open_json(payload, self.learner.key, self.fresh, self.keys.model_status)
        except AuthError as exc:
            self._refuse("model/status", str(exc))
            return
        except ValueError:
            return
        digest = status.get("digest", "")
        kind, blob = self._proposals.pop(digest, (None, b""))
        if status.get("accepted"):
            if kind is not None:
                self.learner.set_base(*unpack_bundle(blob, self.learner.key))
            elif digest != self.learner.model.digest:
                self.sync_with_vehicle()          # someone else's model: fetch it
        if kind is not None:
            log.info("vehicle %s our %s %s: %s", "accepted" if status.get("accepted") else "rejected",
                     kind, digest[:12], status.get("reason", ""))

    def _on_data(self, payload: bytes) -> None:
        key = self.learner.key
        try:
            _, cols = unpack_flight_batch(payload, key, self.fresh, self.keys.flight_data)
        except (AuthError, BundleAuthError) as exc:
            self._refuse("flight_data", str(exc))
            return
        except (BundleError, ValueError) as exc:
            self.last_error = f"bad flight batch: {exc}"
            return
        try:
            for blob in self.learner.add_batch(cols):
                self._propose(blob, "online adaptation")
        except (BundleError, ValueError, KeyError) as exc:
            self.last_error = f"bad flight batch: {exc}"

    def _on_retrain(self, payload: bytes) -> None:
        key = self.learner.key
        try:
            request = open_json(payload or b"{}", key, self.fresh, self.keys.learner_retrain)
            if key is not None and time.time_ns() - request["revision"] > RETRAIN_MAX_AGE_S * 1e9:
                raise AuthError(f"a retrain request more than {RETRAIN_MAX_AGE_S:g} s old")
        except AuthError as exc:
            self._refuse("learner/retrain", str(exc))
            return
        except ValueError:
            if key is not None:
                self._refuse("learner/retrain", "not a signed JSON request")
                return
            request = {}
        iterations = request.get("iterations")
        self._start_retrain(int(iterations) if isinstance(iterations, (int, float)) and not isinstance(
            iterations, bool) and 0 < iterations < 1e7 else None)

    def _start_retrain(self, iterations: int | None) -> None:
        if self._training is not None:
            log.info("retrain requested while one runs: ignored")
            return

        def progress(it, total, mse, ce):
            self.training_progress = f"{it + 1}/{total} mse {mse:.4g}"

        def work():
            try:
                self._trained.append(self.learner.retrain(iterations, progress))
            except Exception as exc:   # report, keep the learner alive
                self.last_error = f"retrain failed: {exc}"
                log.error("%s", self.last_error)

        self._training = threading.Thread(target=work, name="retrain", daemon=True)
        self._training.start()
        log.info("retraining started")

    def step(self, timeout_s: float = 0.1) -> None:
        try:
            kind, payload = self.events.get(timeout=timeout_s)
        except queue.Empty:
            kind = None
        if kind == "data":
            self._on_data(payload)
        elif kind == "status":
            self._on_status(payload)
        elif kind == "retrain":
            self._on_retrain(payload)
        if self._training is not None and not self._training.is_alive():
            self._training = None
            if self._trained:
                self._propose(self._trained.pop(), "retrain")
        elif self._training is None and self.learner.retrain_due():
            self._start_retrain(None)
        self.presence.tick(time.monotonic(), {"model": self.learner.model.digest})

    def run(self) -> None:
        while not self._stop:
            self.step()

    def stop(self) -> None:
        self._stop = True

    def close(self) -> None:
        undeclare_all(*self._subs, self._status_q, self._updates)
        self.presence.close()


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="morph-learner", description=__doc__.split("\n\n")[0])
    ap.add_argument("--sysid", type=int, default=1, help="the vehicle's MAVLink system id (keys morph/<sysid>/...)")
    ap.add_argument("--zenoh-connect", action="append", default=None, metavar="ENDPOINT",
                    help=f"the autopilot's zenoh endpoint or a router (repeatable; default {DEFAULT_CONNECT})")
    ap.add_argument("--zenoh-listen", action="append", default=None, metavar="ENDPOINT",
                    help="listen here too, so peers that learn of it can connect directly (repeatable; "
                         "default tcp/127.0.0.1:0, a free loopback port)")
    ap.add_argument("--model", type=Path, default=None,
                    help="model to start from when the vehicle does not answer (default: the shipped one)")
    ap.add_argument("--key-file", type=Path, default=None,
                    help="shared HMAC key: sign updates; take only signed models, flight data, verdicts and "
                         "retrain requests (required when zenoh reaches beyond this machine)")
    add_session_args(ap, "--key-file")
    ap.add_argument("--airframe", type=Path, default=None, help="the known g(x) (default: the autopilot's airframe)")
    ap.add_argument("--data", type=Path, default=None, help="an offline dataset (morph-gcs collect) to retrain with too")
    ap.add_argument("--buffer-dir", type=Path, default=None,
                    help="append received flight data here (CSV per span) and reload it at start")
    ap.add_argument("--adapt-every", type=float, default=10.0,
                    help="seconds of new flight data at a span before it is re-adapted (default 10)")
    ap.add_argument("--retrain-every", type=float, default=300.0,
                    help="seconds of new flight data before retraining by itself (0: only on request; default 300)")
    ap.add_argument("--iterations", type=int, default=6000, help="DAIML iterations of a retrain (default 6000)")
    ap.add_argument("--classifier-iterations", type=int, default=2000, help="classifier iterations of a retrain")
    ap.add_argument("-v", "--verbose", action="store_true")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(name)s: %(levelname)s: %(message)s")
    try:
        key = read_key(args.key_file)
        airframe = load_airframe(args.airframe or data_path(DEFAULT_AIRFRAME))
        base = unpack_bundle((args.model or default_bundle_path()).read_bytes(), key)
        config = LearnerConfig(adapt_every=max(1, int(args.adapt_every * 100)),
                               retrain_every=max(0, int(args.retrain_every * 100)),
                               iterations=args.iterations, classifier_iterations=args.classifier_iterations)
        offline = load_dataset(args.data) if args.data else None
        learner = Learner(airframe, base, config, key, args.buffer_dir, offline)
        listen, connect = session_endpoints(args, ("tcp/127.0.0.1:0",), (DEFAULT_CONNECT,))
        check_key_policy(listen, connect, args.zenoh_config, key, args.allow_unsigned_models, "morph-learner")
        session = zenoh.open(zenoh_config(listen=listen, connect=connect,
                                          mode=None if args.zenoh_config else "peer", config_file=args.zenoh_config))
    except zenoh.ZError as exc:
        print(f"morph-learner: error: cannot open zenoh: {one_line(exc)}", file=sys.stderr)
        return 2
    except (MorphError, OSError, ValueError) as exc:
        print(f"morph-learner: error: {exc}", file=sys.stderr)
        return 2
    node = None
    try:
        node = LearnerNode(session, Keys(args.sysid), learner)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: node.stop())
        synced = node.sync_with_vehicle()
        listening = " ".join(listening_locators(session))
        joined = " ".join(connect) if connect else f"the endpoints of {args.zenoh_config}"
        print(f"morph-learner: connected to {joined}" + (f", listening on {listening}" if listening else "")
              + f"; model {learner.model.digest[:12]}" + (" (the vehicle's)" if synced else " (vehicle not heard yet)")
              + f"; buffered {sum(learner.buffers.counts().values())} samples; ready", flush=True)
        node.run()
    finally:
        if node is not None:
            node.close()
        session.close()
    print(f"morph-learner: stopped; {learner.batches} batches, {node.published} updates published", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
