"""The sim link: the plant behind a MAVLink/UDP socket, lockstep or real time.

Lockstep (default): a HIL_ACTUATOR_CONTROLS that answers the current state
(its ``time_usec`` is the plant's time) advances exactly one physics step, then
the step's messages go back to the sender; any other command (a duplicate, a
re-send after a lost step, one from before a restart) is answered with the
current state and no step. So the autopilot may re-send freely and a lossy
link changes the speed, never the flight. Real time (``speedup``): the plant
steps on the wall clock times ``speedup`` from the first command on, holding
the last command; a command older than one already applied is dropped.

Peer: the plant serves one autopilot, the first that commands it (or the one
named by ``peer``), and pins its address and MAVLink ids; traffic from anyone
else is dropped, counted and reported once. A pin taken from a command is
released after PEER_TIMEOUT_S of silence, so a restarted autopilot (a new
port) is served again.

Identity: the run's HEARTBEAT rides on every step until the pinned peer has
answered one (a command that steps, or in real time one that is applied: it
was computed from a state that carried the identity, since every state before
it did), then on every IDENTITY_EVERY_STEPS-th step, and always on a state
sent for a HEARTBEAT or re-sent for a command that did not step. So a restarted
plant is still recognized by its run id (DESIGN section 3), while most steps
skip the frame (the identity is a constant 21 bytes to pack, but a frame to parse
on the other side).

Bad bytes, unknown messages and bad commands are counted, reported once per
kind (log and STATUSTEXT), and never stop the loop.
"""

from __future__ import annotations

import logging
import math
import secrets
import select
import time
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from morph_core import kernels
from morph_core.endpoints import bound_udp, parse_endpoint
from morph_core.errors import SimLinkError
from morph_core.simlink import (
    IDENTITY_EVERY_STEPS,
    PLANT_COMPONENT_ID,
    PLANT_SYSTEM_ID,
    ActuatorCommand,
    PlantIdentity,
    decode_command,
    encode_identity,
    new_mavlink,
    parse_sim_datagram,
)
from morph_core.spinwait import DEFAULT_BUDGET_US, SpinWait
from morph_core.stepcpu import StepCpu

from .plant import Plant
from .recorder import TruthRecorder

log = logging.getLogger("sitl_plant")

HEARTBEAT_PERIOD_S = 1.0
PEER_TIMEOUT_S = 3.0  # a pinned autopilot silent this long is let go (it sends at least 1 Hz while alive)
LOG_FLUSH_PERIOD_S = 0.2  # held truth rows reach the file at least this often (wall time)
_MAX_LAG_S = 0.25  # real time: further behind than this, the plant skips ahead and counts it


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
    resent_states: int = 0  # lockstep: a command that did not answer the current state
    stale_commands: int = 0  # real time: older than a command already applied
    foreign_datagrams: int = 0  # from another address or MAVLink ids than the pinned peer
    identity_states: int = 0  # states sent with the identity HEARTBEAT in their datagram
    parse_s: float = 0.0
    physics_s: float = 0.0
    encode_s: float = 0.0
    send_s: float = 0.0
    log_s: float = 0.0  # the truth log's rows (after each step's state is sent)
    cpu: StepCpu = field(default_factory=StepCpu)  # the serve loop's CPU time per step, all of it

    def as_dict(self) -> dict:
        d = dict(vars(self))
        busy = self.parse_s + self.physics_s + self.encode_s + self.send_s + self.log_s
        d["busy_s"] = busy
        d["cpu"] = self.cpu.as_dict()
        d["busy_us_per_step"] = 1e6 * busy / self.steps_sent if self.steps_sent else None
        return d


class SimLinkServer:
    """Owns the socket and the loop; the plant itself stays free of I/O."""

    def __init__(
        self,
        plant: Plant,
        endpoint: str = "udpin:127.0.0.1:14560",
        *,
        speedup: float | None = None,
        recorder: TruthRecorder | None = None,
        peer: tuple[str, int] | None = None,
        spin_s: float = DEFAULT_BUDGET_US * 1e-6,
    ):
        if speedup is not None and not (math.isfinite(speedup) and speedup > 0):
            raise SimLinkError(f"speedup must be a positive number, got {speedup}")
        if not (math.isfinite(spin_s) and spin_s >= 0.0):
            raise SimLinkError(f"the spin budget must be zero or more seconds, got {spin_s}")
        self.plant = plant
        plant.frames_ready()
        self.speedup = speedup
        self.recorder = recorder
        host, port = parse_udpin(endpoint)
        self.sock = bound_udp(host, port, SimLinkError, endpoint)
        self.address = self.sock.getsockname()
        self.mav = new_mavlink(PLANT_SYSTEM_ID, PLANT_COMPONENT_ID)
        self.identity = PlantIdentity(secrets.randbits(31), lockstep=speedup is None)
        self._identity_frame = encode_identity(self.mav, self.identity)  # constant: the codec's seq stays 0
        self.fixed_peer = peer is not None
        self.peer: tuple[str, int] | None = peer
        self.peer_ids: tuple[int, int] | None = None  # (system, component) of the pinned peer
        self._peer_heard = 0.0
        self._identity_acked = False  # the pinned peer has answered a state of this run
        # MORPH_COMPILED=0 keeps the old path whole, to measure against: the identity on every step
        self._identity_every = IDENTITY_EVERY_STEPS if kernels.requested() else 1
        self._last_command_us = -1
        self.max_steps: int | None = None
        self.stats = LinkStats()
        # lockstep: poll for the next command a while before blocking (morph_core.spinwait)
        self.spin = SpinWait(spin_s if speedup is None else 0.0)
        self._reported: set[str] = set()
        self._running = False
        self._stop = False
        self._next_heartbeat = 0.0
        self._next_flush = 0.0
        if recorder is not None:  # the initial state; no actuator position before a command
            none = ActuatorCommand(math.nan, math.nan, math.nan)
            recorder.record(plant.time_us, plant.state, plant.track_m, none, none, plant.wind_sample)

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
    def _send(self, data: bytes, addr=None) -> None:
        addr = addr or self.peer
        if addr is None:
            return
        try:
            self.sock.sendto(data, addr)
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
        self._send(self._identity_frame)

    def _send_state(self, addr=None, identity: bool = True) -> None:
        t0 = time.perf_counter()
        # One datagram per step: MAVLink parsers take several frames per datagram,
        # and one syscall instead of four is most of the send cost.
        head = self._identity_frame if identity else b""
        frames = self.plant.state_datagram(self.mav, head)
        self.stats.identity_states += identity
        t1 = time.perf_counter()
        self._send(frames, addr)
        self.stats.encode_s += t1 - t0
        self.stats.send_s += time.perf_counter() - t1
        self.stats.steps_sent += 1

    # --- physics --------------------------------------------------------
    def _step(self) -> None:
        if self.max_steps is not None and self.plant.steps >= self.max_steps:
            self._stop = True
            return
        t0 = time.perf_counter()
        p = self.plant
        p.step()
        self.stats.physics_s += time.perf_counter() - t0
        self.stats.cpu.tick(p.steps)
        self._send_state(identity=not self._identity_acked or p.steps % self._identity_every == 0)
        if self.recorder is not None:
            # after the state is out: the autopilot computes its command meanwhile
            t1 = time.perf_counter()
            self.recorder.record(*p.truth())
            self.stats.log_s += time.perf_counter() - t1

    # --- input ----------------------------------------------------------
    def _release_silent_peer(self, now: float) -> None:
        if self.peer is not None and not self.fixed_peer and now - self._peer_heard > PEER_TIMEOUT_S:
            log.info("sim-link peer %s:%d silent for %g s: released", *self.peer, PEER_TIMEOUT_S)
            self.peer, self.peer_ids = None, None

    def _is_peer(self, addr, msg) -> bool:
        """Pinned: only the pinned address and ids. Not yet pinned: anyone may ask (a HEARTBEAT)."""
        if self.peer is None:
            return True
        return addr == self.peer and (
            self.peer_ids is None or (msg.get_srcSystem(), msg.get_srcComponent()) == self.peer_ids
        )

    def _pin(self, addr, msg) -> None:
        if self.peer_ids is None or self.peer != addr:
            log.info(
                "sim-link peer is now %s:%d (system %d, component %d)",
                *addr,
                msg.get_srcSystem(),
                msg.get_srcComponent(),
            )
            self.peer, self.peer_ids = addr, (msg.get_srcSystem(), msg.get_srcComponent())
            self._identity_acked = False
            self._heartbeat()

    def _handle(self, data: bytes, addr) -> None:
        t0 = time.perf_counter()
        msgs = parse_sim_datagram(self.mav, data)
        self.stats.parse_s += time.perf_counter() - t0
        now = time.monotonic()
        self._release_silent_peer(now)
        for msg in msgs:
            kind = msg.get_type()
            if kind == "BAD_DATA":
                self.plant.faults.bad_bytes += 1
                self._report("bad_bytes", f"bad MAVLink data: {msg.reason}"[:80])
                continue
            if not self._is_peer(addr, msg):
                assert self.peer is not None  # anyone is a peer until one is pinned
                self.stats.foreign_datagrams += 1
                self._report(
                    "foreign",
                    f"ignoring sim-link traffic from {addr[0]}:{addr[1]} (serving {self.peer[0]}:{self.peer[1]})",
                )
                return
            if kind == "HIL_ACTUATOR_CONTROLS":
                self._pin(addr, msg)
                self._peer_heard = now
                self._command(msg)
            elif kind == "HEARTBEAT":
                if self.peer is not None:
                    self._peer_heard = now
                self._send_state(addr)  # the current state, not a step: lets a new peer start
            else:
                self.plant.faults.unknown_messages += 1
                self._report("unknown", f"ignoring unexpected {kind}")

    def _command(self, msg) -> None:
        self.stats.commands += 1
        wire = decode_command(msg)
        p = self.plant
        if self.speedup is None:
            if wire.time_us != p.time_us:
                # Not an answer to the current state: a duplicate, a re-send after our step was
                # lost, or from before a restart. Say where we are; never step twice.
                self.stats.resent_states += 1
                self._send_state()
                return
        elif not self._last_command_us <= wire.time_us <= p.time_us:
            self.stats.stale_commands += 1
            return
        self._last_command_us = wire.time_us
        self._identity_acked = True  # it answers a state of this run (module docstring)
        faults = p.faults
        before = (faults.nonfinite_commands, faults.out_of_range_commands)
        p.set_demand(wire.command)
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
            if p._compiled is not None:
                p._compiled.loaded()  # the clock starts once the compiled step can run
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
        """Run until :meth:`stop` (or ``max_steps`` physics steps: never one more, however fast they come)."""
        self.max_steps = max_steps
        self._next_heartbeat = time.monotonic()
        if self.speedup is None:
            self._serve_lockstep(max_steps)
        else:
            self._serve_realtime(max_steps)

    def _flush_log(self, now: float) -> None:
        """The held truth rows to the file: a file write, never a change to the flight."""
        if self.recorder is None:
            self._next_flush = math.inf  # nothing to write: no wake-up for it
            return
        self.recorder.flush()  # nothing held: nothing written
        self._next_flush = now + LOG_FLUSH_PERIOD_S

    def _serve_realtime(self, max_steps: int | None) -> None:
        while not self._stop and (max_steps is None or self.plant.steps < max_steps):
            now = time.monotonic()
            if now >= self._next_heartbeat:
                self._heartbeat()
                self._next_heartbeat = now + HEARTBEAT_PERIOD_S
            if now >= self._next_flush:
                self._flush_log(now)
            wait = min(self._next_heartbeat, self._next_flush) - now
            if self._running:
                due = self._due_steps(now)
                if due > 0:
                    for _ in range(due):
                        self._step()
                    self._drain(0.0)
                    continue
                wait = min(wait, self._next_step_wall() - now)
            self._drain(wait)

    def _serve_lockstep(self, max_steps: int | None) -> None:
        """Lockstep: wait for a datagram (or the next 1 Hz identity), take one, answer it. The wait
        polls the socket for up to the spin budget, then blocks in the select; one datagram per turn:
        no read that fails to end the turn. Held truth rows are written every
        :data:`LOG_FLUSH_PERIOD_S` of wall time, a quiet peer or not: the wall clock decides when a
        file is written, never what is flown."""
        sock, wait, monotonic, plant = self.sock, select.select, time.monotonic, self.plant

        def poll():
            try:
                return sock.recvfrom(65535)
            except OSError:  # nothing yet (the socket does not block), or an ICMP port unreachable
                return None

        while not self._stop and (max_steps is None or plant.steps < max_steps):
            now = monotonic()
            if now >= self._next_heartbeat:
                self._heartbeat()
                self._next_heartbeat = now + HEARTBEAT_PERIOD_S
            if now >= self._next_flush:
                self._flush_log(now)
            got = self.spin.wait(poll)
            if got is None:
                if not wait([sock], [], [], max(0.0, min(self._next_heartbeat, self._next_flush) - now))[0]:
                    continue
                got = poll()
                if got is None:  # an ICMP port unreachable from an earlier send, or nothing after all
                    continue
            self._handle(*got)

    def _next_step_wall(self) -> float:
        n = self.plant.steps - self._steps0 + 1
        assert self.speedup is not None  # real time only
        return self._clock0 + n * self.plant.settings.step_s / self.speedup

    def _due_steps(self, now: float) -> int:
        assert self.speedup is not None  # real time only
        dt_wall = self.plant.settings.step_s / self.speedup
        due = int((now - self._clock0) / dt_wall) - (self.plant.steps - self._steps0)
        max_due = max(1, int(_MAX_LAG_S / dt_wall))
        if due > max_due:  # too slow for this speedup: drop the backlog, keep pace from now
            self.stats.lag_skips += 1
            self._clock0 = now - (self.plant.steps - self._steps0 + max_due) * dt_wall
            due = max_due
        return due
