"""Benchmark of the learning loop's transport: plain peers, a plain router, and the secured router.

Three setups, all on loopback in one process, carry what the loop carries:

- ``direct``: the single-machine default, the learner's peer connected to the
  autopilot's TCP listener;
- ``router``: the multi-machine setup without security, both ends clients of a
  plain TCP router (two hops);
- ``secured``: both ends clients of the router from ``morph-gcs router
  --generate`` (TLS with a throwaway CA made here with ``openssl``,
  user/password, access control).

In each: a signed 100-step flight batch from the autopilot's end to a
subscriber at the learner's end (one way, timed on one clock), and a query of
``model/current`` answered with the shipped bundle (round trip). The goal is
the secured router within 2x the plain router's latency. Ratios come from one
run; absolute numbers move with load.
"""

from __future__ import annotations

import os
import platform
import shutil
import socket
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from autopilot.flightlog import COLUMNS
from autopilot.learning.bus import Keys, listening_locators, open_session, pack_flight_batch
from autopilot.learning.defaults import default_bundle_path

from ..learning.bus_tools import matching
from ..learning.router_config import generate

GOAL_SECURED_OVER_PLAIN = 2.0
_KEY = b"benchmark key"


def throwaway_pki(d: Path) -> tuple[Path, Path, Path] | None:
    """(ca, cert, key) for localhost / 127.0.0.1, a CA valid for a day, made with the openssl command;
    None without it. For benchmarks and tests only: a real setup's CA is the operator's."""
    if shutil.which("openssl") is None:
        return None

    def run(*args):
        subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True, timeout=60)

    run(
        "req",
        "-x509",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        "ca.key",
        "-out",
        "ca.pem",
        "-days",
        "1",
        "-subj",
        "/CN=benchmark CA",
    )
    run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "router.key", "-out", "router.csr", "-subj", "/CN=localhost")
    (d / "san.cnf").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\n")
    run(
        "x509",
        "-req",
        "-in",
        "router.csr",
        "-CA",
        "ca.pem",
        "-CAkey",
        "ca.key",
        "-CAcreateserial",
        "-out",
        "router.pem",
        "-days",
        "1",
        "-extfile",
        "san.cnf",
    )
    return d / "ca.pem", d / "router.pem", d / "router.key"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stats_ms(values: list[float]) -> dict:
    a = 1e3 * np.asarray(values)
    return {"median_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)), "n": len(a)}


def _measure(vehicle: zenoh.Session, learner: zenoh.Session, batches: int, queries: int) -> dict:
    keys = Keys(1)
    bundle = default_bundle_path().read_bytes()
    rows = np.random.default_rng(0).normal(size=(100, len(COLUMNS)))
    batch = pack_flight_batch({c: rows[:, i] for i, c in enumerate(COLUMNS)}, {"seq": 0}, _KEY)
    arrived: list[float] = []
    got = threading.Event()

    def on_batch(_sample):
        arrived.append(time.perf_counter())
        got.set()

    sub = learner.declare_subscriber(keys.flight_data, on_batch)
    pub = vehicle.declare_publisher(keys.flight_data, congestion_control=zenoh.CongestionControl.BLOCK)
    queryable = vehicle.declare_queryable(keys.model_current, lambda q: q.reply(keys.model_current, bundle))
    querier = learner.declare_querier(keys.model_current, timeout=5.0)
    try:
        deadline = time.monotonic() + 10.0
        while not (matching(pub) and matching(querier)):
            if time.monotonic() > deadline:
                raise RuntimeError("the two ends never matched")
            time.sleep(0.02)
        one_way = []
        for i in range(batches + 5):
            got.clear()
            n = len(arrived)
            t0 = time.perf_counter()
            pub.put(batch)
            if not got.wait(5.0) or len(arrived) <= n:
                raise RuntimeError("a flight batch was lost")
            if i >= 5:  # the first few warm the links up
                one_way.append(arrived[-1] - t0)
        round_trip = []
        for i in range(queries + 2):
            t0 = time.perf_counter()
            replies = [r.ok for r in querier.get() if r.ok is not None]
            if not replies or len(replies[0].payload) != len(bundle):
                raise RuntimeError("model/current did not answer")
            if i >= 2:
                round_trip.append(time.perf_counter() - t0)
    finally:
        for entity in (sub, pub, queryable, querier):
            entity.undeclare()
    return {
        "flight_batch": _stats_ms(one_way),
        "model_current": _stats_ms(round_trip),
        "batch_bytes": len(batch),
        "bundle_bytes": len(bundle),
    }


def _direct(batches, queries) -> dict:
    with (
        open_session(listen=("tcp/127.0.0.1:0",)) as vehicle,
        open_session(connect=tuple(listening_locators(vehicle))) as learner,
    ):
        return _measure(vehicle, learner, batches, queries)


def _plain_router(batches, queries) -> dict:
    with open_session(mode="router") as router:
        endpoint = tuple(listening_locators(router))
        with (
            open_session(mode="client", listen=None, connect=endpoint) as vehicle,
            open_session(mode="client", listen=None, connect=endpoint) as learner,
        ):
            return _measure(vehicle, learner, batches, queries)


def _secured_router(batches, queries, d: Path) -> dict | None:
    pki = throwaway_pki(d)
    if pki is None:
        return None
    ca, cert, key = pki
    files = generate(d / "router", host="localhost", cert=cert, key=key, ca=ca, port=_free_port())

    def session(name):
        return open_session(listen=None, connect=None, mode=None, config_file=files[name])

    with session("router"), session("autopilot") as vehicle, session("learner") as learner:
        return _measure(vehicle, learner, batches, queries)


def _zenoh_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("eclipse-zenoh")
    except PackageNotFoundError:
        return "?"


def run(batches: int = 300, queries: int = 100) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        direct, router = _direct(batches, queries), _plain_router(batches, queries)
        secured = _secured_router(batches, queries, Path(tmp))
        results = {"direct": direct, "router": router, "secured": secured}
    ratios = {}
    if secured is not None:
        for what in ("flight_batch", "model_current"):
            s = secured[what]["median_ms"]
            ratios[what] = {
                "secured_over_router": s / router[what]["median_ms"],
                "secured_over_direct": s / direct[what]["median_ms"],
            }
    return {
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "zenoh": _zenoh_version()},
        "setups": results,
        "ratios": ratios,
        "goal_secured_over_router": GOAL_SECURED_OVER_PLAIN,
    }


def markdown(r: dict) -> str:
    lines = [
        f"Learning-loop transport benchmark, {r['date']}, {r['machine']['cpus']} CPUs, "
        f"eclipse-zenoh {r['machine']['zenoh']}",
        "",
        "| setup | flight batch one way: median / p99 (ms) | model/current round trip: median / p99 (ms) |",
        "| --- | --- | --- |",
    ]
    names = {
        "direct": "direct peers (one machine, default)",
        "router": "plain TCP router",
        "secured": "secured router (TLS, user/password, access control)",
    }
    for name, label in names.items():
        m = r["setups"][name]
        if m is None:
            lines.append(f"| {label} | skipped (no openssl) | |")
            continue
        fb, mc = m["flight_batch"], m["model_current"]
        lines.append(
            f"| {label} | {fb['median_ms']:.3f} / {fb['p99_ms']:.3f} | {mc['median_ms']:.3f} / {mc['p99_ms']:.3f} |"
        )
    if r["ratios"]:
        fb, mc = r["ratios"]["flight_batch"], r["ratios"]["model_current"]
        lines += [
            "",
            f"Secured router over plain router: {fb['secured_over_router']:.2f}x (flight batch), "
            f"{mc['secured_over_router']:.2f}x (model/current); goal <= {r['goal_secured_over_router']:g}x. "
            f"Over direct peers: {fb['secured_over_direct']:.2f}x and {mc['secured_over_direct']:.2f}x. "
            f"Flight batch {r['setups']['direct']['batch_bytes']} bytes, bundle "
            f"{r['setups']['direct']['bundle_bytes']} bytes.",
        ]
    return "\n".join(lines + [""])
