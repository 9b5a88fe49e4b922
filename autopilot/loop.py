"""The autopilot process: one select loop over the sim link and every GCS link.

A completed sim-link step is turned into a command and sent back at once
(lockstep runs as fast as both processes allow); GCS traffic is served as it
arrives; telemetry, heartbeats, failsafes and protocol retries run on the
wall clock.
"""
from __future__ import annotations

import logging
import select
import time

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from morph_core.endpoints import client_udp, parse_endpoint
from morph_core.errors import SimLinkError
from morph_core.simlink import StepAssembler, encode_command, new_mavlink

from .gcs.commands import CommandService
from .gcs.links import VEHICLE_COMPONENT_ID, VEHICLE_SYSTEM_ID, Link
from .gcs.mission_service import MissionService
from .gcs.params_service import ParamService
from .gcs.telemetry import Schedule, TelemetryBuilder
from .vehicle import Vehicle

log = logging.getLogger("autopilot")
M = mavlink
HOUSEKEEPING_PERIOD_S = 0.002
FAILSAFE_RESEND_S = 0.5
_LATENCY_RING = 1 << 17


class Outbox:
    """Where services send: a reply on one link, or a broadcast on all."""

    def __init__(self, links: list[Link], telemetry: TelemetryBuilder):
        self.links = links
        self.telemetry = telemetry

    def reply(self, link: Link, msg) -> None:
        link.send_msg(msg)

    def broadcast(self, msg) -> None:
        for link in self.links:
            link.send_msg(msg)

    def statustext(self, severity: int, text: str, link: Link | None = None) -> None:
        msg = M.MAVLink_statustext_message(severity, text.encode()[:50])
        if link is None:
            self.broadcast(msg)
        else:
            self.reply(link, msg)


class AutopilotLoop:
    def __init__(self, vehicle: Vehicle, links: list[Link], sim_url: str, flight_log=None, model_link=None,
                 system_id: int = VEHICLE_SYSTEM_ID):
        self.v = vehicle
        self.system_id = system_id
        self.flight_log = flight_log
        self.model_link = model_link
        if model_link is not None:   # what each flight batch says of the vehicle, asked once per batch
            model_link.describe = lambda: {"sysid": system_id, "mode": self.v.mode_name}
        self.links = links
        _, host, port = parse_endpoint(sim_url, ("udpout",), SimLinkError, "the sim link (the plant's udpin)")
        self.plant_addr = (host, port)
        self.sim = client_udp(host)
        self.sim_mav = new_mavlink(system_id, VEHICLE_COMPONENT_ID)
        self.assembler = StepAssembler()
        self.telemetry = TelemetryBuilder(vehicle)
        self.schedule = Schedule()
        self.out = Outbox(links, self.telemetry)
        vehicle.notify = lambda sev, text: self.out.statustext(sev, text)
        self.params = ParamService(vehicle.params, self.out)
        self.missions = MissionService(vehicle.missions, vehicle, self.out, time.monotonic)
        vehicle.on_reached = self.missions.reached
        self.commands = CommandService(vehicle, self.out, self.schedule, self.telemetry, system_id)
        self.services = (self.commands, self.params, self.missions)
        self.latency_s = np.zeros(_LATENCY_RING)
        self.steps = 0
        self.commands_sent = 0
        self._last_step = None
        self._awaiting_step = False
        self._stop = False
        self._next_heartbeat = 0.0
        self._next_plant_hello = 0.0
        self._next_housekeeping = 0.0
        self._last_resend = 0.0
        self._sockets: dict = {}
        self._refresh_sockets()

    def stop(self) -> None:
        self._stop = True

    def close(self) -> None:
        self.sim.close()
        for link in self.links:
            link.close()

    def _refresh_sockets(self) -> None:
        self._sockets = {self.sim: None}
        for link in self.links:
            for s in link.sockets():
                self._sockets[s] = link

    # --- sim link -----------------------------------------------------------
    def _send_plant(self, data: bytes) -> None:
        try:
            self.sim.sendto(data, self.plant_addr)
        except OSError:
            pass

    def _send_command(self, cmd, armed: bool) -> None:
        t = self.v.state.time_s if self.v.state else 0.0
        self._send_plant(encode_command(self.sim_mav, int(t * 1e6), cmd, armed=armed, lockstep=True))
        self.commands_sent += 1

    def _read_sim(self) -> None:
        while True:
            try:
                data = self.sim.recv(65535)
            except OSError:
                return
            t_in = time.perf_counter()
            now = time.monotonic()
            self.v.on_plant_message(now)
            stepped = False
            for step in self.assembler.feed(data):
                self._last_step = step
                self._control(step, now, t_in)
                stepped = True
            if stepped:
                # Back to select after a control step: when a controller's work after the command
                # outlasts the plant's lockstep reply, the next step is always waiting here, and
                # draining it would starve the GCS sockets (heartbeats unread: GCS failsafe).
                return

    def _control(self, step, now: float, t_in: float) -> None:
        cmd = self.v.on_step(step, now)
        self._awaiting_step = cmd is not None
        if cmd is not None:
            self._send_command(cmd, armed=True)
            if self.flight_log is not None:
                self.flight_log.record(step, cmd)
            if self.model_link is not None:
                self.model_link.record(step, cmd)
            self.latency_s[self.steps % _LATENCY_RING] = time.perf_counter() - t_in
            self.steps += 1
            self.v.after_command()

    def _kick(self) -> None:
        """Just armed (or the plant came back): in lockstep nothing moves until we command."""
        if self.v.armed and not self._awaiting_step and self._last_step is not None:
            self._control(self._last_step, time.monotonic(), time.perf_counter())

    # --- GCS ------------------------------------------------------------------
    def _read_gcs(self, link: Link, sock) -> None:
        now = time.monotonic()
        for msg in link.read(sock):
            if msg.get_srcSystem() == self.system_id and msg.get_srcComponent() == VEHICLE_COMPONENT_ID:
                continue   # our own echo (e.g. a GCS forwarding)
            if msg.get_type() == "HEARTBEAT":
                if msg.type == M.MAV_TYPE_GCS:
                    link.last_heartbeat_s = now
                continue
            armed_mode = (self.v.armed, self.v.mode)
            for service in self.services:
                if service.handle(link, msg):
                    break
            if (self.v.armed, self.v.mode) != armed_mode:
                # Ground stations read arming and mode from HEARTBEAT only: say it now.
                self.out.broadcast(self.telemetry.heartbeat())
        self._kick()
        if len(link.sockets()) != sum(1 for l in self._sockets.values() if l is link):
            self._refresh_sockets()   # a TCP client came or went

    def last_gcs_heartbeat(self) -> float | None:
        beats = [l.last_heartbeat_s for l in self.links if l.last_heartbeat_s is not None]
        return max(beats) if beats else None

    # --- periodic ---------------------------------------------------------------
    def _housekeeping(self, now: float) -> None:
        if now >= self._next_heartbeat:
            self.out.broadcast(self.telemetry.heartbeat())
            self._next_heartbeat = now + 1.0
        if now >= self._next_plant_hello:
            # The plant answers a new peer's heartbeat with its current state.
            self._send_plant(self.sim_mav.heartbeat_encode(M.MAV_TYPE_FIXED_WING, M.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                           0, 0, M.MAV_STATE_ACTIVE).pack(self.sim_mav))
            self._next_plant_hello = now + 1.0
        for msg_id in self.schedule.due(now):
            msg = self.telemetry.build(msg_id)
            if msg is not None:
                self.out.broadcast(msg)
        self.missions.tick(now)
        if self.model_link is not None:
            self._model_housekeeping(now)
        self.v.check_failsafes(now, self.last_gcs_heartbeat())
        if self.v.armed and self.v.plant_failsafe and now - self._last_resend >= FAILSAFE_RESEND_S:
            # Hold safe outputs; in lockstep this also restarts a plant that came back.
            self._send_command(self.v.safe_command(), armed=True)
            self._last_resend = now

    def _model_housekeeping(self, now: float) -> None:
        """Runs between two control steps, so a model swap can never split one."""
        self.model_link.tick(now)
        t = self.v.state.time_s if self.v.state else 0.0
        model = self.model_link.poll(self.v.armed, self.steps, t)
        if model is not None and not self.v.set_model(model):
            self.model_link.refuse_last(f"not usable by the controller {self.v.controller.name}", self.steps, t)

    def run(self, max_steps: int | None = None) -> None:
        while not self._stop and (max_steps is None or self.steps < max_steps):
            now = time.monotonic()
            if now >= self._next_housekeeping:
                self._housekeeping(now)
                self._next_housekeeping = now + HOUSEKEEPING_PERIOD_S
            timeout = max(0.0, min(self._next_housekeeping, self._next_heartbeat) - now)
            try:
                readable, _, _ = select.select(list(self._sockets), [], [], timeout)
            except (OSError, ValueError):   # a TCP client socket closed under us
                self._refresh_sockets()
                continue
            for sock in readable:
                if sock is self.sim:
                    self._read_sim()
                else:
                    link = self._sockets.get(sock)
                    if link is not None:
                        self._read_gcs(link, sock)

    def latency_stats(self) -> dict:
        n = min(self.steps, _LATENCY_RING)
        if n == 0:
            return {"steps": 0}
        lat = self.latency_s[:n] * 1e6
        return {"steps": self.steps, "median_us": float(np.median(lat)), "p99_us": float(np.percentile(lat, 99)),
                "max_us": float(lat.max())}
