"""A model must be flyable before it is flown: every kind of bad bundle refused at start and over zenoh,
a good one accepted; the learner never proposes what the vehicle would refuse; retrains are spaced."""

from __future__ import annotations

import json
import logging
import os
import threading
import warnings

import numpy as np
import pytest
import zenoh
from test_model_security import design, shipped  # noqa: F401  (fixtures: the autopilot's airframe, the shipped model)

from autopilot.flyable import ControllerCheck
from autopilot.learning import acceptance
from autopilot.learning.bundle import BundleError, pack_bundle, read_bundle, unpack_bundle
from autopilot.learning.bus import Keys, zenoh_config
from autopilot.learning.defaults import default_bundle_path
from autopilot.learning.learner import Learner, LearnerConfig
from autopilot.learning.learner_node import LearnerNode, lower_thread_priority
from autopilot.learning.model import LearnedModel
from autopilot.model_link import FLOOR_FILE, MODEL_MAX_BYTES, ModelLink, ModelValidator, load_initial_model
from autopilot.params import CONTROLLERS, ParamStore
from gcs_tools.bench.bundle_corpus import KINDS, VEHICLE_PARAMS, bad_bundles, good_bundle
from morph_core.errors import MorphError

KEY = b"acceptance tests: the loop key"


def _params(tmp_path, *assignments: str) -> ParamStore:
    params = ParamStore(tmp_path / "params.json")
    for a in assignments:
        name, value = a.split("=")
        params.set(name, float(value))
    return params


@pytest.fixture()
def corpus(shipped):
    """(the vehicle's current blob and model, every bad kind, a good bundle)."""
    meta, arrays = shipped
    older = pack_bundle({**meta, "note": "older"}, arrays, KEY)
    current = pack_bundle({**meta, "note": "current"}, arrays, KEY)
    return (
        current,
        LearnedModel(*unpack_bundle(current, KEY)),
        bad_bundles(meta, arrays, KEY, older),
        good_bundle(meta, arrays, KEY),
    )


def test_the_shipped_model_carries_a_bounded_validation_set_and_passes_every_check(design, shipped, tmp_path):
    meta, arrays = shipped
    model = LearnedModel(meta, arrays)
    val = acceptance.validation_set(model)
    assert val is not None and len(val["x"]) == 6 * acceptance.VALIDATION_PER_SPAN
    assert sorted(np.unique(val["xi"]).round(6).tolist()) == [0.0, 0.2, 0.4, 0.6, 0.8, 1.0]
    assert default_bundle_path().stat().st_size < MODEL_MAX_BYTES / 4
    env = acceptance.Envelope(design)
    assert len(env.x) == 4 * 3 * 6
    check = acceptance.offline_verdict(model, model, env)
    assert check.passed, check.reason
    # held-out data, not training data: the error on it is that of the README's held-out table
    assert 0.001 < check.metrics["validation"]["current_error"] < 0.01
    assert ControllerCheck(_params(tmp_path, *VEHICLE_PARAMS), design)(model).passed


def test_every_bad_kind_is_refused_over_the_link_and_a_good_one_accepted(design, corpus, tmp_path):
    current, model, bad, good = corpus
    v = ModelValidator(design, KEY, controller_check=ControllerCheck(_params(tmp_path, *VEHICLE_PARAMS), design))
    floor = read_bundle(current).revision
    assert set(bad) == set(KINDS)
    expected = {
        "tampered": "SHA-256",
        "truncated": "SHA-256",
        "nan": "non-finite",
        "wrong shapes": "shape",
        "pickle": "pickle",
        "1e300 weights": "absurd weights",
        "1e30 weights": "absurd weights",
        "absurd drift": "beyond the physical bound",
        "fewer spans": "fewer than the current",
        "narrower span range": "narrower than the current",
        "worse on validation": "validation set",
        "replayed older revision": "not newer",
        "unsigned with a key set": "not signed",
        "controller cannot solve": "classifier",
    }
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no arithmetic overflows into warnings either
        for kind, blob in bad.items():
            if kind == "oversized":
                assert len(blob) > MODEL_MAX_BYTES  # refused unread by the link: see the test below
                continue
            verdict = v.check(blob, model, None, armed=False, floor=floor)
            assert not verdict.accepted, kind
            assert expected[kind] in verdict.reason, (kind, verdict.reason)
        ok = v.check(good, model, None, armed=False, floor=floor)
    assert ok.accepted, ok.reason
    assert ok.metrics["validation"]["candidate_error"] == ok.metrics["validation"]["current_error"]


def test_every_bad_kind_is_refused_as_model_at_start_and_a_failing_last_model_falls_back(
    design, corpus, tmp_path, caplog
):
    current, _, bad, good = corpus
    validator = ModelValidator(
        design, KEY, controller_check=ControllerCheck(_params(tmp_path, *VEHICLE_PARAMS), design)
    )
    floor = read_bundle(current).revision
    signed_default = tmp_path / "shipped_signed.morph"
    signed_default.write_bytes(current)
    for kind, blob in bad.items():
        path = tmp_path / f"{kind.replace(' ', '_')}.morph"
        path.write_bytes(blob)
        with pytest.raises(MorphError, match="--model") as info:
            load_initial_model(path, None, signed_default, KEY, validator, floor)
        assert "\n" not in str(info.value)
    (tmp_path / "good.morph").write_bytes(good)
    _, model, origin = load_initial_model(tmp_path / "good.morph", None, signed_default, KEY, validator, floor)
    assert origin.startswith("--model") and model.digest == read_bundle(good).digest
    # A last accepted model that fails now is skipped with a warning: the shipped one flies.
    persisted = tmp_path / "state" / "model.morph"
    persisted.parent.mkdir()
    persisted.write_bytes(bad["fewer spans"])
    with caplog.at_level(logging.WARNING):
        _, model, origin = load_initial_model(None, persisted, signed_default, KEY, validator, floor)
    assert origin.startswith("shipped default model") and "fewer than" in caplog.text


def test_an_oversized_update_is_refused_unread_by_the_link(design, corpus):
    current, model, bad, _ = corpus
    with zenoh.open(zenoh_config()) as s:
        link = ModelLink(s, Keys(1), current, model, ModelValidator(design, KEY))
        try:
            with s.declare_publisher(Keys(1).model_update) as pub:
                pub.put(bad["oversized"])
                for _ in range(200):
                    if link.poll(False, 0, 0.0) is None and link.rejected:
                        break
                    threading.Event().wait(0.01)
            assert link.rejected == 1 and "limit: not read" in link.last_verdict.reason
            assert link.model is model
        finally:
            link.close()


def test_every_refused_update_gets_a_verdict_the_oversized_one_by_its_size(design, corpus):
    """The sender of an update refused unread (no digest can be computed without reading it) recognizes
    its verdict by the size it carries."""
    from gcs_tools.learning.bus_tools import verdict, verdict_is_for

    current, model, bad, _ = corpus
    blob = bad["oversized"]
    got = []
    with zenoh.open(zenoh_config()) as s:
        link = ModelLink(s, Keys(1), current, model, ModelValidator(design, KEY))
        sub = s.declare_subscriber(
            Keys(1).model_status, lambda sample: got.append(verdict(bytes(sample.payload.to_bytes()), KEY))
        )
        try:
            with s.declare_publisher(Keys(1).model_update) as pub:
                pub.put(blob)
                for _ in range(300):
                    link.poll(False, 0, 0.0)
                    if got:
                        break
                    threading.Event().wait(0.01)
        finally:
            sub.undeclare()
            link.close()
    assert len(got) == 1 and got[0]["accepted"] is False and "limit: not read" in got[0]["reason"]
    assert got[0]["digest"] == "" and got[0]["size_bytes"] == len(blob)
    own_digest = read_bundle(bad["fewer spans"]).digest  # any digest the sender computed itself
    assert verdict_is_for(got[0], own_digest, len(blob)) and not verdict_is_for(got[0], own_digest, len(blob) + 1)
    assert verdict_is_for({"digest": own_digest}, own_digest, 1) and not verdict_is_for({"digest": "x"}, own_digest, 1)


def test_an_acceptance_is_announced_only_once_the_bundle_is_on_disk(design, corpus, tmp_path, monkeypatch):
    from test_acknowledged import HeldDisk

    from autopilot.model_link import FLOOR_FILE
    from gcs_tools.learning.bus_tools import verdict
    from morph_core.atomic import BackgroundWriter

    current, model, _, good = corpus
    disk = HeldDisk(monkeypatch)
    writer = BackgroundWriter()
    got, texts = [], []
    persist = tmp_path / "state" / "model.morph"
    with zenoh.open(zenoh_config()) as s:
        link = ModelLink(
            s,
            Keys(1),
            current,
            model,
            ModelValidator(design, KEY),
            persist_path=persist,
            writer=writer,
            notify=lambda sev, text: texts.append(text),
        )
        sub = s.declare_subscriber(
            Keys(1).model_status, lambda sample: got.append(verdict(bytes(sample.payload.to_bytes()), KEY))
        )
        try:
            with s.declare_publisher(Keys(1).model_update) as pub:
                pub.put(good)
                flown = None
                for _ in range(3000):
                    flown = link.poll(False, 0, 0.0) or flown
                    if flown is not None:
                        break
                    threading.Event().wait(0.01)
            assert flown is not None, "the good bundle was not accepted"
            link.tick(0.0)
            threading.Event().wait(0.3)
            assert got == [] and texts == [] and not persist.exists(), "announced before it was stored"
            disk.release()
            assert writer.flush(5.0)
            for _ in range(3):  # the floor file's callback comes on the next delivery
                link.tick(0.0)
            for _ in range(100):
                if got:
                    break
                threading.Event().wait(0.02)
            assert [v["accepted"] for v in got] == [True] and texts == [f"model {flown.digest[:8]} accepted"]
            assert persist.read_bytes() == good and (persist.parent / FLOOR_FILE).exists()
        finally:
            sub.undeclare()
            link.close()
            writer.close()


def test_verdict_notices_do_not_flood_ground_stations():
    from autopilot.model_link import NoticeThrottle

    said, clock = [], [0.0]
    n = NoticeThrottle(lambda sev, text: said.append(text), interval_s=60.0, clock=lambda: clock[0])
    for k in range(5):  # an update every 5 s: the first is said at once
        n.say("accepted", 6, f"model m{k} accepted")
        clock[0] += 5.0
        n.tick()
    n.say("rejected", 4, "model r0 rejected: less accurate")
    assert said == ["model m0 accepted", "model r0 rejected: less accurate"]
    clock[0] = 61.0
    n.tick()  # what was held back is said once its minute is over
    assert said[-1] == "model m4 accepted (3 more accepted before it)"
    clock[0] = 70.0
    n.say("accepted", 6, "model m5 accepted")
    clock[0] = 122.0
    n.say("accepted", 6, "model m6 accepted")
    assert said[-1] == "model m6 accepted (1 more accepted since the last notice)"


def test_old_bundles_without_a_validation_set_still_load_and_a_candidate_must_carry_it(design, shipped):
    meta, arrays = shipped
    old_arrays = {k: a for k, a in arrays.items() if not k.startswith("validation.")}
    old = LearnedModel(meta, old_arrays, "old")
    env = acceptance.Envelope(design)
    assert acceptance.validation_set(old) is None
    assert acceptance.offline_verdict(old, old, env).passed, "no validation set: no validation check"
    new = LearnedModel(meta, arrays, "new")
    assert acceptance.offline_verdict(new, old, env).passed
    dropped = acceptance.offline_verdict(old, new, env)
    assert not dropped.passed and "no validation set" in dropped.reason
    broken = LearnedModel(meta, {**arrays, "validation.y": arrays["validation.y"][:, :3]}, "broken")
    assert "validation set shapes" in acceptance.offline_verdict(broken, new, env).reason


def test_a_chain_of_updates_cannot_drift_margin_by_margin_from_the_validation_sets_own_model(design, shipped):
    meta, arrays = shipped
    current = LearnedModel(meta, arrays, "current")
    anchor = acceptance.anchor_error(current)
    val = acceptance.validation_set(current)
    assert anchor == pytest.approx(
        acceptance.as_flown_error(current, val["x"], val["xi"], val["y"], current), rel=1e-9
    ), "the shipped model records its own error on its set"
    rng = np.random.default_rng(3)
    direction = rng.standard_normal(arrays["a"].shape)

    def nudged(base_meta, t):
        return LearnedModel(base_meta, {**arrays, "a": arrays["a"] * (1.0 + t * direction)}, f"t={t}")

    def error(model):
        return acceptance.as_flown_error(model, val["x"], val["xi"], val["y"], current)

    # t such that the error is 1.06x and 1.13x the anchor (the error grows with |t|)
    ts = np.linspace(0.0, 5e-4, 101)
    ratios = np.array([error(nudged(meta, t)) / anchor for t in ts])
    t1, t2 = ts[np.argmax(ratios > 1.06)], ts[np.argmax(ratios > 1.13)]
    step1 = nudged(meta, t1)
    assert acceptance.check_validation(step1, current, 0.1).passed
    step2 = nudged(meta, t2)
    assert error(step2) < error(step1) * 1.1, "within the margin of the last step"
    refused = acceptance.check_validation(step2, step1, 0.1)
    assert not refused.passed and "the set's own model" in refused.reason
    unanchored = {**meta, "validation": {k: v for k, v in meta["validation"].items() if k != "error"}}
    assert acceptance.check_validation(step2, nudged(unanchored, t1), 0.1).passed, (
        "without an anchor only the last step counts (older bundles)"
    )


def test_drift_overflow_is_a_reason_not_a_warning(design, shipped):
    meta, arrays = shipped
    env = acceptance.Envelope(design)
    with pytest.raises(BundleError, match="absurd"):
        acceptance.candidate_model(meta, {**arrays, "a": arrays["a"] * 1e300})
    # Past the magnitude check (built directly): the drift itself overflows, and says so.
    with np.errstate(all="ignore"):
        huge = LearnedModel(
            meta, {**arrays, "phi.3.weight": arrays["phi.3.weight"] * 1e200, "a": arrays["a"] * 1e200}, "huge"
        )
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check = acceptance.check_drift(huge, env)
    assert not check.passed and ("overflow" in check.reason or "not finite" in check.reason), check.reason


def test_the_learner_withholds_what_the_vehicle_would_refuse(design, shipped, corpus):
    meta, arrays = shipped
    learner = Learner(design, (meta, arrays, "base"), LearnerConfig())
    _, _, bad, good = corpus
    for kind in ("fewer spans", "narrower span range", "worse on validation", "absurd drift", "1e300 weights"):
        assert not learner.screen(bad[kind]).passed, kind
    assert learner.withheld == 5 and "validation" not in learner.last_withheld
    assert learner.screen(pack_bundle({**meta, "note": "same"}, arrays)).passed
    with zenoh.open(zenoh_config()) as s:
        node = LearnerNode(s, lambda sysid: Learner(design, (meta, arrays, "base"), LearnerConfig()), serve={1})
        try:
            v = node.vehicle(1)
            node._propose(
                v,
                pack_bundle({**meta, "note": "fewer"}, {**arrays, "a": arrays["a"][:3], "xi": arrays["xi"][:3]}),
                "retrain",
            )
            assert v.published == 0 and v.learner.withheld == 1 and node.status(1)["withheld"] == 1
            node._propose(v, pack_bundle({**meta, "note": "fine"}, arrays), "retrain")
            assert v.published == 1
        finally:
            node.close()


def test_proposals_keep_the_validation_set(design, shipped):
    from test_learning_loop import fly

    meta, arrays = shipped
    learner = Learner(design, (meta, arrays, "base"), LearnerConfig(adapt_every=1000, adapt_window=2000))
    flight = fly(design, design, 0.2, 25.0)
    proposals = []
    for i in range(0, 2000, 100):
        proposals += learner.add_batch({k: c[i : i + 100] for k, c in flight.items()})
    assert proposals
    _, adapted, _ = unpack_bundle(proposals[-1])
    for k in acceptance.VALIDATION_KEYS:
        assert np.array_equal(adapted[k], arrays[k])
    # an adaptation is judged on the recent flight (the node screens it so), a retrain on the validation set
    assert learner.screen(proposals[-1], in_flight=True).passed, learner.last_withheld


class _QuickLearner(Learner):
    """Training replaced by a copy of the base model (these tests are about when retrains run)."""

    def retrain(self, iterations=None, progress=None, sets=None) -> bytes:
        self.retrains += 1
        return pack_bundle({**self.meta, "note": f"retrain {self.retrains}"}, self.arrays)


def test_retrains_are_spaced_by_the_minimum_interval(design, shipped):
    meta, arrays = shipped
    now = [1000.0]
    with zenoh.open(zenoh_config()) as s:
        node = LearnerNode(
            s,
            lambda sysid: _QuickLearner(design, (meta, arrays, "base"), LearnerConfig()),
            serve={1},
            retrain_min_interval_s=600.0,
            clock=lambda: now[0],
        )
        try:
            v = node.vehicle(1)

            def settle():
                while node._training is not None:
                    node._training.join()
                    node._after_training()

            node._start_retrain(None)
            settle()
            assert v.learner.retrains == 1 and v.published == 1
            node._start_retrain(None)  # at once: waits
            node._after_training()
            assert node._training is None and v.learner.retrains == 1
            assert node.status(1)["next_retrain_in_s"] == pytest.approx(600.0)
            now[0] += 599.0
            node._after_training()
            assert node._training is None and v.learner.retrains == 1
            now[0] += 2.0
            node._after_training()  # the waiting request starts now
            settle()
            assert v.learner.retrains == 2 and v.published == 2
        finally:
            node.close()


@pytest.mark.parametrize("controller", CONTROLLERS)
def test_every_controller_flies_the_shipped_model_and_the_check_leaves_the_vehicle_alone(
    design, shipped, tmp_path, controller
):
    meta, arrays = shipped
    params = _params(tmp_path, f"CTRL_TYPE={CONTROLLERS.index(controller)}")
    before = dict(params.values)
    check = ControllerCheck(params, design)(LearnedModel(meta, arrays))
    assert check.passed, check.reason
    assert check.metrics["uses_model"] == (controller not in ("lqr_fixed_span", "lqr_span_input"))
    assert params.get("ADP_PRE") > 0 and dict(params.values) == before, (
        "the check reads the vehicle's parameters, never changes them"
    )


@pytest.mark.skipif(not hasattr(os, "setpriority"), reason="no setpriority on this system")
def test_the_retrain_thread_runs_at_a_lower_priority():
    seen = {}

    def work():
        tid = threading.get_native_id()
        before = os.getpriority(os.PRIO_PROCESS, tid)
        seen["lowered"] = lower_thread_priority(5)
        seen["change"] = os.getpriority(os.PRIO_PROCESS, tid) - before

    t = threading.Thread(target=work)
    t.start()
    t.join()
    assert seen["lowered"] and seen["change"] == min(5, 19 - os.getpriority(os.PRIO_PROCESS, 0))
    assert os.getpriority(os.PRIO_PROCESS, 0) == os.getpriority(os.PRIO_PROCESS, threading.get_native_id()), (
        "only the retrain thread is lowered"
    )


@pytest.mark.process
@pytest.mark.slow
def test_the_corpus_against_a_live_vehicle_at_start_and_over_zenoh(tmp_path):
    from gcs_tools.bench.model_acceptance import run

    r = run(tmp_path)
    assert r["bad_accepted"] == 0, json.dumps(r["kinds"], indent=1)
    assert set(r["kinds"]) == set(KINDS) and r["bad_total"] == 2 * len(KINDS)
    for kind, row in r["kinds"].items():
        assert row["at_start"]["reason"] and row["over_zenoh"]["reason"], kind
    assert r["good"]["at_start"]["accepted"] and r["good"]["over_zenoh"]["accepted"]
    assert r["vehicle_alive"]
    assert (tmp_path / "zenoh_state" / FLOOR_FILE).exists()


def test_a_learner_that_stops_beating_then_goes_is_said_lost(design, shipped):
    """kill -9: the heartbeats stop before the liveliness token goes (alive, hung, absent); "learner lost" is
    said either way, and a restarted learner is "connected" again."""
    meta, arrays = shipped
    model = LearnedModel(meta, arrays)
    texts = []
    with zenoh.open(zenoh_config()) as s:
        link = ModelLink(
            s,
            Keys(1),
            pack_bundle(meta, arrays, KEY),
            model,
            ModelValidator(design, KEY),
            notify=lambda sev, text: texts.append(text),
        )
        try:
            states = iter(["alive", "hung", "absent", "alive", "absent"])
            link.learner.state = lambda now: next(states)
            for t in range(5):
                link.tick(float(t))
        finally:
            link.close()
    said = [t for t in texts if t.startswith("learner")]
    assert said == ["learner connected", "learner not responding", "learner lost", "learner connected", "learner lost"]


def test_a_restarted_peer_whose_old_token_is_removed_late_is_still_alive():
    """Killed and restarted, a learner declares the same token key again; when the old token's removal
    arrives after the new declaration, its heartbeats still say it is there (and it is lost once they stop)."""
    import zenoh

    from autopilot.learning.bus import HEARTBEAT_LOST_S, Keys, PeerWatch

    class _Sub:
        def undeclare(self):
            pass

    class _Session:
        def liveliness(self):
            return self

        def declare_subscriber(self, *_args, **_kw):
            return _Sub()

    class _Sample:
        def __init__(self, kind):
            self.kind = kind

    now = [0.0]
    watch = PeerWatch(_Session(), Keys(1), "learner", clock=lambda: now[0])
    watch._on_token(_Sample(zenoh.SampleKind.PUT))  # the first learner
    watch._on_beat(None)
    assert watch.state() == "alive"
    now[0] = 10.0
    watch._on_token(_Sample(zenoh.SampleKind.PUT))  # the second one, declared before ...
    watch._on_beat(None)
    watch._on_token(_Sample(zenoh.SampleKind.DELETE))  # ... the first one's removal arrives
    assert watch.state() == "alive"
    for k in range(1, 10):  # it keeps beating
        now[0] = 10.0 + k
        watch._on_beat(None)
        assert watch.state() == "alive"
    now[0] += HEARTBEAT_LOST_S + 0.1  # and stops
    assert watch.state() == "absent"


def test_without_flight_samples_a_validator_needing_none_accepts_on_the_ground(design, corpus):
    # min_samples=0 and no recent flight: there is nothing to compare on, so no flight comparison
    # (it used to hand None to the comparison, which raised)
    current, model, _, good = corpus
    v = ModelValidator(design, KEY, min_samples=0)
    verdict = v.check(good, model, None, armed=False, floor=read_bundle(current).revision)
    assert verdict.accepted and "without a flight comparison (0 samples)" in verdict.reason
