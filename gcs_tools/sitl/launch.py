"""Start SITL processes as children on free loopback ports, and always stop them."""

from __future__ import annotations

import collections
import ctypes
import re
import signal
import subprocess
import sys
import threading
from pathlib import Path
from typing import IO, NoReturn

from morph_core.errors import MorphError
from morph_core.threads import one_thread_env

_LISTENING = re.compile(r"listening on (udpin:\S+)")
_GCS_LINE = re.compile(r"GCS link (\S+)(?: \(listening on (\S+)\))?")
_ZENOH_LINE = re.compile(r"zenoh listening on (.*?)(?:,|$)")
_INFO_LINE = re.compile(r"^morph-autopilot: (model |MAVLink signing )")
_ROUTER_LINE = re.compile(r"router: listening on ([^\s;]+)")
# stderr mode: hold the child's stderr while it starts (a failure is reported in one line that quotes
# it), then pass it through to ours. With subprocess.PIPE it is only kept, for stop() to return.
RELAY = "relay"
_KEPT_LINES = 1000


def _die_with_parent() -> None:
    """In the child: get SIGTERM when the parent dies, so no SITL process outlives its launcher."""
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass  # not Linux: the parent's own cleanup has to do


class ChildError(MorphError):
    """A SITL child process failed to start."""


class Child:
    """A child process whose stdout announces its endpoints; stopped on exit, always."""

    name = "child"

    def _start(self, argv: list[str], stderr, env: dict[str, str] | None = None) -> None:
        """Start the child (``env``: its environment, default this process's)."""
        self._result: tuple[int, str] | None = None
        self._relay, self._echo = stderr == RELAY, False
        self._kept: collections.deque = collections.deque(maxlen=_KEPT_LINES)
        self._lock = threading.Lock()
        piped = stderr in (RELAY, subprocess.PIPE)
        self.proc = subprocess.Popen(
            argv,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE if piped else stderr,
            text=True,
            preexec_fn=_die_with_parent,
            env=env,
        )
        assert self.proc.stdout is not None  # stdout=PIPE above
        self._stdout: IO[str] = self.proc.stdout
        self._reader = None
        if piped:  # always drained: a child never blocks on a full stderr pipe
            self._reader = threading.Thread(target=self._read_stderr, name=f"{self.name} stderr", daemon=True)
            self._reader.start()

    def _read_stderr(self) -> None:
        assert self.proc.stderr is not None  # this thread runs only when stderr is piped
        for line in self.proc.stderr:
            with self._lock:
                self._kept.append(line)
                if self._echo:
                    sys.stderr.write(line)
                    sys.stderr.flush()

    def _started(self) -> None:
        """The child announced itself: from now on (RELAY) its stderr is ours too, held lines first."""
        if self._relay:
            with self._lock:
                sys.stderr.write("".join(self._kept))
                sys.stderr.flush()
                self._echo = True

    def _fail(self, line: str) -> NoReturn:
        code, err = self.stop()
        lines = [ln.strip() for ln in (err or "").splitlines() if ln.strip()]
        errors = [ln for ln in lines if "error" in ln.lower()]
        why = line.strip() or (errors or lines or [""])[-1]
        raise ChildError(f"{self.name} did not start: " + (why or f"exit code {code}"))

    def alive(self) -> bool:
        return self.proc.poll() is None

    def terminate(self) -> None:
        """Ask the child to stop (SIGTERM) without waiting: :func:`stop_all` stops many at once."""
        if self._result is None and self.proc.poll() is None:
            self.proc.terminate()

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
        if self._reader is not None:
            self._reader.join(2.0)
        with self._lock:
            err = "".join(self._kept)
        for stream in (self.proc.stdout, self.proc.stderr):
            if stream:
                try:
                    stream.close()
                except OSError:
                    pass
        self._result = (self.proc.returncode, err)
        return self._result

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def stop_all(children, timeout_s: float = 5.0) -> None:
    """SIGTERM to every child first, then wait for each: N children stop in the time of one."""
    children = [c for c in children if c is not None]
    for child in children:
        child.terminate()
    for child in children:
        child.stop(timeout_s)


class PlantProcess(Child):
    """A ``sitl-plant run`` child listening on a free port (``--sim udpin:127.0.0.1:0``)."""

    name = "sitl-plant"

    def __init__(self, *args: str, sim: str = "udpin:127.0.0.1:0", stderr=subprocess.PIPE):
        # one BLAS thread unless the caller's environment names a count: idle OpenBLAS threads spin on the
        # core the lockstep peer polls on (morph_core.threads)
        self._start([sys.executable, "-m", "sitl_plant.cli", "run", "--sim", sim, *args], stderr, one_thread_env())
        line = self._stdout.readline()
        match = _LISTENING.search(line)
        if not match:
            self._fail(line)
        self.endpoint = match.group(1)
        self.port = int(self.endpoint.rsplit(":", 1)[1])
        self._started()


class AutopilotProcess(Child):
    """A ``morph-autopilot`` child; ``gcs_links`` lists (url, listening endpoint or None)."""

    name = "morph-autopilot"

    def __init__(self, plant_port: int, state_dir, *args: str, stderr=subprocess.PIPE):
        own = ("--no-zenoh", "--zenoh-listen", "--zenoh-config")
        zenoh = [] if any(flag in args for flag in own) else ["--zenoh-listen", "tcp/127.0.0.1:0"]
        self._start(
            [
                sys.executable,
                "-m",
                "autopilot.cli",
                "--sim",
                f"udpout:127.0.0.1:{plant_port}",
                "--state-dir",
                str(state_dir),
                *zenoh,
                *args,
            ],
            stderr,
            one_thread_env(),  # as the plant's
        )
        self.gcs_links: list[tuple[str, str | None]] = []
        self.zenoh_locators: list[str] = []
        while True:
            line = self._stdout.readline()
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
        self._started()

    def listening_port(self, index: int = 0) -> int:
        """Port of the index-th listening (udpin/tcpin) GCS link."""
        listening = [ep for _, ep in self.gcs_links if ep]
        return int(listening[index].rsplit(":", 1)[1])


class LearnerProcess(Child):
    """A ``morph-learner`` child joined to the autopilot's zenoh endpoints (or a router)."""

    name = "morph-learner"

    def __init__(self, connect: list[str] | None, *args: str, stderr=subprocess.PIPE):
        """``connect`` None: the learner finds the endpoint itself (a run file, else its default, or what
        ``--zenoh-config`` in ``args`` says)."""
        if connect is not None and not connect and "--zenoh-config" not in args:
            raise ChildError("the learner needs the autopilot's zenoh endpoint (is zenoh off there?)")
        argv = [sys.executable, "-m", "autopilot.learning.learner_node"]
        for endpoint in connect or ():
            argv += ["--zenoh-connect", endpoint]
        self._start([*argv, *args], stderr)
        line = self._stdout.readline()
        if "ready" not in line:
            self._fail(line)
        self.banner = line.strip()
        self._started()


class RouterProcess(Child):
    """A zenoh router (``morph-gcs router``) as a child; ``endpoint`` is where it listens. ``config``: a
    router config file (``morph-gcs router --config``, e.g. the secured router's) instead of ``listen``."""

    name = "zenoh router"

    def __init__(self, listen: str = "tcp/127.0.0.1:0", stderr=subprocess.PIPE, *, config: Path | None = None):
        where = ["--config", str(config)] if config is not None else ["--listen", listen]
        self._start([sys.executable, "-m", "gcs_tools.cli", "router", *where], stderr)
        line = self._stdout.readline()
        match = _ROUTER_LINE.search(line)
        if not match:
            self._fail(line)
        self.endpoint = match.group(1)
        self._started()
