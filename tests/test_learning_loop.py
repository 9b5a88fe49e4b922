"""The learning loop: validation of model updates, the learner's buffers and adaptation, and the
whole loop over zenoh between live processes (autopilot, plant, learner) on free loopback ports."""

from __future__ import annotations

import json
import os
import signal
import threading
from contextlib import contextmanager

import numpy as np
import pytest
import zenoh
from conftest import PATIENCE_S, eventually, patient

from autopilot import DEFAULT_AIRFRAME, data_path
from autopilot.controllers import FlightTarget
from autopilot.controllers.lqr import LqrFixedSpan
from autopilot.flightlog import COLUMNS, flight_row, load_flight_log
from autopilot.learning.bundle import pack_bundle, unpack_bundle
from autopilot.learning.bus import Keys, listening_locators, zenoh_config
from autopilot.learning.defaults import default_bundle_path
from autopilot.learning.learner import Learner, LearnerConfig, SpanBuffers
from autopilot.learning.model import LearnedModel
from autopilot.model_link import ModelValidator
from autopilot.trim_cache import TrimCache
from morph_core.airframe import load_airframe
from morph_core.simlink import ActuatorCommand
from sitl_plant.plant import Plant
from sitl_plant.settings import load_settings

# A learner process imports torch and opens zenoh before it is heard: seconds on an idle machine,
# tens of seconds beside other CPU-heavy jobs. Every wait below is a deadline, not a speed check.
LEARNER_START_S = PATIENCE_S


@pytest.fixture(scope="module")
def design():
    return load_airframe(data_path(DEFAULT_AIRFRAME))


@pytest.fixture(scope="module")
def shipped():
    blob = default_bundle_path().read_bytes()
    meta, arrays, digest = unpack_bundle(blob)
    return blob, meta, arrays, LearnedModel(meta, arrays, digest)


def fly(airframe, design, xi: float, seconds: float, seed: int = 0) -> dict[str, np.ndarray]:
    """An excited in-process flight under LQR at a fixed span ratio ξ, as flight-log columns."""
    plant = Plant(airframe, load_settings().with_changes(xi_fixed=xi, seed=seed))
    ctl = LqrFixedSpan(TrimCache(design), xi=xi)
    ctl.set_target(FlightTarget(40.0, 5000.0, xi))
    rng = np.random.default_rng(seed)
    rows, offset = [], (0.0, 0.0)
    for k in range(int(seconds * 100)):
        s = plant.sample()
        if k % 50 == 0:
            offset = (rng.normal(0, 0.02), rng.normal(0, 5.0))
        c = ctl.command(s.state)
        cmd = ActuatorCommand(c.elevator_rad + offset[0], c.throttle_pct + offset[1], xi)
        rows.append(flight_row(s, cmd))
        plant.set_demand(cmd)
        plant.step()
    data = np.array(rows[1:])  # the first sample has no actuator position yet
    return {c: data[:, i] for i, c in enumerate(COLUMNS)}


@pytest.fixture(scope="module")
def flight(airframe, design):
    return fly(airframe, design, 0.2, 40.0)


def scrambled(meta, arrays, factor=3.0) -> bytes:
    bad = dict(arrays)
    bad["a"] = arrays["a"] * factor
    return pack_bundle({**meta, "note": "scrambled"}, bad)


# --- validation ----------------------------------------------------------------


def test_validator_rejects_bad_bundles_with_a_reason(design, shipped, flight):
    blob, meta, arrays, model = shipped
    v = ModelValidator(design)
    tampered = bytearray(blob)
    tampered[-10] ^= 0xFF
    verdict = v.check(bytes(tampered), model, flight, armed=True)
    assert not verdict.accepted and "SHA-256" in verdict.reason
    truncated = v.check(blob[: len(blob) // 2], model, flight, armed=True)
    assert not truncated.accepted and truncated.reason
    assert v.check(blob, model, flight, armed=True).reason == "same model as the current one"
    # on the ground the validation set judges; in flight a change of coefficients only (an online
    # adaptation's kind) is judged on the recent flight instead, and is refused there just the same
    worse = v.check(scrambled(meta, arrays), model, flight, armed=False)
    assert not worse.accepted and "less accurate on the current model's validation set" in worse.reason
    assert worse.metrics["validation"]["candidate_error"] > worse.metrics["validation"]["current_error"] * 1.1
    worse = v.check(scrambled(meta, arrays), model, flight, armed=True)
    assert not worse.accepted and "less accurate on recent flight data" in worse.reason
    assert "skipped" in worse.metrics["validation"]
    # A current model without a validation set (an older bundle): the recent flight data still judge.
    old = {k: a for k, a in arrays.items() if not k.startswith("validation.")}
    older_model = LearnedModel(meta, old, "older")
    worse = v.check(scrambled(meta, old), older_model, flight, armed=True)
    assert not worse.accepted and "less accurate on recent flight data" in worse.reason
    assert worse.metrics["candidate_error"] > worse.metrics["current_error"] * 1.1


def test_validator_accepts_an_equally_good_model_and_needs_data_in_flight(design, shipped, flight):
    _, meta, arrays, model = shipped
    v = ModelValidator(design, margin=0.1)
    same_but_new = pack_bundle({**meta, "note": "re-signed"}, arrays)
    ok = v.check(same_but_new, model, flight, armed=True)
    assert ok.accepted and ok.model is not None and ok.metrics["samples"] > 1000
    short = {k: c[:300] for k, c in flight.items()}
    assert not v.check(same_but_new, model, short, armed=True).accepted
    assert v.check(same_but_new, model, short, armed=False).accepted


def test_validator_requires_the_signature_when_a_key_is_set(design, shipped, flight):
    _, meta, arrays, model = shipped
    v = ModelValidator(design, key=b"shared-secret")
    unsigned = pack_bundle({**meta, "note": "x"}, arrays)
    assert not v.check(unsigned, model, flight, armed=False).accepted
    signed = pack_bundle({**meta, "note": "x"}, arrays, key=b"shared-secret")
    assert v.check(signed, model, flight, armed=False).accepted


# --- learner -----------------------------------------------------------------------


def test_span_buffers_bin_cap_and_survive_a_restart(tmp_path, flight):
    bins = np.array([0.0, 0.2, 0.4])
    b = SpanBuffers(bins, capacity=1000, directory=tmp_path)
    mixed = {k: v[:1500].copy() for k, v in flight.items()}
    mixed["span"][:500] = 0.41
    counts = b.add(mixed)
    assert counts.tolist() == [0, 1000, 500]
    assert len(b.rows(1)) == 1000 and len(b.rows(2)) == 500
    again = SpanBuffers(bins, capacity=1000, directory=tmp_path)
    assert np.array_equal(again.rows(1), b.rows(1)) and again.received.tolist() == [0, 1000, 500]


def test_online_adaptation_proposes_a_better_model_for_this_flight(design, shipped, flight, airframe):
    _, meta, arrays, model = shipped
    learner = Learner(design, (meta, arrays, model.digest), LearnerConfig(adapt_every=1000, adapt_window=2000))
    proposals = []
    for i in range(0, 2000, 100):
        proposals += learner.add_batch({k: v[i : i + 100] for k, v in flight.items()})
    assert len(proposals) == 2 and learner.adaptations == 2
    later = {k: v[2000:] for k, v in flight.items()}  # data the adaptation never saw
    verdict = ModelValidator(design, min_samples=500).check(proposals[-1], model, later, armed=True)
    assert verdict.accepted, verdict.reason
    assert verdict.metrics["candidate_error"] < verdict.metrics["current_error"]
    meta2, arrays2, _ = unpack_bundle(proposals[-1])
    assert meta2["update"]["kind"] == "online adaptation" and meta2["update"]["parent"] == model.digest
    # the whole span map refitted, kept as the bundle's own map: the a_k lie on the new line, so the line
    # refitted through them at load is that line, and every span's a moved with it
    adapted = LearnedModel(meta2, arrays2)
    assert adapted.span_map == model.span_map == "affine" and meta2["update"]["span_map"] == "affine"
    for k, xi in enumerate(model.xi):
        assert np.allclose(adapted.a_at(xi), arrays2["a"][k], rtol=1e-9, atol=1e-12)
    assert not np.allclose(arrays2["a"][-1], arrays["a"][-1])  # a span far from the flown 0.2 moved too


def test_the_learner_takes_batches_of_an_older_autopilot_and_batches_that_keep_nothing(design, shipped, flight):
    """No specific-force columns: buffered, adapted from the derivative. A batch whose samples all sit
    next to input steps: no proposal and no error (it used to end in an einsum error)."""
    _, meta, arrays, model = shipped
    learner = Learner(design, (meta, arrays, model.digest), LearnerConfig(adapt_every=1000, adapt_window=2000))
    old = {k: v for k, v in flight.items() if not k.startswith("accel_")}
    proposals = []
    for i in range(0, 2000, 100):
        proposals += learner.add_batch({k: v[i : i + 100] for k, v in old.items()})
    assert len(proposals) == 2
    cols = learner.buffers.columns(int(np.argmin(abs(model.xi - 0.2))))
    assert "accel_x_m_s2" not in cols and len(cols["time_s"]) == 2000
    jumpy = {k: v[2000:3200].copy() for k, v in flight.items()}
    jumpy["elevator_rad"] += np.where(np.arange(1200) % 4 < 2, 0.05, -0.05)
    fresh = Learner(design, (meta, arrays, model.digest), LearnerConfig(adapt_every=1000, adapt_window=2000))
    assert fresh.add_batch(jumpy) == [] and fresh.adaptations == 0


def test_retraining_on_buffered_data_gives_a_loadable_bundle(design, shipped, flight, airframe):
    _, meta, arrays, model = shipped
    learner = Learner(
        design, (meta, arrays, model.digest), LearnerConfig(retrain_min_samples=500, classifier_iterations=5)
    )
    learner.add_batch(flight)
    with pytest.raises(Exception, match="two spans"):
        learner.retrain(iterations=3)
    learner.add_batch(fly(airframe, design, 0.6, 12.0, seed=1))
    blob = learner.retrain(iterations=3)
    new = LearnedModel(*unpack_bundle(blob))
    assert sorted(new.xi.tolist()) == [0.2, 0.6] and new.meta["update"]["kind"] == "retrain"


# --- the live loop --------------------------------------------------------------------


class Bus:
    """A test's own zenoh session on the autopilot's endpoint, collecting model verdicts."""

    def __init__(self, locators):
        self.session = zenoh.open(zenoh_config(connect=tuple(locators)))
        self.keys = Keys(1)
        self.status: list[dict] = []
        self._sub = self.session.declare_subscriber(
            self.keys.model_status, lambda s: self.status.append(json.loads(s.payload.to_string()))
        )

    def query(self, key: str, timeout_s: float = 60.0):
        """The first reply to ``key`` (None if none came within ``timeout_s``: the get returns as soon as
        the one queryable has answered, so this only bounds a lost reply)."""
        q = self.session.declare_querier(key, timeout=timeout_s)
        try:
            assert wait_for(lambda: q.matching_status.matching), f"nobody answers {key}"
            replies = [r.ok.payload.to_bytes() for r in q.get() if r.ok is not None]
        finally:
            q.undeclare()
        return bytes(replies[0]) if replies else None

    def learner_status(self) -> dict:
        reply = self.query(self.keys.learner_status)
        return json.loads(reply) if reply else {}

    def publish_update(self, blob: bytes) -> None:
        pub = self.session.declare_publisher(self.keys.model_update, congestion_control=zenoh.CongestionControl.BLOCK)
        assert wait_for(lambda: pub.matching_status.matching), "the autopilot does not subscribe to updates"
        pub.put(blob)
        pub.undeclare()

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()


wait_for = eventually


@contextmanager
def reading(client):
    """``client`` goes on reading its socket while the block waits on something else (a process that a
    loaded machine starts slowly): unread, the socket's buffer fills with telemetry and the kernel drops
    what the vehicle sends next, a one-off STATUSTEXT like "learner connected" with it."""
    stop = threading.Event()

    def pump() -> None:
        while not stop.is_set():
            client.recv(None, 0.2)

    thread = threading.Thread(target=pump, name="read-while-waiting", daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()


@pytest.fixture
def loop(tmp_path):
    from gcs_tools import Sitl
    from gcs_tools.sitl.launch import LearnerProcess

    log_path = tmp_path / "flight.csv"
    sitl = Sitl(autopilot_args=["--flight-log", str(log_path)])
    patient(sitl)
    started = []

    def learner(*args):
        with reading(sitl.client):
            p = LearnerProcess(sitl.autopilot.zenoh_locators, "--adapt-every", "3", "--retrain-every", "0", *args)
        started.append(p)
        return p

    bus = Bus(sitl.autopilot.zenoh_locators)
    try:
        yield sitl, learner, bus, log_path
    finally:
        bus.close()
        for p in started:
            p.stop()
        sitl.stop()


@pytest.mark.process
def test_flight_data_reaches_the_learner_and_updates_swap_without_a_missed_step(loop):
    sitl, learner, bus, log_path = loop
    learner()
    sitl.client.arm()
    assert wait_for(lambda: bus.learner_status().get("batches", 0) >= 20), "no flight data at the learner"
    assert wait_for(lambda: any(s["accepted"] for s in bus.status)), f"no update accepted: {bus.status}"
    accepted = next(s for s in bus.status if s["accepted"])
    assert unpack_bundle(bus.query(bus.keys.model_current))[2] != default_digest(), (
        "model/current still serves the initial model"
    )
    sitl.client.disarm(force=True)
    sitl.autopilot.stop()
    t = load_flight_log(log_path)["time_s"]
    assert 0 < accepted["step"] < len(t)
    steps = np.diff(t)
    # every physics step got its command, before, at and after the swap
    assert np.allclose(steps, 0.01, atol=1e-6), (
        f"gaps in the control record at {np.flatnonzero(abs(steps - 0.01) > 1e-6)}"
    )
    assert (sitl.state_dir / "model.morph").exists()


def default_digest() -> str:
    return unpack_bundle(default_bundle_path().read_bytes())[2]


@pytest.mark.process
def test_a_bad_update_is_rejected_and_reported_while_the_flight_goes_on(loop):
    sitl, _, bus, _ = loop
    sitl.client.arm()
    blob = default_bundle_path().read_bytes()
    meta, arrays, _ = unpack_bundle(blob)
    # enough flight behind us (simulated time, however loaded the machine) for the in-flight comparison
    assert sitl.client.recv("ATTITUDE", PATIENCE_S, cond=lambda m: m.time_boot_ms > 40_000) is not None
    bus.publish_update(scrambled(meta, arrays))
    assert wait_for(lambda: bus.status), "no verdict on the update"
    verdict = bus.status[-1]
    assert not verdict["accepted"] and "less accurate" in verdict["reason"]
    assert sitl.client.wait_statustext("rejected", PATIENCE_S)
    tampered = bytearray(blob)
    tampered[len(tampered) // 2] ^= 0x01
    bus.publish_update(bytes(tampered))
    assert wait_for(lambda: len(bus.status) >= 2)
    assert not bus.status[-1]["accepted"]
    assert unpack_bundle(bus.query(bus.keys.model_current))[2] == default_digest()
    hb = sitl.client.wait_heartbeat(PATIENCE_S)
    assert hb.base_mode & 128, "disarmed by a bad model update"
    t0 = sitl.client.recv("SYSTEM_TIME", PATIENCE_S).time_boot_ms
    # half a second more of the vehicle's own time: the flight goes on
    assert sitl.client.recv("SYSTEM_TIME", PATIENCE_S, cond=lambda m: m.time_boot_ms > t0 + 500) is not None, (
        "the flight stopped"
    )


@pytest.mark.process
@pytest.mark.slow
def test_killing_and_restarting_the_learner_does_not_disturb_the_autopilot(loop):
    sitl, learner, bus, _ = loop
    first = learner()
    sitl.client.arm()
    assert sitl.client.wait_statustext("learner connected", LEARNER_START_S)
    assert wait_for(lambda: bus.learner_status().get("batches", 0) > 5, LEARNER_START_S)
    os.kill(first.proc.pid, signal.SIGKILL)
    first.proc.wait()
    assert sitl.client.wait_statustext("learner lost", PATIENCE_S)
    hb = sitl.client.wait_heartbeat(PATIENCE_S)
    assert hb.base_mode & 128 and sitl.autopilot.alive()
    t0 = sitl.client.recv("SYSTEM_TIME", PATIENCE_S).time_boot_ms
    second = learner()
    assert "the vehicle's" in second.banner
    assert sitl.client.wait_statustext("learner connected", LEARNER_START_S)
    assert wait_for(lambda: bus.learner_status().get("batches", 0) > 5, LEARNER_START_S), (
        "data stopped after the restart"
    )
    assert sitl.client.recv("SYSTEM_TIME", PATIENCE_S, cond=lambda m: m.time_boot_ms > t0) is not None
    assert sitl.client.wait_heartbeat(PATIENCE_S).base_mode & 128


@pytest.mark.process
def test_through_a_router_with_the_ground_tools(tmp_path, capsys):
    """Autopilot and learner each join only a router (as on two machines); morph-gcs talks to it too."""
    from gcs_tools import Sitl
    from gcs_tools.cli import main as gcs
    from gcs_tools.sitl.launch import LearnerProcess

    with zenoh.open(zenoh_config(mode="router")) as router:
        endpoint = listening_locators(router)[0]
        sitl = Sitl(autopilot_args=["--zenoh-connect", endpoint])
        patient(sitl)
        learner = None
        try:
            learner = LearnerProcess([endpoint], "--adapt-every", "1000", "--retrain-every", "0")
            assert "the vehicle's" in learner.banner
            sitl.client.arm()
            assert gcs(["model", "current", "--zenoh", endpoint, "--out", str(tmp_path / "m.morph")]) == 0
            assert unpack_bundle((tmp_path / "m.morph").read_bytes())[2] == default_digest()
            # enough flight behind us (simulated time, however loaded the machine) for the in-flight comparison
            assert sitl.client.recv("ATTITUDE", PATIENCE_S, cond=lambda m: m.time_boot_ms > 15_000) is not None
            capsys.readouterr()
            meta, arrays, _ = unpack_bundle(default_bundle_path().read_bytes())
            (tmp_path / "bad.morph").write_bytes(scrambled(meta, arrays))
            assert gcs(["model", "push", str(tmp_path / "bad.morph"), "--zenoh", endpoint]) == 1
            assert "rejected: less accurate" in capsys.readouterr().out
            assert gcs(["learner", "status", "--zenoh", endpoint, "--json"]) == 0
            assert json.loads(capsys.readouterr().out)["batches"] > 0
        finally:
            if learner is not None:
                learner.stop()
            sitl.stop()
    assert gcs(["--timeout", "0.5", "learner", "status", "--zenoh", endpoint]) == 2


def test_an_update_the_vehicle_cannot_fly_is_rolled_back(tmp_path, design, shipped):
    from autopilot.model_link import ModelLink, Verdict

    blob, meta, arrays, model = shipped
    new_blob = pack_bundle({**meta, "note": "new"}, arrays)
    new_model = LearnedModel(*unpack_bundle(new_blob))
    with zenoh.open(zenoh_config()) as s:
        seen = []
        sub = s.declare_subscriber(Keys(1).model_status, lambda smp: seen.append(json.loads(smp.payload.to_string())))
        link = ModelLink(s, Keys(1), blob, model, ModelValidator(design), persist_path=tmp_path / "model.morph")
        try:
            assert link._conclude(Verdict(True, "ok", new_model.digest, new_model, new_blob), 10, 0.1) is new_model
            assert (tmp_path / "model.morph").read_bytes() == new_blob
            link.refuse_last("not usable by the controller csdre_paper", 11, 0.11)
            assert link.model is model and link.blob == blob
            assert (tmp_path / "model.morph").read_bytes() == blob
            assert wait_for(lambda: len(seen) == 2)
            assert seen[1]["accepted"] is False and seen[1]["digest"] == new_model.digest
            assert seen[1]["current"] == model.digest and link.stats()["accepted"] == 0
        finally:
            link.close()
            sub.undeclare()
