"""The sim link: the plant behind a MAVLink/UDP socket, lockstep or real time.

Lockstep (default): each HIL_ACTUATOR_CONTROLS advances exactly one physics
step, then the step's messages go back to the sender. Real time
(``speedup``): the plant steps on the wall clock times ``speedup`` from the
first command on, holding the last command.

Bad bytes, unknown messages and bad commands are counted, reported once per
kind (log and STATUSTEXT), and never stop the loop.
"""
from __future__ import annotations

import logging
import math
import select
import time
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from morph_core.endpoints import bound_udp, parse_endpoint
from morph_core.errors import SimLinkError
from morph_core.simlink import (PLANT_COMPONENT_ID, PLANT_SYSTEM_ID, ActuatorCommand, decode_command,
                                encode_state, new_mavlink, parse_datagram)

from .plant import Plant
from .recorder import TruthRecorder

log = logging.getLogger("sitl_plant")

HEARTBEAT_PERIOD_S = 1.0
_MAX_LAG_S = 0.25   # real time: further behind than this, the plant skips ahead and counts it


def parse_udpin(url: str) -> tuple[str, int]:
    """``udpin:HOST:PORT`` -> (host, port); port 0 picks a free port."""
    _, host, port = parse_endpoint(url, ("udpin",), SimLinkError, "sim link endpoint")
    return host, port


@dataclass
class LinkStats:
    """Where the plant's time goes, for benchmarks and the exit summary."""

    commands: int = 0
    steps_sent: int = 0
    lag_skips: int = 0
    parse_s: float = 0.0
    physics_s: float = 0.0
    encode_s: float = 0.0
    send_s: float = 0.0

    def as_dict(self) -> dict:
        d = dict(vars(self))
        busy = self.parse_s + self.physics_s + self.encode_s + self.send_s
        d["busy_s"] = busy
        d["busy_us_per_step"] = 1e6 * busy / self.steps_sent if self.steps_sent else None
        return d


class SimLinkServer:
    """Owns the socket and the loop; the plant itself stays free of I/O."""

    def __init__(self, plant: Plant, endpoint: str = "udpin:127.0.0.1:14560", *,
                 speedup: float | None = None, recorder: TruthRecorder | None = None):
        if speedup is not None and not (math.isfinite(speedup) and speedup > 0):
            raise SimLinkError(f"speedup must be a positive number, got {speedup}")
        self.plant = plant
        self.speedup = speedup
        self.recorder = recorder
        host, port = parse_udpin(endpoint)
        self.sock = bound_udp(host, port, SimLinkError, endpoint)
        self.address = self.sock.getsockname()
        self.mav = new_mavlink(PLANT_SYSTEM_ID, PLANT_COMPONENT_ID)
        self.peer: tuple[str, int] | None = None
        self.stats = LinkStats()
        self._reported: set[str] = set()
        self._running = False
        self._stop = False
        self._next_heartbeat = 0.0
        if recorder is not None:   # the initial state; no actuator position before a command
            none = ActuatorCommand(math.nan, math.nan, math.nan)
            recorder.record(plant.time_us, plant.state, plant.track_m, none, none)

    @property
    def endpoint(self) -> str:
        return f"udpin:{self.address[0]}:{self.address[1]}"

    @property
    def mode(self) -> str:
        return "lockstep" if self.speedup is None else f"real time x{self.speedup:g}"

    def stop(self) -> None:
        """Ask the loop to return (safe from a signal handler)."""
        self._stop = True

    def close(self) -> None:
        self.sock.close()
        if self.recorder is not None:
            self.recorder.close()

    # --- output ---------------------------------------------------------
    def _send(self, data: bytes) -> None:
        if self.peer is None:
            return
        try:
            self.sock.sendto(data, self.peer)
        except OSError:
            pass  # peer gone (ICMP port unreachable) or buffer full: UDP semantics

    def _report(self, kind: str, text: str, severity: int = mavlink.MAV_SEVERITY_WARNING) -> None:
        """Log and STATUSTEXT the first fault of each kind; later ones are only counted."""
        if kind in self._reported:
            return
        self._reported.add(kind)
        log.warning("%s (further ones are counted, not logged)", text)
        self._send(self.mav.statustext_encode(severity, ("plant: " + text)[:50].encode()).pack(self.mav))

    def _heartbeat(self) -> None:
        self._send(self.mav.heartbeat_encode(
            mavlink.MAV_TYPE_FIXED_WING, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
            mavlink.MAV_STATE_ACTIVE).pack(self.mav))

    def _send_state(self) -> None:
        t0 = time.perf_counter()
        # One datagram per step: MAVLink parsers take several frames per datagram,
        # and one syscall instead of three is most of the send cost.
        frames = b"".join(encode_state(self.mav, self.plant.sample()))
        t1 = time.perf_counter()
        self._send(frames)
        self.stats.encode_s += t1 - t0
        self.stats.send_s += time.perf_counter() - t1
        self.stats.steps_sent += 1

    # --- physics --------------------------------------------------------
    def _step(self) -> None:
        t0 = time.perf_counter()
        p = self.plant
        p.step()
        if self.recorder is not None:
            self.recorder.record(p.time_us, p.state, p.track_m, p.applied, p.demand)
        self.stats.physics_s += time.perf_counter() - t0
        self._send_state()

    # --- input ----------------------------------------------------------
    def _set_peer(self, addr) -> bool:
        if addr == self.peer:
            return False
        log.info("sim-link peer is now %s:%d", *addr)
        self.peer = addr
        self._heartbeat()
        return True

    def _handle(self, data: bytes, addr) -> None:
        t0 = time.perf_counter()
        msgs = parse_datagram(self.mav, data)
        self.stats.parse_s += time.perf_counter() - t0
        for msg in msgs:
            kind = msg.get_type()
            if kind == "HIL_ACTUATOR_CONTROLS":
                self._command(msg, addr)
            elif kind == "HEARTBEAT":
                if self._set_peer(addr):
                    self._send_state()   # the current state, not a step: lets a new peer start
            elif kind == "BAD_DATA":
                self.plant.faults.bad_bytes += 1
                self._report("bad_bytes", f"bad MAVLink data: {msg.reason}"[:80])
            else:
                self.plant.faults.unknown_messages += 1
                self._report("unknown", f"ignoring unexpected {kind}")

    def _command(self, msg, addr) -> None:
        self._set_peer(addr)
        self.stats.commands += 1
        wire = decode_command(msg)
        faults = self.plant.faults
        before = (faults.nonfinite_commands, faults.out_of_range_commands)
        self.plant.set_demand(wire.command)
        if faults.nonfinite_commands > before[0]:
            self._report("nonfinite", "non-finite command channel held at last value")
        if faults.out_of_range_commands > before[1]:
            self._report("range", "out-of-range command clamped to limits")
        if self.speedup is None:
            if not wire.lockstep:
                faults.no_lockstep_flag += 1
                self._report("no_lockstep", "command without lockstep flag: stepping anyway")
            self._step()
        elif not self._running:
            self._running = True
            self._clock0 = time.monotonic()
            self._steps0 = self.plant.steps

    # --- loop -----------------------------------------------------------
    def _drain(self, timeout_s: float) -> None:
        readable, _, _ = select.select([self.sock], [], [], max(0.0, timeout_s))
        while readable:
            try:
                data, addr = self.sock.recvfrom(65535)
            except BlockingIOError:
                return
            except OSError:
                return
            self._handle(data, addr)

    def serve(self, max_steps: int | None = None) -> None:
        """Run until :meth:`stop` (or ``max_steps`` physics steps)."""
        self._next_heartbeat = time.monotonic()
        while not self._stop and (max_steps is None or self.plant.steps < max_steps):
            now = time.monotonic()
            if now >= self._next_heartbeat:
                self._heartbeat()
                self._next_heartbeat = now + HEARTBEAT_PERIOD_S
            wait = self._next_heartbeat - now
            if self._running:
                due = self._due_steps(now)
                if due > 0:
                    for _ in range(due):
                        self._step()
                    self._drain(0.0)
                    continue
                wait = min(wait, self._next_step_wall() - now)
            self._drain(wait)

    def _next_step_wall(self) -> float:
        n = self.plant.steps - self._steps0 + 1
        return self._clock0 + n * self.plant.settings.step_s / self.speedup

    def _due_steps(self, now: float) -> int:
        dt_wall = self.plant.settings.step_s / self.speedup
        due = int((now - self._clock0) / dt_wall) - (self.plant.steps - self._steps0)
        max_due = max(1, int(_MAX_LAG_S / dt_wall))
        if due > max_due:   # too slow for this speedup: drop the backlog, keep pace from now
            self.stats.lag_skips += 1
            self._clock0 = now - (self.plant.steps - self._steps0 + max_due) * dt_wall
            due = max_due
        return due
