"""The zenoh bus on loopback: discovery without multicast, safe payloads, latest-wins updates."""

import time

import numpy as np
import pytest
import zenoh

from autopilot.learning.bundle import BundleError
from autopilot.learning.bus import Keys, listening_locators, pack_flight_batch, unpack_flight_batch, zenoh_config

pytestmark = pytest.mark.process


@pytest.fixture
def pair():
    """Session a listens on a free port; session b connects to it."""
    with zenoh.open(zenoh_config()) as a:
        locators = listening_locators(a)
        assert locators and locators[0].startswith("tcp/127.0.0.1:") and not locators[0].endswith(":0")
        with zenoh.open(zenoh_config(listen=(), connect=tuple(locators))) as b:
            yield a, b


def wait_for(predicate, timeout_s=3.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return False


def test_flight_batch_crosses_the_bus_and_decodes(pair):
    a, b = pair
    keys = Keys(1)
    got = []
    sub = b.declare_subscriber(keys.flight_data, lambda s: got.append(bytes(s.payload.to_bytes())))
    pub = a.declare_publisher(keys.flight_data, congestion_control=zenoh.CongestionControl.DROP)
    assert wait_for(lambda: pub.matching_status.matching), "subscriber never matched"
    cols = {"t": np.arange(5.0), "V": np.full(5, 40.0)}
    pub.put(pack_flight_batch(cols, {"xi": 0.2}))
    assert wait_for(lambda: got)
    meta, arrays = unpack_flight_batch(got[0])
    assert meta["xi"] == 0.2 and np.array_equal(arrays["V"], cols["V"])
    sub.undeclare()


def test_model_updates_are_latest_wins(pair):
    a, b = pair
    keys = Keys(7)
    sub = b.declare_subscriber(keys.model_update, zenoh.handlers.RingChannel(1))
    pub = a.declare_publisher(keys.model_update, congestion_control=zenoh.CongestionControl.BLOCK)
    assert wait_for(lambda: pub.matching_status.matching)
    for i in range(5):
        pub.put(f"model {i}".encode())
    time.sleep(0.2)
    sample = sub.try_recv()
    assert sample is not None and sample.payload.to_string() == "model 4"
    assert sub.try_recv() is None


def test_queryable_current_model_and_liveliness(pair):
    a, b = pair
    keys = Keys(3)
    qa = a.declare_queryable(keys.model_current, lambda q: q.reply(keys.model_current, b"bundle-bytes"))
    # like a put before its subscriber matches, a get before the queryable is known goes unanswered
    querier = b.declare_querier(keys.model_current)
    assert wait_for(lambda: querier.matching_status.matching), "queryable never matched"
    replies = [r.ok.payload.to_bytes() for r in querier.get() if r.ok is not None]
    assert replies == [b"bundle-bytes"]
    events = []
    watch = b.liveliness().declare_subscriber(keys.alive("*"), lambda s: events.append(s.kind))
    token = a.liveliness().declare_token(keys.alive("learner"))
    assert wait_for(lambda: zenoh.SampleKind.PUT in events)
    token.undeclare()
    assert wait_for(lambda: zenoh.SampleKind.DELETE in events)
    watch.undeclare()
    qa.undeclare()


def test_flight_batch_refuses_other_payloads():
    with pytest.raises(BundleError):
        unpack_flight_batch(b"\x80\x04pickle")
