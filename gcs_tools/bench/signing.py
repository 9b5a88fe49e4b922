"""Benchmark of MAVLink signing on a GCS link, in process: what a frame costs out and in, signed or not.

Out: ``Link.pack`` of an ATTITUDE (the most frequent telemetry). In:
``Link.parse`` of a PARAM_SET datagram, admitted (signed with the key, or
with signing off) or refused (unsigned, wrong key, replayed). Ratios come from
one run; absolute numbers move with load.
"""

from __future__ import annotations

import os
import platform
import time

from pymavlink.dialects.v20 import ardupilotmega as M

from autopilot.gcs.links import open_link
from autopilot.gcs.signing import Signing

from .hostile import SignedGcs

_KEY = bytes(range(32))


def _per_call_us(fn, n: int) -> float:
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return 1e6 * (time.perf_counter() - t0) / n


def run(frames: int = 20_000) -> dict:
    on, off = Signing(None), Signing(None)
    on.set_key(_KEY)
    links = {"on": open_link("udpin:127.0.0.1:0", signing=on), "off": open_link("udpin:127.0.0.1:0", signing=off)}
    try:
        attitude = M.MAVLink_attitude_message(1000, 0.0, 0.12, 1.5, 0.0, 0.01, 0.0)
        out = {name: _per_call_us(lambda l=link: l.pack(attitude), frames) for name, link in links.items()}
        holder = SignedGcs(_KEY, seed=1)
        request = M.MAVLink_param_set_message(1, 1, b"LQR_Q_V", 210.0, M.MAV_PARAM_TYPE_REAL32)
        signed = [holder.signed(request) for _ in range(frames)]
        fresh = iter(signed)
        replayed = signed[0]
        unsigned = holder.unsigned(request)
        wrong = holder.wrong_key(request)
        link_on, link_off = links["on"], links["off"]
        link_on.parse(replayed)
        cases = {
            "signed, admitted": lambda: link_on.parse(next(fresh)),
            "unsigned, refused": lambda: link_on.parse(unsigned),
            "wrong key, refused": lambda: link_on.parse(wrong),
            "replayed, refused": lambda: link_on.parse(replayed),
            "signing off, unsigned admitted": lambda: link_off.parse(unsigned),
        }
        parse = {name: _per_call_us(fn, frames - 1) for name, fn in cases.items()}
    finally:
        for link in links.values():
            link.close()
    return {
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
        "frames": frames,
        "pack_us": out,
        "parse_us": parse,
        "counts": dict(on.counts),
    }


def markdown(r: dict) -> str:
    p, q = r["pack_us"], r["parse_us"]
    lines = [
        f"Signing benchmark (one GCS link, in process), {r['date']}, {r['machine']['cpus']} CPUs",
        "",
        "| frame | time per frame |",
        "| --- | --- |",
        f"| out: ATTITUDE packed and signed | {p['on']:.1f} us |",
        f"| out: ATTITUDE packed, signing off | {p['off']:.1f} us |",
    ]
    lines += [f"| in: PARAM_SET {name} | {us:.1f} us |" for name, us in q.items()]
    lines += [
        "",
        f"Signing adds {p['on'] - p['off']:.1f} us to a frame out ({p['on'] / p['off']:.2f}x) and "
        f"{q['signed, admitted'] - q['signing off, unsigned admitted']:.1f} us to one in.",
        "",
    ]
    return "\n".join(lines)
