"""The autopilot's end of the learning loop on zenoh.

- Flight data: every control step is recorded; each ``batch_steps`` steps go out
  as one flight batch (congestion control DROP: a slow learner loses data, the
  control loop never waits).
- Model updates: received latest-wins (``RingChannel(1)``); one larger than
  MODEL_MAX_BYTES is refused from its length alone, before it is copied. The
  bytes are taken and validated on a worker thread (hash, HMAC if a key is
  configured, a revision newer than any model accepted before, shapes, finite
  and bounded values, coverage, drift at the envelope's trims, the current
  model's validation set, the active controller solving with it, accuracy on
  this vehicle's own recent flight data against the current model) and
  handed to the control thread,
  which swaps it in between two control steps; the accepted bundle is written
  to disk by a background writer. Nothing of it runs on the control thread but
  the swap. The verdict goes to ``model/status`` and to the ground stations as
  STATUSTEXT; an acceptance only once the bundle is on disk (the writer calls
  back), so a sender told "accepted" finds that model after a restart.
- Every refused update gets a verdict, the one refused unread for its size too:
  a verdict carries the update's size (``size_bytes``) beside its digest, which
  is how the sender of a bundle nobody read recognizes its answer.
- The ground stations hear of verdicts without being flooded: the first of each
  kind (accepted, rejected) at once, then at most one a minute that counts the
  others (an idle vehicle with a learner running takes an update every few
  seconds); ``model/status`` still has every verdict.
- The current model answers queries on ``model/current``; an accepted model is
  also written to the state directory, so a restart flies the last accepted one.
  At start (:func:`load_initial_model`) ``--model`` and the last accepted model
  pass the same checks but the flight's.
- Rollback: the newest revision ever accepted (the floor) is kept beside it
  (``model_revision.json``) and survives a return to an older model (one the
  controller could not fly): a replayed older bundle is never taken again.
- With a key, flight batches and verdicts are signed too (:mod:`.learning.bus`).
- The learner's liveliness token and heartbeat are watched only to report on it:
  whether a learner is there never changes how the aircraft flies.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import zenoh

from morph_core.airframe import Airframe
from morph_core.atomic import write_atomic
from morph_core.errors import MorphError

from .flightlog import COLUMNS, FlightRing, flight_row
from .learning.acceptance import DEFAULT_MARGIN, Check, Envelope, candidate_model, compare_errors, offline_verdict
from .learning.bundle import BundleError, read_bundle
from .learning.bus import Keys, PeerWatch, Presence, pack_flight_batch, sign_json, undeclare_all
from .learning.dataset import samples_from_flight
from .learning.model import LearnedModel

log = logging.getLogger("autopilot.model")
_INFO, _WARNING = 6, 4  # MAV_SEVERITY_INFO, MAV_SEVERITY_WARNING
_RECENT_STEPS = 6000  # 60 s at 100 Hz: the data a candidate model is judged on
MODEL_MAX_BYTES = 8 << 20  # a model update (or --model file) larger than this is refused unread
FLOOR_FILE = "model_revision.json"  # beside the accepted model: the newest revision ever accepted
NOTICE_INTERVAL_S = 60.0  # ground stations hear of verdicts of one kind at most this often (wall clock)


@dataclass
class Verdict:
    accepted: bool
    reason: str
    digest: str = ""
    model: LearnedModel | None = None
    blob: bytes = b""
    metrics: dict = field(default_factory=dict)
    revision: int = 0
    size_bytes: int = 0  # the update's size: what identifies one refused unread (no digest)

    def as_dict(self) -> dict:
        return {
            "accepted": self.accepted,
            "reason": self.reason,
            "digest": self.digest,
            "metrics": self.metrics,
            "model_revision": self.revision,
            "size_bytes": self.size_bytes,
        }


class NoticeThrottle:
    """The STATUSTEXTs of model verdicts: the first of each kind at once, then at most one per ``interval_s``
    saying how many more there were, so a learner proposing every few seconds does not flood ground stations."""

    def __init__(self, notify, interval_s: float = NOTICE_INTERVAL_S, clock=time.monotonic):
        self.notify, self.interval_s, self.clock = notify, interval_s, clock
        self._said: dict[str, float] = {}  # kind -> when last said
        self._held: dict[str, tuple[int, int, str]] = {}  # kind -> (count held back, severity, newest text)

    def say(self, kind: str, severity: int, text: str) -> None:
        now = self.clock()
        count = self._held.get(kind, (0, 0, ""))[0]
        if kind in self._said and now - self._said[kind] < self.interval_s:
            self._held[kind] = (count + 1, severity, text)
            return
        self._held.pop(kind, None)
        self._said[kind] = now
        self.notify(severity, text + (f" ({count} more {kind} since the last notice)" if count else ""))

    def tick(self) -> None:
        """Say what was held back once its interval is over (the last of a burst is not left unsaid)."""
        now = self.clock()
        for kind, (count, severity, text) in list(self._held.items()):
            if now - self._said[kind] >= self.interval_s:
                del self._held[kind]
                self._said[kind] = now
                self.notify(severity, f"{text} ({count - 1} more {kind} before it)" if count > 1 else text)


def _digest_of(blob: bytes) -> str:
    """The content digest of a refused bundle, if it has one (so its sender can tell the verdict is
    about it), else ""."""
    try:
        return read_bundle(blob).digest
    except BundleError:
        return ""


class ModelValidator:
    """Decides whether a received bundle may replace the current model.

    In order, the first failing check being the reason (docs/learning-stage.md, "Model acceptance"): the bundle
    (hash, HMAC with a key, shapes, finite values), a revision newer than ``floor``, bounded
    values, coverage, drift at the envelope's trims and the current model's stored validation set
    (:func:`.learning.acceptance.offline_verdict`, the checks the learner applies too), the active
    controller solving with it (``controller_check``, set by the vehicle), then accuracy on this
    vehicle's recent flight data.

    Accuracy is judged as the model would be flown: each sample predicted with a(xi) at the span
    the aircraft actually had, no re-adaptation, so a new a_k counts as much as a new basis. The
    error is the RMSE per row divided by the current model's output scale (steady flight has almost
    no spread in y, so dividing by std(y) would amplify noise), averaged over the rows the current
    model learns (every layout learns V', alpha', q'; rows a model takes from geometry are the same
    for every candidate). The candidate may be worse by at most ``margin`` (relative). With fewer
    than ``min_samples`` usable recent samples there is no flight to judge on: accepted on the
    ground (on the other checks), refused in flight.
    """

    def __init__(
        self,
        airframe: Airframe,
        key: bytes | None = None,
        margin: float = DEFAULT_MARGIN,
        min_samples: int = 1000,
        controller_check=None,
    ):
        self.airframe, self.key, self.margin, self.min_samples = airframe, key, margin, min_samples
        self.envelope = Envelope(airframe)
        self.controller_check = controller_check  # model -> Check, or None: no controller to ask

    def check(
        self, blob: bytes, current: LearnedModel | None, recent: dict | None, armed: bool, floor: int = 0
    ) -> Verdict:
        """The verdict on ``blob``; ``floor`` is the newest revision accepted before: only newer ones pass."""
        try:
            b = read_bundle(blob, self.key)
        except BundleError as exc:
            return Verdict(False, str(exc), _digest_of(blob))
        digest = b.digest
        if current is not None and digest == current.digest:
            return Verdict(False, "same model as the current one", digest, revision=b.revision)
        if b.revision <= floor:
            return Verdict(
                False,
                f"revision {b.revision} is not newer than {floor}: an older or replayed bundle",
                digest,
                revision=b.revision,
            )
        try:
            candidate = candidate_model(b.meta, b.arrays, digest)
        except BundleError as exc:
            return Verdict(False, str(exc), digest, revision=b.revision)
        verdict = self._judge(blob, candidate, current, recent, armed)
        return replace(verdict, revision=b.revision)

    def flyable(self, candidate: LearnedModel, current: LearnedModel | None, flight_judged: bool = False) -> Check:
        """Every check that needs no flight data (the start of the vehicle applies these alone);
        ``flight_judged``: the recent flight will judge it too (:func:`offline_verdict`)."""
        static = offline_verdict(candidate, current, self.envelope, self.margin, flight_judged)
        if not static.passed or self.controller_check is None:
            return static
        flies = self.controller_check(candidate)
        return Check(
            flies.reason, {**(static.metrics or {}), **({"controller": flies.metrics} if flies.metrics else {})}
        )

    def _judge(
        self, blob: bytes, candidate: LearnedModel, current: LearnedModel | None, recent: dict | None, armed: bool
    ) -> Verdict:
        digest = candidate.digest
        samples = None
        if recent is not None and len(recent["time_s"]):
            try:
                samples = samples_from_flight(recent, self.airframe)
            except MorphError:
                samples = None
        n = 0 if samples is None else len(samples["t"])
        static = self.flyable(candidate, current, flight_judged=armed and current is not None and n >= self.min_samples)
        metrics = dict(static.metrics or {})
        if not static.passed:
            return Verdict(False, static.reason, digest, metrics=metrics)
        metrics["samples"] = n
        if current is None or samples is None or n < self.min_samples:  # no flight to compare on
            if armed:
                return Verdict(
                    False,
                    f"only {n} recent flight samples to judge it on (need {self.min_samples})",
                    digest,
                    metrics=metrics,
                )
            return Verdict(
                True,
                f"accepted on the ground without a flight comparison ({n} samples)",
                digest,
                candidate,
                blob,
                metrics,
            )
        flight = compare_errors(candidate, current, samples, self.margin, "recent flight data", airframe=self.airframe)
        metrics.update(flight.metrics or {})
        if not flight.passed:
            return Verdict(False, flight.reason, digest, metrics=metrics)
        return Verdict(
            True,
            f"error {metrics['candidate_error']:.3g} vs {metrics['current_error']:.3g} on {n} recent samples",
            digest,
            candidate,
            blob,
            metrics,
        )


class ModelLink:
    """Flight data out, model updates in; everything zenoh-facing of the autopilot."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        blob: bytes,
        model: LearnedModel,
        validator: ModelValidator,
        *,
        persist_path: Path | None = None,
        batch_steps: int = 100,
        notify=lambda severity, text: None,
        writer=None,
        revision_floor: int = 0,
        describe=dict,
    ):
        self.session, self.keys = session, keys
        self.blob, self.model = blob, model
        self.validator = validator
        self.persist_path = persist_path
        self.floor = max(revision_floor, read_bundle(blob).revision)
        self.floor_path = persist_path.with_name(FLOOR_FILE) if persist_path is not None else None
        self.writer = writer  # BackgroundWriter for the accepted bundle (None: write in place)
        self.notify = notify
        self.notices = NoticeThrottle(lambda severity, text: self.notify(severity, text))
        self._announcing: object | None = None  # the acceptance waiting for its bundle to reach the disk
        self.batch_steps = batch_steps
        self.describe = describe  # () -> metadata of each flight batch, asked once per batch
        self.recent = FlightRing(_RECENT_STEPS)
        self._batch: list[tuple] = []
        self.steps = 0
        self.batches_sent = 0
        self.rows_dropped = 0  # non-finite flight rows kept out of the batches
        self.accepted = 0
        self.rejected = 0
        self.last_verdict: Verdict | None = None
        self._previous: tuple[LearnedModel, bytes] | None = None
        self._worker: threading.Thread | None = None
        self._done: Verdict | None = None
        self._lock = threading.Lock()
        self._data_pub = session.declare_publisher(keys.flight_data, congestion_control=zenoh.CongestionControl.DROP)
        self._status_pub = session.declare_publisher(
            keys.model_status, congestion_control=zenoh.CongestionControl.BLOCK
        )
        self._updates = session.declare_subscriber(keys.model_update, zenoh.handlers.RingChannel(1))
        self._current = session.declare_queryable(keys.model_current, self._answer_current)
        self.presence = Presence(session, keys, "autopilot")
        self.learner = PeerWatch(session, keys, "learner")
        self._learner_state = "absent"

    # --- flight data (control thread) -------------------------------------------
    def record(self, step, cmd) -> None:
        row = flight_row(step, cmd)
        self.recent.append(row)
        self._batch.append(row)
        self.steps += 1
        if len(self._batch) >= self.batch_steps:
            self._publish_batch(self.describe())

    def _publish_batch(self, meta: dict) -> None:
        rows = np.array(self._batch)
        self._batch.clear()
        finite = np.isfinite(rows).all(axis=1)
        if not finite.all():  # a bundle carries finite numbers only
            self.rows_dropped += int((~finite).sum())
            rows = rows[finite]
            if not len(rows):
                return
        cols = {name: rows[:, i] for i, name in enumerate(COLUMNS)}
        self._data_pub.put(
            pack_flight_batch(cols, {**meta, "model": self.model.digest, "seq": self.batches_sent}, self.validator.key)
        )
        self.batches_sent += 1

    # --- model updates ----------------------------------------------------------
    def _answer_current(self, query) -> None:
        try:
            query.reply(self.keys.model_current, self.blob)
        except Exception:  # zenoh swallows callback exceptions: say it ourselves
            log.exception("answering a model/current query failed")

    def _validate(self, payload, recent: dict, armed: bool) -> None:
        size = len(payload)
        try:
            blob = bytes(payload.to_bytes())
            verdict = replace(self.validator.check(blob, self.model, recent, armed, self.floor), size_bytes=size)
        except Exception as exc:  # never let a bad bundle kill the worker silently
            log.exception("model validation failed")
            verdict = Verdict(False, f"validation error: {exc}", size_bytes=size)
        with self._lock:
            self._done = verdict

    def poll(self, armed: bool, step_index: int, time_s: float) -> LearnedModel | None:
        """Between two control steps: start validating a new update, or return an accepted model."""
        with self._lock:
            verdict, self._done = self._done, None
        if verdict is not None:
            self._worker = None
            return self._conclude(verdict, step_index, time_s)
        if self._worker is None:
            sample = self._updates.try_recv()
            if sample is not None:
                size = len(sample.payload)
                if size > MODEL_MAX_BYTES:
                    return self._conclude(
                        Verdict(
                            False,
                            f"update of {size} bytes is over the {MODEL_MAX_BYTES} byte limit: not read",
                            size_bytes=size,
                        ),
                        step_index,
                        time_s,
                    )
                self._worker = threading.Thread(
                    target=self._validate,
                    args=(sample.payload, self.recent.columns(), armed),
                    name="model-validation",
                    daemon=True,
                )
                self._worker.start()
        return None

    def _after_persisted(self, callback) -> None:
        """``callback(error)`` once the model and the revision floor last persisted are on disk."""
        if self.persist_path is None or self.writer is None:
            callback(None)  # nothing to keep, or written in place already
            return
        self.writer.when_written(
            self.persist_path,
            lambda first: self.writer.when_written(self.floor_path, lambda second: callback(first or second)),
        )

    def _persist(self) -> None:
        if self.persist_path is None:
            return
        floor = json.dumps({"revision_floor": self.floor}).encode()
        assert self.floor_path is not None  # beside persist_path
        if self.writer is not None:
            self.writer.submit(self.persist_path, self.blob)
            self.writer.submit(self.floor_path, floor)
        else:
            write_atomic(self.persist_path, self.blob)
            write_atomic(self.floor_path, floor)

    def _conclude(self, verdict: Verdict, step_index: int, time_s: float) -> LearnedModel | None:
        """Count and announce a verdict; an accepted model is swapped in now (returned for the controller)
        and announced once its bundle is on disk."""
        self.last_verdict = verdict
        status = {**verdict.as_dict(), "step": step_index, "time_s": time_s}
        short = verdict.digest[:8] or "?"
        log.info("model %s %s: %s", short, "accepted" if verdict.accepted else "rejected", verdict.reason)
        if not verdict.accepted:
            self.rejected += 1
            self._announce(status, "rejected", _WARNING, f"model {short} rejected: {verdict.reason}")
            return None
        self.accepted += 1
        self._previous = (self.model, self.blob)
        assert verdict.model is not None  # an accepted verdict carries its model
        self.model, self.blob = verdict.model, verdict.blob
        self.floor = max(self.floor, verdict.revision)
        self._persist()
        token = self._announcing = object()

        def saved(error: str | None) -> None:
            if self._announcing is not token:
                return  # refused by the vehicle since (refuse_last): that verdict went out instead
            self._announcing = None
            if error is not None:
                status["persisted"] = False
                self._announce(status, "accepted", _WARNING, f"model {short} accepted, flown, but not saved: {error}")
            else:
                self._announce(status, "accepted", _INFO, f"model {short} accepted")

        self._after_persisted(saved)
        return verdict.model

    def _announce(self, status: dict, kind: str, severity: int, text: str) -> None:
        status["current"] = self.model.digest
        status["revision_floor"] = self.floor
        self._status_pub.put(sign_json(status, self.validator.key))
        self.notices.say(kind, severity, text)

    def refuse_last(self, reason: str, step_index: int, time_s: float) -> None:
        """The vehicle could not fly the model just accepted: back to the previous one, and say so."""
        if self._previous is None:
            return
        self._announcing = None  # its acceptance is not announced: this refusal is
        digest = self.model.digest
        self.model, self.blob = self._previous
        self._previous = None
        self.accepted -= 1
        self._conclude(Verdict(False, reason, digest), step_index, time_s)
        self._persist()

    # --- presence ---------------------------------------------------------------
    def tick(self, now: float) -> None:
        if self.writer is not None:
            self.writer.deliver()  # acceptances whose bundle reached the disk
        self.notices.tick()
        self.presence.tick(now, {"model": self.model.digest, "steps": self.steps})
        state = self.learner.state(now)
        if state != self._learner_state:
            # a killed learner usually stops beating before its token is gone (hung, then absent): both are said
            if state == "alive":
                self.notify(_INFO, "learner connected")
            elif state == "absent":
                self.notify(_WARNING, "learner lost")
            elif self._learner_state == "alive":
                self.notify(_WARNING, "learner not responding")
            self._learner_state = state

    def stats(self) -> dict:
        return {
            "model": self.model.digest,
            "revision_floor": self.floor,
            "signed": self.validator.key is not None,
            "batches_sent": self.batches_sent,
            "rows_dropped": self.rows_dropped,
            "accepted": self.accepted,
            "rejected": self.rejected,
            "learner": self._learner_state,
            "last_verdict": self.last_verdict.as_dict() if self.last_verdict else None,
        }

    def close(self) -> None:
        if self._worker is not None:
            self._worker.join(timeout=5.0)
        undeclare_all(self._data_pub, self._status_pub, self._updates, self._current)
        self.presence.close()
        self.learner.close()


def load_revision_floor(persisted_model: Path) -> int:
    """The newest revision accepted in this state directory (0 if none). A damaged file is an error:
    forgetting it would let an older bundle be replayed."""
    path = persisted_model.with_name(FLOOR_FILE)
    if not path.exists():
        return 0
    try:
        floor = json.loads(path.read_text())["revision_floor"]
        if type(floor) is not int or floor < 0:
            raise ValueError(f"{floor!r} is not a revision")
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise MorphError(
            f"{path} is unreadable ({exc}); remove it (and {persisted_model.name}) to start over"
        ) from None
    return floor


def _read_model(path: Path, key: bytes | None) -> tuple[bytes, int, LearnedModel]:
    size = Path(path).stat().st_size
    if size > MODEL_MAX_BYTES:
        raise BundleError(f"{size} bytes is over the {MODEL_MAX_BYTES} byte limit for a model")
    blob = Path(path).read_bytes()
    b = read_bundle(blob, key)
    return blob, b.revision, candidate_model(b.meta, b.arrays, b.digest)


def load_initial_model(
    explicit: Path | None,
    persisted: Path | None,
    default: Path,
    key: bytes | None,
    validator: ModelValidator | None = None,
    floor: int = 0,
) -> tuple[bytes, LearnedModel, str]:
    """(blob, model, where from): --model, else the last accepted model, else the shipped one.

    With a ``validator`` each must be flyable (:meth:`ModelValidator.flyable`) against the shipped model
    as the current one: a failing --model is an error (MorphError, one line), a failing last accepted
    model is skipped with a warning. A --model older than ``floor`` (the newest revision accepted in
    the state directory) is a replay, refused too.
    """
    reference = None
    if validator is not None:
        try:
            reference = _read_model(default, None)[2]
        except (OSError, BundleError) as exc:
            log.warning("the shipped model %s is unusable as the reference (%s): start checks without it", default, exc)
    candidates = [(explicit, "--model")] if explicit else []
    if persisted is not None and persisted.exists():
        candidates.append((persisted, "last accepted model"))
    candidates.append((default, "shipped default model"))
    problems = []
    for path, origin in candidates:
        try:
            blob, revision, model = _read_model(path, key)
            if origin == "--model" and revision < floor:
                raise BundleError(
                    f"revision {revision} is older than {floor}, the newest accepted in this state "
                    f"directory (a replay; remove "
                    f"{Path(persisted).with_name(FLOOR_FILE) if persisted else FLOOR_FILE} to go back "
                    "on purpose)"
                )
            if validator is not None:
                verdict = validator.flyable(model, reference if origin != "shipped default model" else None)
                if not verdict.passed:
                    if origin == "shipped default model":
                        log.warning(
                            "the shipped default model fails a check (%s): flown as the last resort", verdict.reason
                        )
                    else:
                        raise BundleError(f"not flyable: {verdict.reason}")
            return blob, model, f"{origin} {path}"
        except (OSError, BundleError) as exc:
            if origin == "--model":
                raise MorphError(f"--model {path}: {exc}") from None
            problems.append(f"{origin} {path}: {exc}")
            log.warning("cannot use %s %s: %s", origin, path, exc)
    raise MorphError("no usable model: " + "; ".join(problems))
