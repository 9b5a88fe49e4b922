"""A UDP proxy that impairs a link: loss, duplication and reordering, seeded.

Put between the autopilot and its plant (the autopilot's ``--sim`` points at
:attr:`ImpairedLink.port`, the proxy forwards to the plant), it shows what a
lossy sim link does to lockstep: the speed changes, the flight must not.
Reordering delays a datagram by ``delay_s`` so that later ones overtake it.

Between a ground station and the autopilot's ``udpin`` link it plays a lossy
radio: ``rule`` picks datagrams to drop, to park (held back until
:meth:`ImpairedLink.release_parked`), or to hold until a later one has
overtaken them, so a test can make one retransmission arrive late, or one
heartbeat arrive after the frame sent after it, on purpose.
"""

from __future__ import annotations

import heapq
import random
import select
import socket
import threading
import time
from dataclasses import dataclass, field


@dataclass
class ImpairCounts:
    passed: int = 0
    dropped: int = 0
    duplicated: int = 0
    delayed: int = 0

    def as_dict(self) -> dict:
        return dict(vars(self))


@dataclass
class Impairment:
    loss: float = 0.0  # probability a datagram is dropped (each direction)
    duplicate: float = 0.0  # probability a passed datagram is sent twice
    reorder: float = 0.0  # probability a passed datagram is held back by delay_s
    delay_s: float = 0.003
    seed: int = 0
    counts: ImpairCounts = field(default_factory=ImpairCounts)


DROP, PARK, HOLD, OVERTAKE = "drop", "park", "hold", "overtake"


class ImpairedLink:
    """Forwards between one client (the latest that sent) and ``target``, impairing both directions.

    ``rule(data, toward_target)`` (optional) sees each datagram first: DROP loses it, PARK holds it
    until :meth:`release_parked`, HOLD holds it until a datagram with OVERTAKE is sent (which then goes
    first, and every one held right after it, in the order held), anything else leaves it to the random
    impairment."""

    def __init__(self, target_port: int, impairment: Impairment, target_host: str = "127.0.0.1", rule=None):
        self.target = (target_host, target_port)
        self.imp = impairment
        self.rule = rule
        self.parked: list[tuple[bytes, socket.socket, tuple]] = []
        self.held_back: list[tuple[bytes, socket.socket, tuple]] = []  # HOLD, until an OVERTAKE
        self._lock = threading.Lock()
        self.rng = random.Random(impairment.seed)
        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.front.bind(("127.0.0.1", 0))
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.back.bind(("127.0.0.1", 0))
        self.client = None
        self._held: list[tuple[float, int, bytes, socket.socket, tuple]] = []
        self._n = 0
        self._stop = False
        self.thread = threading.Thread(target=self._run, name="impaired-link", daemon=True)
        self.thread.start()

    @property
    def port(self) -> int:
        return self.front.getsockname()[1]

    @property
    def counts(self) -> ImpairCounts:
        return self.imp.counts

    def _forward(self, data: bytes, out: socket.socket, dest, now: float) -> None:
        c, r = self.imp.counts, self.rng
        verdict = self.rule(data, out is self.back) if self.rule is not None else None
        if verdict == DROP:
            c.dropped += 1
            return
        if verdict == PARK:
            with self._lock:
                self.parked.append((data, out, dest))
            return
        if verdict == HOLD:
            self.held_back.append((data, out, dest))
            return
        if verdict == OVERTAKE:
            c.passed += 1
            self._send(out, data, dest)
            held, self.held_back = self.held_back, []
            c.passed += len(held)
            c.delayed += len(held)
            for late, late_out, late_dest in held:
                self._send(late_out, late, late_dest)
            return
        if r.random() < self.imp.loss:
            c.dropped += 1
            return
        copies = 2 if r.random() < self.imp.duplicate else 1
        c.duplicated += copies - 1
        c.passed += 1
        if r.random() < self.imp.reorder:
            c.delayed += 1
            for _ in range(copies):
                self._n += 1
                heapq.heappush(self._held, (now + self.imp.delay_s, self._n, data, out, dest))
            return
        for _ in range(copies):
            self._send(out, data, dest)

    @staticmethod
    def _send(out, data, dest) -> None:
        try:
            out.sendto(data, dest)
        except OSError:
            pass

    def _run(self) -> None:
        while not self._stop:
            now = time.monotonic()
            while self._held and self._held[0][0] <= now:
                _, _, data, out, dest = heapq.heappop(self._held)
                self._send(out, data, dest)
            timeout = 0.05 if not self._held else max(0.0, self._held[0][0] - now)
            readable, _, _ = select.select([self.front, self.back], [], [], timeout)
            now = time.monotonic()
            for sock in readable:
                try:
                    data, addr = sock.recvfrom(65535)
                except OSError:
                    continue
                if sock is self.front:
                    self.client = addr
                    self._forward(data, self.back, self.target, now)
                elif self.client is not None:
                    self._forward(data, self.front, self.client, now)

    def release_parked(self) -> int:
        """Send every parked datagram now (late); returns how many."""
        with self._lock:
            parked, self.parked = self.parked, []
        self.imp.counts.passed += len(parked)
        self.imp.counts.delayed += len(parked)
        for data, out, dest in parked:
            self._send(out, data, dest)
        return len(parked)

    def close(self) -> None:
        self._stop = True
        self.thread.join(2.0)
        self.front.close()
        self.back.close()

    def __enter__(self) -> ImpairedLink:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
