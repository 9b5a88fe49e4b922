"""Authenticated and fresh model updates: signed revisions, the vehicle's revision floor, signed write
topics, the key policy; and, live, 0 updates from a peer without the key and 0 rollbacks."""

from __future__ import annotations

import json
import math
import time

import pytest
import zenoh

from autopilot import DEFAULT_AIRFRAME, data_path
from autopilot.learning.bundle import BundleAuthError, BundleError, pack_bundle, read_bundle, save_bundle, unpack_bundle
from autopilot.learning.bus import (
    AuthError,
    Freshness,
    Keys,
    check_key_policy,
    endpoint_host,
    open_json,
    pack_flight_batch,
    sign_json,
    unpack_flight_batch,
    zenoh_config,
)
from autopilot.learning.defaults import default_bundle_path
from autopilot.learning.model import LearnedModel
from autopilot.model_link import FLOOR_FILE, ModelLink, ModelValidator, Verdict, load_revision_floor
from morph_core.airframe import load_airframe
from morph_core.errors import MorphError

KEY = b"the fleet's shared model key"


@pytest.fixture(scope="module")
def design():
    return load_airframe(data_path(DEFAULT_AIRFRAME))


@pytest.fixture(scope="module")
def shipped():
    meta, arrays, _ = unpack_bundle(default_bundle_path().read_bytes())
    return meta, arrays


def _header(blob: bytes) -> tuple[int, dict]:
    n = int.from_bytes(blob[8:16], "little")
    return n, json.loads(blob[16 : 16 + n])


def _with_header(blob: bytes, header: dict) -> bytes:
    n, _ = _header(blob)
    raw = json.dumps(header, sort_keys=True, separators=(",", ":")).encode()
    return blob[:8] + len(raw).to_bytes(8, "little") + raw + blob[16 + n :]


# --- revisions ---------------------------------------------------------------------------


def test_revisions_rise_and_are_covered_by_the_digest_and_the_hmac(shipped):
    meta, arrays = shipped
    a, b = pack_bundle(meta, arrays, KEY), pack_bundle(meta, arrays, KEY)
    ra, rb = read_bundle(a, KEY).revision, read_bundle(b, KEY).revision
    assert rb > ra > 1_600_000_000 * 10**9, "revisions are wall-clock nanoseconds, strictly rising"
    _, header = _header(b)
    header["revision"] = ra + 10**18  # an attacker moving an old bundle forward
    with pytest.raises(BundleError, match="SHA-256"):
        read_bundle(_with_header(b, header), KEY)
    header["sha256"] = "0" * 64
    with pytest.raises(BundleError):
        read_bundle(_with_header(b, header))
    assert read_bundle(default_bundle_path().read_bytes()).revision > 0, "the shipped model has a revision"
    _, header = _header(a)
    header.pop("sha256"), header.pop("hmac_sha256"), header.pop("revision")
    import hashlib

    data = a[16 + _header(a)[0] :]
    canonical = json.dumps(header, sort_keys=True, separators=(",", ":")).encode()
    header["sha256"] = hashlib.sha256(canonical + data).hexdigest()
    assert read_bundle(_with_header(a, header)).revision == 0, "bundles before revisions read as 0"


@pytest.mark.parametrize("revision", [-1, 1.5, "7", True, None, 2**63, math.inf])
def test_hostile_revisions_are_refused(shipped, revision):
    meta, arrays = shipped
    blob = pack_bundle(meta, arrays)
    _, header = _header(blob)
    header.pop("sha256")
    header["revision"] = revision
    import hashlib

    data = blob[16 + _header(blob)[0] :]
    canonical = json.dumps(header, sort_keys=True, separators=(",", ":")).encode()
    header["sha256"] = hashlib.sha256(canonical + data).hexdigest()  # a consistent digest: only the value is bad
    with pytest.raises(BundleError):
        read_bundle(_with_header(blob, header))


def test_the_validator_takes_only_newer_revisions(design, shipped):
    meta, arrays = shipped
    v = ModelValidator(design, key=KEY)
    older = pack_bundle({**meta, "note": "older"}, arrays, KEY)
    newer = pack_bundle({**meta, "note": "newer"}, arrays, KEY)
    floor = read_bundle(newer).revision
    verdict = v.check(older, None, None, armed=False, floor=floor)
    assert not verdict.accepted and "not newer" in verdict.reason
    assert not v.check(newer, None, None, armed=False, floor=floor).accepted, "equal is not newer"
    assert v.check(newer, None, None, armed=False, floor=floor - 1).accepted
    for blob in (pack_bundle({**meta, "note": "x"}, arrays), pack_bundle({**meta, "note": "x"}, arrays, b"other")):
        assert (
            "HMAC" in v.check(blob, None, None, armed=False).reason
            or "not signed" in v.check(blob, None, None, armed=False).reason
        )


def test_the_floor_survives_a_rollback_and_a_restart(tmp_path, design, shipped):
    meta, arrays = shipped
    base = pack_bundle(meta, arrays, KEY)
    new = pack_bundle({**meta, "note": "new"}, arrays, KEY)
    base_model, new_model = (LearnedModel(*unpack_bundle(b, KEY)) for b in (base, new))
    with zenoh.open(zenoh_config()) as s:
        link = ModelLink(s, Keys(1), base, base_model, ModelValidator(design, KEY), persist_path=tmp_path / "m.morph")
        try:
            assert link.floor == read_bundle(base).revision
            link._conclude(
                Verdict(True, "ok", new_model.digest, new_model, new, revision=read_bundle(new).revision), 1, 0.0
            )
            link.refuse_last("the controller cannot fly it", 2, 0.0)
            assert link.model is base_model, "back to the previous model"
            assert link.floor == read_bundle(new).revision, "but the floor stays: the refused one is never retaken"
            assert not link.validator.check(new, link.model, None, False, link.floor).accepted
        finally:
            link.close()
    assert load_revision_floor(tmp_path / "m.morph") == read_bundle(new).revision
    for bad in ("{", '{"revision_floor": -3}', '{"revision_floor": 1.5}', "[]", '{"other": 1}'):
        (tmp_path / FLOOR_FILE).write_text(bad)
        with pytest.raises(MorphError, match="remove it"):
            load_revision_floor(tmp_path / "m.morph")


# --- signed write topics ---------------------------------------------------------------------


def test_signed_json_messages_are_authentic_and_fresh():
    fresh = Freshness()
    a = sign_json({"iterations": 3000}, KEY)
    b = sign_json({"iterations": 10}, KEY)
    assert open_json(a, KEY, fresh, "t")["iterations"] == 3000
    assert open_json(b, KEY, fresh, "t")["iterations"] == 10
    with pytest.raises(AuthError, match="not newer"):
        open_json(a, KEY, fresh, "t")  # a replay
    assert open_json(a, KEY, fresh, "other topic")["iterations"] == 3000, "freshness is per topic"
    doc = json.loads(sign_json({"iterations": 5}, KEY))
    doc["iterations"] = 500000
    for forged in (
        json.dumps(doc).encode(),
        sign_json({"iterations": 5}, b"wrong key"),
        sign_json({"iterations": 5}, None),
        json.dumps({"iterations": 5}).encode(),
    ):
        with pytest.raises(AuthError, match="not signed"):
            open_json(forged, KEY, fresh, "t")
    assert open_json(sign_json({"x": 1}, KEY), None)["x"] == 1, "without a key the fields are still readable"
    for junk in (b"", b"\xff\xfe", b"[1, 2]", b"null", b'"text"', b"{", b"NaN"):
        with pytest.raises(ValueError):
            open_json(junk, KEY, fresh, "t")


@pytest.mark.parametrize("revision", [0, -5, 1.5, True, "9", None, 2**63, float("nan")])
def test_signed_json_with_a_hostile_revision_is_refused(revision):
    doc = {"iterations": 1, "revision": revision}
    from autopilot.learning.bus import _json_mac

    doc["hmac"] = _json_mac(KEY, doc)  # signed by a key holder, revision nonsense
    with pytest.raises(AuthError, match="revision"):
        open_json(json.dumps(doc).encode(), KEY, Freshness(), "t")


def test_flight_batches_are_signed_and_fresh():
    import numpy as np

    cols = {"time_s": np.arange(3.0), "V_m_s": np.full(3, 40.0)}
    fresh = Freshness()
    first, second = pack_flight_batch(cols, {"seq": 0}, KEY), pack_flight_batch(cols, {"seq": 1}, KEY)
    assert unpack_flight_batch(first, KEY, fresh)[0]["seq"] == 0
    assert unpack_flight_batch(second, KEY, fresh)[0]["seq"] == 1
    with pytest.raises(AuthError, match="not newer"):
        unpack_flight_batch(first, KEY, fresh)
    with pytest.raises(BundleAuthError):
        unpack_flight_batch(pack_flight_batch(cols, {"seq": 2}), KEY, fresh)
    with pytest.raises(BundleAuthError):
        unpack_flight_batch(pack_flight_batch(cols, {"seq": 2}, b"other"), KEY, fresh)


def test_a_key_is_required_once_zenoh_leaves_the_machine(tmp_path):
    assert endpoint_host("tcp/10.0.0.5:7447") == "10.0.0.5"
    assert endpoint_host("tls/[::1]:7447#iface=lo") == "::1"
    assert endpoint_host("tcp/localhost:7447?x=1") == "localhost"
    check_key_policy(("tcp/127.0.0.1:7447",), ("tcp/localhost:7447", "tcp/[::1]:1"), None, None, False, "t")
    for listen, connect, config in (
        (("tcp/0.0.0.0:7447",), (), None),
        ((), ("tcp/10.0.0.5:7447",), None),
        (None, None, tmp_path / "c.json5"),
    ):
        with pytest.raises(AuthError, match="beyond this machine"):
            check_key_policy(listen, connect, config, None, False, "t")
        check_key_policy(listen, connect, config, KEY, False, "t")
        check_key_policy(listen, connect, config, None, True, "t")


def test_the_learner_takes_only_signed_fresh_requests_data_and_verdicts(design, shipped):
    from autopilot.learning.learner import Learner, LearnerConfig
    from autopilot.learning.learner_node import LearnerNode

    meta, arrays = shipped
    base = unpack_bundle(pack_bundle(meta, arrays, KEY), KEY)
    with zenoh.open(zenoh_config()) as s:
        node = LearnerNode(s, lambda sysid: Learner(design, base, LearnerConfig(), KEY), serve={1, 2})
        started = []
        node._start_retrain = started.append
        try:
            v, other = node.vehicle(1), node.vehicle(2)
            for payload in (
                b"",
                b"{}",
                json.dumps({"iterations": 5}).encode(),
                sign_json({"iterations": 5}, b"x"),
                b"\x80\x04junk",
                b"[]",
            ):
                node._on_retrain(v, payload)
            request = sign_json({"iterations": 5}, KEY)
            node._on_retrain(v, request)
            node._on_retrain(v, request)  # replayed
            doc = json.loads(sign_json({"iterations": 5}, KEY))
            doc["revision"] -= int(10 * 60 * 1e9)  # ten minutes old: re-signed by a key holder
            from autopilot.learning.bus import _json_mac

            doc.pop("hmac")
            doc["hmac"] = _json_mac(KEY, doc)
            node._on_retrain(v, json.dumps(doc).encode())
            assert started == [5], "only the one fresh signed request starts a retrain"
            assert v.refused["learner/retrain"] == 8
            import numpy as np

            cols = {c: np.zeros(3) for c in ("time_s", "V_m_s")}
            node._on_data(v, pack_flight_batch(cols, {"seq": 0}))
            node._on_data(v, pack_flight_batch(cols, {"seq": 0}, b"other"))
            node._on_status(v, json.dumps({"accepted": True, "digest": "ab"}).encode())
            assert v.refused["flight_data"] == 2 and v.refused["model/status"] == 1
            assert node.status(1)["refused"] == v.refused and node.status(1)["signed"]
            assert node.bad_batches == 0, "a refused batch is not a bad one"
            # Each vehicle of a fleet learner keeps its own counts.
            node._on_data(other, pack_flight_batch(cols, {"seq": 0}))
            assert other.refused == {"flight_data": 1} and node.status(2)["refused"] == {"flight_data": 1}
            assert v.refused["flight_data"] == 2
        finally:
            node.close()


# --- live: the vehicle and a peer without the key ------------------------------------------


@pytest.mark.process
def test_no_update_from_a_peer_without_the_key_and_no_rollback_to_an_older_signed_bundle(tmp_path, shipped):
    from test_learning_loop import Bus, wait_for

    from gcs_tools import Sitl

    meta, arrays = shipped
    key_file = tmp_path / "model.key"
    key_file.write_bytes(KEY + b"\n")
    initial = tmp_path / "initial.morph"
    save_bundle(initial, {**meta, "note": "initial"}, arrays, KEY)
    sitl = Sitl(autopilot_args=["--model", str(initial), "--model-key-file", str(key_file)])
    bus = Bus(sitl.autopilot.zenoh_locators)
    try:

        def push(blob: bytes) -> dict:
            n = len(bus.status)
            bus.publish_update(blob)
            assert wait_for(lambda: len(bus.status) > n, 10.0), "no verdict"
            return bus.status[-1]

        signed_v1 = pack_bundle({**meta, "note": "v1"}, arrays, KEY)
        signed_v2 = pack_bundle({**meta, "note": "v2"}, arrays, KEY)
        tampered = bytearray(signed_v1)
        tampered[-9] ^= 0x40
        current = bus.query(bus.keys.model_current)
        _, header = _header(current)
        header["meta"]["note"] = "a copy of model/current, changed"
        forged = [
            pack_bundle({**meta, "note": "no key"}, arrays),
            pack_bundle({**meta, "note": "k"}, arrays, b"x"),
            bytes(tampered),
            signed_v1[:-100],
            _with_header(current, header),
            current,
        ]
        verdicts = [push(blob) for blob in forged for _ in range(3)]
        assert [v["accepted"] for v in verdicts].count(True) == 0, "an update without the key was accepted"
        assert push(signed_v1)["accepted"] and push(signed_v2)["accepted"]
        replay = push(signed_v1)
        assert not replay["accepted"] and "not newer" in replay["reason"]
        assert unpack_bundle(bus.query(bus.keys.model_current), KEY)[2] == read_bundle(signed_v2).digest

        # A restart flies the last accepted model and still refuses the older one.
        bus.close()
        sitl.restart_autopilot(["--model-key-file", str(key_file)])
        bus = Bus(sitl.autopilot.zenoh_locators)
        assert unpack_bundle(bus.query(bus.keys.model_current), KEY)[2] == read_bundle(signed_v2).digest
        assert not push(signed_v1)["accepted"]
        assert unpack_bundle(bus.query(bus.keys.model_current), KEY)[2] == read_bundle(signed_v2).digest
        time.sleep(0.2)
    finally:
        bus.close()
        sitl.stop()


@pytest.mark.process
def test_the_autopilot_and_learner_refuse_an_unkeyed_loop_off_the_machine(tmp_path):
    import subprocess
    import sys

    for argv in (
        [
            sys.executable,
            "-m",
            "autopilot.cli",
            "--state-dir",
            str(tmp_path / "s"),
            "--no-default-gcs",
            "--gcs",
            "udpin:127.0.0.1:0",
            "--zenoh-connect",
            "tcp/192.0.2.1:7447",
        ],
        [sys.executable, "-m", "autopilot.learning.learner_node", "--zenoh-connect", "tcp/192.0.2.1:7447"],
    ):
        done = subprocess.run(argv, capture_output=True, text=True, timeout=60)
        assert done.returncode == 2
        lines = done.stderr.strip().splitlines()
        assert len(lines) == 1 and "beyond this machine" in lines[0], done.stderr


def test_model_sign_gives_a_bundle_the_key_and_a_new_revision(tmp_path, capsys):
    from gcs_tools.cli import main as gcs

    key_file = tmp_path / "k"
    key_file.write_bytes(KEY)
    out = tmp_path / "signed.morph"
    assert gcs(["model", "sign", str(default_bundle_path()), "--out", str(out), "--key-file", str(key_file)]) == 0
    signed = read_bundle(out.read_bytes(), KEY)
    shipped = read_bundle(default_bundle_path().read_bytes())
    assert signed.revision > shipped.revision and signed.meta == shipped.meta
    assert all((signed.arrays[k] == shipped.arrays[k]).all() for k in shipped.arrays)
    (tmp_path / "junk.morph").write_bytes(b"\x80\x04pickle")
    for argv in (
        ["model", "sign", str(tmp_path / "missing.morph"), "--out", str(out), "--key-file", str(key_file)],
        ["model", "sign", str(tmp_path / "junk.morph"), "--out", str(out), "--key-file", str(key_file)],
        ["model", "sign", str(default_bundle_path()), "--out", str(out)],
    ):
        assert gcs(argv) == 2
    assert read_bundle(out.read_bytes(), KEY).digest == signed.digest, "a failed sign leaves the output alone"
