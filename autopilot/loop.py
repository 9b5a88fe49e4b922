"""The autopilot process: one select loop over the sim link and every GCS link.

The control step has priority. Each turn of the loop first takes what the
plant sent and answers a completed step with its command at once (lockstep
runs as fast as both processes allow); only then does it serve GCS traffic,
and at most GCS_MESSAGES_PER_TURN messages of it, so no burst from a ground
station can delay a control step by more than one small slice of work.
GCS datagrams are parsed into a bounded inbox per link (round robin between
links, overflow dropped and counted); telemetry, heartbeats, failsafes,
parameter streams and protocol retries run on the wall clock.

No exception from a link handler leaves its service: it is counted, reported
once by STATUSTEXT, and the message dropped (:class:`autopilot.faults.FaultLog`).
"""

from __future__ import annotations

import logging
import select
import time
from collections import deque
from typing import Protocol

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from morph_core.gcs_wire import statustext_chunks
from morph_core.simlink import SimState
from morph_core.spinwait import DEFAULT_BUDGET_US, SpinWait
from morph_core.stepcpu import StepCpu

from .events import Reached
from .faults import FaultLog
from .gcs.commands import CommandService
from .gcs.links import VEHICLE_COMPONENT_ID, VEHICLE_SYSTEM_ID, Link
from .gcs.mission_service import MissionService
from .gcs.params_service import ParamService
from .gcs.signing import Signing, SigningService
from .gcs.telemetry import LinkSchedules, TelemetryBuilder
from .plant_link import PlantLink
from .vehicle import Vehicle

log = logging.getLogger("autopilot")
M = mavlink
HOUSEKEEPING_PERIOD_S = 0.002
FAILSAFE_RESEND_S = 0.5
FLIGHT_LOG_WRITE_S = 0.2  # held --flight-log rows reach the file at least this often (wall time)
GCS_MESSAGES_PER_TURN = 16  # GCS messages served between two looks at the sim link
GCS_DATAGRAMS_PER_READ = 8  # datagrams taken from one GCS socket per turn ...
GCS_FRAMES_PER_READ = 32  # ... or fewer, once this many frames are parsed (a frame costs ~20 us)
GCS_INBOX_CAP = 128  # parsed GCS messages waiting per link; beyond, dropped and counted
_LATENCY_RING = 1 << 17


class GcsService(Protocol):
    """A service of GCS messages: ``handle`` answers True when the message was its own."""

    def handle(self, link: Link, msg) -> bool: ...


class Outbox:
    """Where services send: a reply on one link, or a broadcast on all."""

    def __init__(self, links: list[Link], telemetry: TelemetryBuilder):
        self.links = links
        self.telemetry = telemetry
        self._text_id = 0  # id of the last chunked STATUSTEXT (1..65535; 0 means "one chunk")

    def reply(self, link: Link, msg) -> None:
        link.send_msg(msg)

    def broadcast(self, msg) -> None:
        for link in self.links:
            link.send_msg(msg)

    def statustext(self, severity: int, text: str, link: Link | None = None) -> None:
        """One text; beyond 50 bytes in chunks sharing a non-zero id (MAVLink 2 ``id``/``chunk_seq``)."""
        chunks = statustext_chunks(text)
        text_id = 0
        if len(chunks) > 1:
            self._text_id = self._text_id % 0xFFFF + 1
            text_id = self._text_id
        for seq, chunk in enumerate(chunks):
            msg = M.MAVLink_statustext_message(severity, chunk, text_id, seq)
            if link is None:
                self.broadcast(msg)
            else:
                self.reply(link, msg)


class AutopilotLoop:
    def __init__(
        self,
        vehicle: Vehicle,
        links: list[Link],
        sim_url: str,
        flight_log=None,
        model_link=None,
        system_id: int = VEHICLE_SYSTEM_ID,
        signing: Signing | None = None,
        spin_s: float = DEFAULT_BUDGET_US * 1e-6,
    ):
        self.v = vehicle
        self.system_id = system_id
        self.flight_log = flight_log
        self.model_link = model_link
        self.links = links
        self.plant = PlantLink(sim_url, system_id, VEHICLE_COMPONENT_ID)
        # in lockstep, with a command out: poll for the plant's answer a while before blocking (morph_core.spinwait)
        self.spin = SpinWait(spin_s)
        self.telemetry = TelemetryBuilder(vehicle)
        self.schedules = LinkSchedules()  # stream rates per link, as ArduPilot keeps them per channel
        self.out = Outbox(links, self.telemetry)
        self.faults = FaultLog(lambda sev, text: self.out.statustext(sev, text))
        self.params = ParamService(vehicle.params, self.out)
        self.missions = MissionService(vehicle.missions, vehicle, self.out, time.monotonic)
        self.commands = CommandService(
            vehicle, self.out, self.schedules, self.telemetry, system_id, self.missions.reached_record
        )
        self.signing = signing
        services: list[GcsService] = [self.commands, self.params, self.missions]
        if signing is not None:
            signing.on_refused = lambda kind, text: self.faults.count(f"signing: {kind}", text)
            services.insert(0, SigningService(signing, self.out))
        self.services = tuple(services)
        self.inbox: dict[Link, deque] = {link: deque() for link in links}
        self.not_for_us = 0
        self.latency_s = np.zeros(_LATENCY_RING)
        self.gap_s = np.zeros(_LATENCY_RING)  # wall time between consecutive commands (real time)
        self.gaps = 0
        self._last_command_perf: float | None = None
        self.steps = 0
        self.cpu = StepCpu()  # the loop thread's CPU per control step (benchmarks)
        self._last_step: SimState | None = None
        self._awaiting_step = False
        self._stop = False
        self._next_heartbeat = 0.0
        self._next_plant_hello = 0.0
        self._next_log_write = 0.0
        self._next_housekeeping = 0.0
        self._last_resend = 0.0
        self._sockets: dict = {}
        self._select_list: list = []
        self._refresh_sockets()

    @property
    def commands_sent(self) -> int:
        return self.plant.commands_sent

    def stop(self) -> None:
        self._stop = True

    def close(self) -> None:
        self.plant.close()
        for link in self.links:
            link.close()
        if self.signing is not None:
            self.faults.guard("signing state", self.signing.flush)

    def _refresh_sockets(self) -> None:
        self._sockets = {self.plant.sock: None}
        for link in self.links:
            for s in link.sockets():
                self._sockets[s] = link
        self._select_list = list(self._sockets)  # what every turn waits on, built when it changes

    # --- sim link -----------------------------------------------------------
    def _send_command(self, cmd, answering_time_us: int, now: float) -> None:
        self.plant.send_command(cmd, answering_time_us, now, armed=True)

    def _read_sim(self) -> None:
        t_in = time.perf_counter()
        now = time.monotonic()
        steps, heard = self.plant.read(now)
        if heard:
            self.v.on_plant_message(now)
        for step in steps:
            self._last_step = step
            self._control(step, now, t_in)

    def _control(self, step, now: float, t_in: float) -> None:
        try:
            cmd = self.v.on_step(step, now)
        except Exception as exc:  # a bug or an input nobody foresaw: hold the trim, keep flying
            self.faults.count(
                f"control step: {type(exc).__name__}",
                "control step failed: holding trim outputs",
                severity=M.MAV_SEVERITY_ERROR,
                exc=exc,
            )
            cmd = self.v.safe_command() if self.v.armed else None
        if self.v.events:
            self._send_events()  # what the step said (a mission item reached) goes before its command
        self._awaiting_step = cmd is not None
        if cmd is None:
            self._last_command_perf = None  # disarmed: the next command starts a new run of steps
            return
        self._send_command(cmd, step.time_us, now)
        t_out = time.perf_counter()
        self.latency_s[self.steps % _LATENCY_RING] = t_out - t_in  # state in to command out, nothing after
        self.steps += 1
        self.cpu.tick(self.steps)
        if self._last_command_perf is not None:
            self.gap_s[self.gaps % _LATENCY_RING] = t_out - self._last_command_perf
            self.gaps += 1
        self._last_command_perf = t_out
        if self.flight_log is not None:
            self.faults.guard("flight log", self.flight_log.record, step, cmd)
        if self.model_link is not None:
            self.faults.guard("flight data", self.model_link.record, step, cmd)
        self.faults.guard("controller refresh", self.v.after_command)

    def _kick(self) -> None:
        """Just armed (or the plant came back): in lockstep nothing moves until we command."""
        if self.v.armed and not self._awaiting_step and self._last_step is not None:
            self._control(self._last_step, time.monotonic(), time.perf_counter())

    # --- GCS ------------------------------------------------------------------
    def _pump_gcs(self, link: Link, sock) -> None:
        """Parse what one GCS socket holds into the link's inbox (bounded)."""
        box = self.inbox[link]
        if len(box) >= GCS_MESSAGES_PER_TURN:
            return  # a turn's worth is waiting: serve it first; the kernel buffer holds (or drops) the rest
        now = time.monotonic()
        for msg in link.read(sock, GCS_DATAGRAMS_PER_READ, GCS_FRAMES_PER_READ):
            if msg.get_srcSystem() == self.system_id and msg.get_srcComponent() == VEHICLE_COMPONENT_ID:
                continue  # our own echo (e.g. a GCS forwarding)
            if msg.get_type() == "HEARTBEAT":
                if msg.type == M.MAV_TYPE_GCS:
                    link.last_heartbeat_s = now
                self.missions.heartbeat(link, msg)  # a restarted ground station numbers frames from 0
                continue
            if len(box) >= GCS_INBOX_CAP:
                self.faults.count("gcs overflow", f"GCS input faster than served on {link.url}: dropped")
                continue
            box.append(msg)
        if len(link.sockets()) != sum(1 for l in self._sockets.values() if l is link):
            self._refresh_sockets()  # a TCP client came or went

    def _serve_gcs(self) -> None:
        """At most GCS_MESSAGES_PER_TURN queued messages, one link at a time in turn."""
        served = 0
        while served < GCS_MESSAGES_PER_TURN:
            progressed = False
            for link, box in self.inbox.items():
                if box and served < GCS_MESSAGES_PER_TURN:
                    self._handle_gcs(link, box.popleft())
                    served += 1
                    progressed = True
            if not progressed:
                break
        if served:
            self._kick()

    def _for_us(self, msg) -> bool:
        """MAVLink routing: a message with a target is ours if it names our system (or broadcast 0)
        and our component (or 0). One for another vehicle on a shared link is not an error."""
        system = getattr(msg, "target_system", getattr(msg, "target", 0))
        component = getattr(msg, "target_component", 0)
        return system in (0, self.system_id) and component in (0, VEHICLE_COMPONENT_ID)

    def _handle_gcs(self, link: Link, msg) -> None:
        if not self._for_us(msg):
            self.not_for_us += 1
            return
        armed_mode = (self.v.armed, self.v.mode)
        for service in self.services:
            try:
                if service.handle(link, msg):
                    break
            except Exception as exc:
                kind = msg.get_type()
                self.faults.count(
                    f"{kind}: {type(exc).__name__}", f"bad {kind} dropped ({type(exc).__name__})", exc=exc
                )
                break
        self._send_events()
        if (self.v.armed, self.v.mode) != armed_mode:
            # Ground stations read arming and mode from HEARTBEAT only: say it now.
            self.out.broadcast(self.telemetry.heartbeat())

    def _send_events(self) -> None:
        """What the vehicle (and the model link) queued since the last look, in order, on every link."""
        for event in self.v.events.drain():
            if isinstance(event, Reached):
                self.missions.reached(event.seq)
            else:
                self.out.statustext(event.severity, event.text)

    def _gcs_pending(self) -> bool:
        return any(self.inbox.values())

    def last_gcs_heartbeat(self) -> float | None:
        beats = [l.last_heartbeat_s for l in self.links if l.last_heartbeat_s is not None]
        return max(beats) if beats else None

    # --- periodic ---------------------------------------------------------------
    def _housekeeping(self, now: float) -> None:
        if now >= self._next_heartbeat:
            self.out.broadcast(self.telemetry.heartbeat())
            self._next_heartbeat = now + 1.0
        if now >= self._next_plant_hello:
            self.plant.hello()  # the plant answers with its current state
            self._next_plant_hello = now + 1.0
        if self.flight_log is not None and now >= self._next_log_write:
            # a file write, never a change to the flight: a reader (or a crash) is at most this far behind
            self.faults.guard("flight log", self.flight_log.flush)
            self._next_log_write = now + FLIGHT_LOG_WRITE_S
        built: dict[int, object] = {}  # each message built once per tick, sent on every link due
        for link, due in self.schedules.due(self.links, now):
            for msg_id in due:
                if msg_id not in built:
                    built[msg_id] = self.faults.guard("telemetry", self.telemetry.build, msg_id)
                if built[msg_id] is not None:
                    link.send_msg(built[msg_id])
        self.faults.guard("parameter stream", self.params.tick)
        if self.signing is not None:
            self.faults.guard("signing state", self.signing.tick, now)
        self.faults.guard("mission protocol", self.missions.tick, now)
        if self.model_link is not None:
            self.faults.guard("model link", self._model_housekeeping, now)
        self.v.check_failsafes(now, self.last_gcs_heartbeat())
        self._send_events()
        if self.v.armed and self.v.plant_failsafe and now - self._last_resend >= FAILSAFE_RESEND_S:
            # Hold safe outputs; in lockstep this also restarts a plant that came back. A lockstep step
            # still waiting for its command gets that command again instead: the plant would fly safe
            # outputs sent in its place as the step's, and a slow machine would change the flight.
            if not self.plant.resend_pending(now):
                t_us = self._last_step.time_us if self._last_step is not None else 0
                self._send_command(self.v.safe_command(), t_us, now)
            self._last_resend = now

    def _model_housekeeping(self, now: float) -> None:
        """Runs between two control steps, so a model swap can never split one."""
        self.model_link.tick(now)
        t = self.v.state.time_s if self.v.state else 0.0
        model = self.model_link.poll(self.v.armed, self.steps, t)
        # The validator built this controller with the model on its worker thread already
        # (autopilot.flyable); this refusal is the backstop for what changed since.
        if model is not None and not self.v.set_model(model):
            self.model_link.refuse_last(f"not usable by the controller {self.v.controller.name}", self.steps, t)

    def run(self, max_steps: int | None = None) -> None:
        while not self._stop and (max_steps is None or self.steps < max_steps):
            now = time.monotonic()
            if now >= self._next_housekeeping:
                self._housekeeping(now)
                self._next_housekeeping = now + HOUSEKEEPING_PERIOD_S
            self.plant.resend_due(now)
            wake = min(self._next_housekeeping, self._next_heartbeat)
            deadline = self.plant.next_deadline()
            if deadline is not None:
                wake = min(wake, deadline)
            timeout = 0.0 if self._gcs_pending() else max(0.0, wake - now)
            try:
                readable = self.spin.wait(self._readable) if timeout > 0.0 and self.plant.awaiting_step() else None
                if readable is None:
                    readable, _, _ = select.select(self._select_list, [], [], timeout)
            except (OSError, ValueError):  # a TCP client socket closed under us
                self._refresh_sockets()
                continue
            if self.plant.sock in readable:
                self._read_sim()
            for sock in readable:
                link = self._sockets.get(sock)
                if link is not None:
                    self._pump_gcs(link, sock)
            self._serve_gcs()

    def _readable(self) -> list:
        """The sockets readable now, without waiting."""
        return select.select(self._select_list, [], [], 0.0)[0]

    def latency_stats(self) -> dict:
        n = min(self.steps, _LATENCY_RING)
        if n == 0:
            return {"steps": 0}
        lat = self.latency_s[:n] * 1e6
        return {
            "steps": self.steps,
            "median_us": float(np.median(lat)),
            "p99_us": float(np.percentile(lat, 99)),
            "max_us": float(lat.max()),
        }

    def gap_stats(self) -> dict:
        """Wall time between consecutive commands (in real time: the control step's regularity)."""
        n = min(self.gaps, _LATENCY_RING)
        if n == 0:
            return {"gaps": 0}
        gap = self.gap_s[:n] * 1e3
        return {
            "gaps": self.gaps,
            "median_ms": float(np.median(gap)),
            "p99_ms": float(np.percentile(gap, 99)),
            "max_ms": float(gap.max()),
        }

    def stats(self) -> dict:
        return {
            "latency": self.latency_stats(),
            "loop_cpu": self.cpu.as_dict(),
            "command_gap": self.gap_stats(),
            "commands_sent": self.commands_sent,
            "sim_link": self.plant.stats(),
            "spin": self.spin.stats(),
            "faults": self.faults.as_dict(),
            "not_for_us": self.not_for_us,
            "missions": self.missions.stats(),
            "gcs": {l.url: l.stats() for l in self.links},
            "signing": self.signing.stats() if self.signing is not None else None,
        }
