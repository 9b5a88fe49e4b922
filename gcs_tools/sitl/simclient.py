"""A minimal sim-link client: what an autopilot (or a test) needs to drive the plant.

Plain UDP plus pymavlink's codec, one object per connection, explicit
timeouts on the monotonic clock.
"""

from __future__ import annotations

import select
import time
from dataclasses import dataclass

from morph_core.endpoints import connected_udp, parse_endpoint
from morph_core.errors import SimLinkError
from morph_core.simlink import ActuatorCommand, SimState, StepAssembler, encode_command, new_mavlink

CLIENT_SYSTEM_ID = 1
CLIENT_COMPONENT_ID = 1


@dataclass
class SimClient:
    """Connects to a plant at (host, port) and exchanges lockstep frames. ``timeout_s``: how long a wait for
    a step may take before the plant counts as gone. A lockstep plant answers every command, so a slow
    answer is a busy machine, not a lost step: the first step loads the compiled kernels, and on a loaded
    machine that alone took over 2 s."""

    host: str
    port: int
    timeout_s: float = 30.0

    def __post_init__(self) -> None:
        self.sock = connected_udp(self.host, self.port, SimLinkError, f"the plant at {self.host}:{self.port}")
        self.mav = new_mavlink(CLIENT_SYSTEM_ID, CLIENT_COMPONENT_ID)
        self.assembler = StepAssembler()
        self.last: SimState | None = None

    @classmethod
    def from_endpoint(cls, endpoint: str, **kw) -> SimClient:
        """From the plant's ``udpin:HOST:PORT`` endpoint."""
        _, host, port = parse_endpoint(endpoint, ("udpin",), SimLinkError, "a plant endpoint")
        return cls(host, port, **kw)

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> SimClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def send(self, data: bytes) -> None:
        try:
            self.sock.send(data)
        except ConnectionRefusedError:  # an ICMP echo of an earlier send: no plant there (yet)
            pass

    def hello(self) -> SimState:
        """Announce ourselves with a HEARTBEAT; the plant answers with its current state."""
        self.send(self.mav.heartbeat_encode(6, 8, 0, 0, 4).pack(self.mav))
        return self.receive_step()

    def step(self, cmd: ActuatorCommand, *, armed: bool = True, lockstep: bool = True) -> SimState:
        """Send one command and wait for the step it causes."""
        time_us = self.last.time_us if self.last is not None else 0
        self.send(encode_command(self.mav, time_us, cmd, armed=armed, lockstep=lockstep))
        return self.receive_step()

    def receive_step(self) -> SimState:
        """Block until a whole step (ending in HIL_STATE_QUATERNION) has arrived."""
        deadline = time.monotonic() + self.timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise SimLinkError(f"no state from the plant at {self.host}:{self.port} within {self.timeout_s} s")
            readable, _, _ = select.select([self.sock], [], [], remaining)
            if not readable:
                continue
            try:
                data = self.sock.recv(65535)
            except ConnectionRefusedError:  # nothing listens at the plant's address: keep waiting
                time.sleep(min(remaining, 0.05))
                continue
            steps = self.assembler.feed(data)
            if steps:
                self.last = steps[-1]
                return self.last

    @property
    def statustexts(self) -> list[str]:
        return self.assembler.statustexts
