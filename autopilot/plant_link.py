"""The autopilot's end of the sim link: steps in from its plant only, commands out, re-sent when lost.

- The UDP socket is connected to the plant's address, so the kernel drops
  datagrams from anyone else; frames from other MAVLink ids than the plant's
  are dropped by the step parser (:class:`morph_core.simlink.StepAssembler`).
- Every step carries the plant's identity (a random run id and the lockstep
  flag). Within one run a step no newer than the last is a duplicate or a
  reordered old one: dropped and counted, never flown. A new run id is a
  restarted plant, told apart from reordering without looking at time.
- A command carries the plant time of the state it answers. In lockstep the
  plant steps only for an answer to its current state and re-sends that state
  for anything else, so re-sending a command is always safe: when no newer
  step has arrived within the re-send timeout (a smoothed round trip plus two deviations, 1 to 50 ms),
  the same command goes out again. A lossy link then costs speed, never the
  flight: the truth log is the same as on a clean link.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from morph_core.endpoints import connected_udp, parse_endpoint
from morph_core.errors import SimLinkError
from morph_core.simlink import ActuatorCommand, SimState, StepAssembler, encode_command, new_mavlink

RESEND_MIN_S = 0.001
RESEND_MAX_S = 0.05
RESEND_INITIAL_S = 0.02
# Loss on a sim link is random, not congestion: the first re-sends of a command go out at the base timeout;
# only a longer silence (a plant paused or gone) backs off, doubling per re-send up to RESEND_MAX_S.
RESENDS_BEFORE_BACKOFF = 3
# The timeout is the smoothed round trip plus this many deviations (TCP takes 4): a re-send is idempotent
# here (the plant answers a command for an older state with that state again, dropped as a duplicate), so
# one too early costs a datagram, one too late the whole wait.
RTTVAR_FACTOR = 2.0
MAX_DATAGRAMS_PER_READ = 256  # the plant sends one per step; more at once is a backlog, read next turn


class PlantLink:
    """Sim-link client of the vehicle loop: ``read`` steps, ``send_command``, ``resend_due``."""

    def __init__(self, url: str, system_id: int, component_id: int):
        _, host, port = parse_endpoint(url, ("udpout",), SimLinkError, "the sim link (the plant's udpin)")
        self.plant_addr = (host, port)
        # connected: only the plant's datagrams reach this socket
        self.sock = connected_udp(host, port, SimLinkError, f"the plant at {host}:{port}")
        self.mav = new_mavlink(system_id, component_id)
        self.assembler = StepAssembler()
        self.run_id: int | None = None
        self.lockstep = True
        self.last_time_us = -1
        self.restarts = 0
        self.stale_steps = 0
        self.commands_sent = 0
        self.resends = 0
        self.datagrams = 0
        self._pending: bytes | None = None  # the last command, while no newer step has come
        self._pending_sent_s = 0.0
        self._deadline_s = 0.0
        self._resends_of_pending = 0  # re-sends of the pending command: the backoff
        self._retransmitted = False
        self._srtt: float | None = None
        self._rttvar = 0.0

    # --- timing -------------------------------------------------------------
    @property
    def resend_timeout_s(self) -> float:
        if self._srtt is None:
            base = RESEND_INITIAL_S
        else:
            base = self._srtt + RTTVAR_FACTOR * self._rttvar
        doublings = min(max(0, self._resends_of_pending - RESENDS_BEFORE_BACKOFF + 1), 16)
        return min(RESEND_MAX_S, max(RESEND_MIN_S, base) * 2.0**doublings)

    def _rtt_sample(self, rtt: float) -> None:
        if self._srtt is None:
            self._srtt, self._rttvar = rtt, rtt / 2.0
        else:
            self._rttvar = 0.75 * self._rttvar + 0.25 * abs(self._srtt - rtt)
            self._srtt = 0.875 * self._srtt + 0.125 * rtt

    def awaiting_step(self) -> bool:
        """In lockstep, a command is out and its step has not come yet: the plant answers it next."""
        return self.lockstep and self._pending is not None

    def next_deadline(self) -> float | None:
        """When a re-send is due (monotonic seconds), or None."""
        return self._deadline_s if self._pending is not None else None

    # --- in -------------------------------------------------------------------
    def read(self, now: float) -> tuple[list[SimState], bool]:
        """(new steps in order, whether anything at all arrived from the plant)."""
        steps, heard = [], False
        for _ in range(MAX_DATAGRAMS_PER_READ):
            try:
                data = self.sock.recv(65535)
            except OSError:  # drained, or ECONNREFUSED: no plant there (yet)
                break
            heard = True
            self.datagrams += 1
            for step in self.assembler.feed(data):
                if self._accept(step):
                    steps.append(step)
        if steps and self._pending is not None:
            if not self._retransmitted:
                self._rtt_sample(now - self._pending_sent_s)  # Karn: no sample from a re-sent command
            self._pending = None
            self._resends_of_pending = 0
        return steps, heard

    def _accept(self, step: SimState) -> bool:
        ident = step.plant
        assert ident is not None  # StepAssembler completes a step only with the plant's identity
        if ident.run_id != self.run_id:
            if self.run_id is not None:
                self.restarts += 1
            self.run_id, self.lockstep = ident.run_id, ident.lockstep
        elif step.time_us <= self.last_time_us:
            self.stale_steps += 1
            return False
        self.last_time_us = step.time_us
        return True

    # --- out ------------------------------------------------------------------
    def _send(self, data: bytes) -> None:
        try:
            self.sock.send(data)
        except OSError:
            pass  # no plant listening yet, or buffer full: UDP semantics

    def send_command(self, cmd: ActuatorCommand, answering_time_us: int, now: float, *, armed: bool) -> None:
        """Command the plant; ``answering_time_us`` is the time of the state it was computed from."""
        data = encode_command(self.mav, answering_time_us, cmd, armed=armed, lockstep=True)
        self._send(data)
        self.commands_sent += 1
        if self.lockstep:
            self._pending, self._pending_sent_s, self._retransmitted = data, now, False
            self._resends_of_pending = 0
            self._deadline_s = now + self.resend_timeout_s

    def resend_pending(self, now: float) -> bool:
        """Re-send the last command now if no newer step has come (lockstep only); False when there is none.

        In lockstep the plant waits for this step's command: a different one sent in its place would be
        flown as the step's, so a silent plant is prompted with the same command, never with another."""
        if not self.lockstep or self._pending is None:
            return False
        self._send(self._pending)
        self.resends += 1
        self._retransmitted = True
        return True

    def resend_due(self, now: float) -> None:
        """Re-send the last command if no newer step came in time (lockstep only)."""
        if self._pending is None or now < self._deadline_s:
            return
        self._send(self._pending)
        self.resends += 1
        self._retransmitted = True
        self._resends_of_pending += 1
        self._deadline_s = now + self.resend_timeout_s

    def hello(self) -> None:
        """A HEARTBEAT: the plant answers with its current state (no step)."""
        self._send(
            self.mav.heartbeat_encode(
                mavlink.MAV_TYPE_FIXED_WING, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, mavlink.MAV_STATE_ACTIVE
            ).pack(self.mav)
        )

    def stats(self) -> dict:
        return {
            "commands_sent": self.commands_sent,
            "resends": self.resends,
            "restarts": self.restarts,
            "stale_steps": self.stale_steps,
            "datagrams": self.datagrams,
            "bad_frames": self.assembler.bad_frames,
            "foreign_frames": self.assembler.foreign_frames,
            "incomplete_steps": self.assembler.incomplete_steps,
            "lockstep": self.lockstep,
            "resend_timeout_ms": 1e3 * self.resend_timeout_s,
        }

    def close(self) -> None:
        self.sock.close()
