"""Start SITL processes as children on free loopback ports, and always stop them."""
from __future__ import annotations

import re
import subprocess
import sys

from morph_core.errors import MorphError

_LISTENING = re.compile(r"listening on (udpin:\S+)")


class ChildError(MorphError):
    """A SITL child process failed to start."""


class PlantProcess:
    """A ``sitl-plant run`` child listening on a free port (``--sim udpin:127.0.0.1:0``)."""

    def __init__(self, *args: str, stderr=subprocess.PIPE):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "sitl_plant.cli", "run", "--sim", "udpin:127.0.0.1:0", *args],
            stdout=subprocess.PIPE, stderr=stderr, text=True)
        line = self.proc.stdout.readline()
        match = _LISTENING.search(line)
        if not match:
            _, err = self.stop()
            raise ChildError(f"sitl-plant did not start: {line.strip() or err.strip()}")
        self._result: tuple[int, str] | None = None
        self.endpoint = match.group(1)
        self.port = int(self.endpoint.rsplit(":", 1)[1])

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout_s: float = 5.0) -> tuple[int, str]:
        """SIGTERM (then SIGKILL after ``timeout_s``); return (exit code, stderr text).

        Safe to call again: later calls return the first result.
        """
        if getattr(self, "_result", None) is not None:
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

    def __enter__(self) -> "PlantProcess":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
