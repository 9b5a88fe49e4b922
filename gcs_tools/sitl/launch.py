"""Start SITL processes as children on free loopback ports, and always stop them."""
from __future__ import annotations

import ctypes
import re
import signal
import subprocess
import sys

from morph_core.errors import MorphError

_LISTENING = re.compile(r"listening on (udpin:\S+)")
_GCS_LINE = re.compile(r"GCS link (\S+)(?: \(listening on (\S+)\))?")
_ZENOH_LINE = re.compile(r"zenoh listening on (.*?)(?:,|$)")
_INFO_LINE = re.compile(r"^morph-autopilot: (model |MAVLink signing )")


def _die_with_parent() -> None:
    """In the child: get SIGTERM when the parent dies, so no SITL process outlives its launcher."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)   # PR_SET_PDEATHSIG
    except OSError:
        pass   # not Linux: the parent's own cleanup has to do


class ChildError(MorphError):
    """A SITL child process failed to start."""


class Child:
    """A child process whose stdout announces its endpoints; stopped on exit, always."""

    name = "child"

    def _start(self, argv: list[str], stderr) -> None:
        self._result: tuple[int, str] | None = None
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=stderr, text=True,
                                     preexec_fn=_die_with_parent)

    def _fail(self, line: str) -> None:
        _, err = self.stop()
        raise ChildError(f"{self.name} did not start: {line.strip() or (err or '').strip()}")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout_s: float = 5.0) -> tuple[int, str]:
        """SIGTERM (then SIGKILL after ``timeout_s``); return (exit code, stderr text).

        Safe to call again: later calls return the first result.
        """
        if self._result is not None:
            return self._result
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        err = self.proc.stderr.read() if self.proc.stderr else ""
        for stream in (self.proc.stdout, self.proc.stderr):
            if stream:
                stream.close()
        self._result = (self.proc.returncode, err)
        return self._result

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


class PlantProcess(Child):
    """A ``sitl-plant run`` child listening on a free port (``--sim udpin:127.0.0.1:0``)."""

    name = "sitl-plant"

    def __init__(self, *args: str, sim: str = "udpin:127.0.0.1:0", stderr=subprocess.PIPE):
        self._start([sys.executable, "-m", "sitl_plant.cli", "run", "--sim", sim, *args], stderr)
        line = self.proc.stdout.readline()
        match = _LISTENING.search(line)
        if not match:
            self._fail(line)
        self.endpoint = match.group(1)
        self.port = int(self.endpoint.rsplit(":", 1)[1])


class AutopilotProcess(Child):
    """A ``morph-autopilot`` child; ``gcs_links`` lists (url, listening endpoint or None)."""

    name = "morph-autopilot"

    def __init__(self, plant_port: int, state_dir, *args: str, stderr=subprocess.PIPE):
        own = ("--no-zenoh", "--zenoh-listen", "--zenoh-config")
        zenoh = [] if any(flag in args for flag in own) else ["--zenoh-listen", "tcp/127.0.0.1:0"]
        self._start([sys.executable, "-m", "autopilot.cli", "--sim", f"udpout:127.0.0.1:{plant_port}",
                     "--state-dir", str(state_dir), *zenoh, *args], stderr)
        self.gcs_links: list[tuple[str, str | None]] = []
        self.zenoh_locators: list[str] = []
        while True:
            line = self.proc.stdout.readline()
            match = _GCS_LINE.search(line)
            zmatch = _ZENOH_LINE.search(line)
            if match:
                self.gcs_links.append((match.group(1), match.group(2)))
            elif zmatch:
                self.zenoh_locators = [ep for ep in zmatch.group(1).split() if ep != "nothing"]
            elif _INFO_LINE.search(line):
                continue
            elif "ready" in line:
                break
            else:
                self._fail(line)

    def listening_port(self, index: int = 0) -> int:
        """Port of the index-th listening (udpin/tcpin) GCS link."""
        listening = [ep for _, ep in self.gcs_links if ep]
        return int(listening[index].rsplit(":", 1)[1])


class LearnerProcess(Child):
    """A ``morph-learner`` child joined to the autopilot's zenoh endpoints."""

    name = "morph-learner"

    def __init__(self, connect: list[str], *args: str, stderr=subprocess.PIPE):
        if not connect and "--zenoh-config" not in args:
            raise ChildError("the learner needs the autopilot's zenoh endpoint (is zenoh off there?)")
        argv = [sys.executable, "-m", "autopilot.learning.learner_node"]
        for endpoint in connect:
            argv += ["--zenoh-connect", endpoint]
        self._start([*argv, *args], stderr)
        line = self.proc.stdout.readline()
        if "ready" not in line:
            self._fail(line)
        self.banner = line.strip()
