"""Where the jobs of a campaign run: in this process, a pool of warm worker processes, or Ray.

A job is a module-level function and its argument, ``fn(arg)``. Every engine runs it through
:func:`execute`, which limits the process to one BLAS/OpenMP thread (and one torch thread) once, times
the call and turns an exception into an error result, so a flight that raises is reported, never a
traceback. Workers stay alive between jobs: what a flight loads once (models, trims, compiled code)
stays loaded for the next.

The pool is ours rather than ``concurrent.futures``: each worker has its own pipe, so when one dies
(killed, out of memory) the parent knows which job it was running, reports it and starts another
worker, and on Ctrl-C or SIGTERM it ends exactly the processes it started.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import wait
from typing import Any

from morph_core.environment import environment
from morph_core.errors import MorphError
from morph_core.threads import ONE_THREAD_ENV

_THREADS_LIMITED = False


class PoolError(MorphError):
    """The worker processes cannot run jobs."""


def limit_threads() -> None:
    """One BLAS/OpenMP thread and one torch thread in this process (a worker): with several per
    process on a shared core, the control step's p99 grows tenfold, and BLAS results could differ
    with the thread count."""
    global _THREADS_LIMITED
    if _THREADS_LIMITED:
        return
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)
    import sys

    if "torch" in sys.modules:  # learning jobs set it themselves (DaimlConfig.threads)
        sys.modules["torch"].set_num_threads(1)
    _THREADS_LIMITED = True


@dataclass(frozen=True)
class Outcome:
    """A finished job: ``value`` (ok) or ``error`` (one line), its wall and CPU time (the CPU time does not
    grow when other processes share the cores) and the worker's pid."""

    index: int
    value: Any = None
    error: str | None = None
    wall_s: float = 0.0
    worker: int = 0
    cpu_s: float = 0.0


def execute(index: int, fn: Callable, arg) -> Outcome:
    limit_threads()
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        value = fn(arg)
    except Exception as exc:  # reported with the job, and the worker goes on with the next one
        last = traceback.extract_tb(exc.__traceback__)[-1:]
        where = f" at {last[0].filename.rsplit('/', 1)[-1]}:{last[0].lineno}" if last else ""
        return Outcome(
            index,
            error=f"{type(exc).__name__}: {exc}{where}",
            wall_s=time.perf_counter() - t0,
            worker=os.getpid(),
            cpu_s=time.process_time() - c0,
        )
    return Outcome(
        index, value=value, wall_s=time.perf_counter() - t0, worker=os.getpid(), cpu_s=time.process_time() - c0
    )


class InProcess:
    """Jobs one after another in this process (``--workers 0``): for debugging and small runs."""

    name = "in-process"

    def __init__(self) -> None:
        self._done: list[Outcome] = []
        self.slots = 1

    def submit(self, index: int, fn: Callable, arg) -> None:
        self._done.append(execute(index, fn, arg))

    def collect(self, timeout_s: float | None = None) -> list[Outcome]:
        done, self._done = self._done, []
        return done

    def close(self) -> None:
        pass


def _stop(*_):
    raise SystemExit(143)  # unwind, so a SITL stack the job started is stopped on the way out


def _worker_main(conn) -> None:
    """A pool worker: jobs in, outcomes out, until the parent closes the pipe.

    Ctrl-C reaches the whole process group: the parent alone handles it (and ends the workers by
    SIGTERM, which unwinds the job), so a worker prints no traceback of its own."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _stop)
    limit_threads()
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        index, fn, arg = msg
        conn.send(execute(index, fn, arg))


class _Worker:
    def __init__(self, ctx) -> None:
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child,), daemon=True, name="campaign-worker")
        # a spawned process starts with this process's environment; a worker with OpenBLAS's threads had them
        # spin beside its flights (morph_core.threads), whatever limit_threads says later
        with environment(ONE_THREAD_ENV):
            self.proc.start()
        child.close()
        self.job: int | None = None


class ProcessPool:
    """``workers`` warm processes (spawned: no inherited sockets, threads or zenoh sessions), one job each
    at a time. A worker that dies takes its job with it: the job's outcome is an error and a new worker
    takes its place."""

    name = "process pool"

    def __init__(self, workers: int):
        if workers < 1:
            raise ValueError("a pool needs at least one worker")
        self._ctx = mp.get_context("spawn")
        self.slots = workers
        self._workers = [_Worker(self._ctx) for _ in range(workers)]
        self._pending: list[tuple[int, Callable, Any]] = []
        self._lost: list[Outcome] = []
        self._deaths_in_a_row = 0

    def submit(self, index: int, fn: Callable, arg) -> None:
        self._pending.append((index, fn, arg))
        self._dispatch()

    def _dispatch(self) -> None:
        for w in self._workers:
            if not self._pending:
                return
            if w.job is None:
                job = self._pending.pop(0)
                try:
                    w.conn.send(job)
                except (BrokenPipeError, OSError):
                    self._pending.insert(0, job)
                    self._replace(w, None)
                    continue
                w.job = job[0]

    def _replace(self, w: _Worker, why: str | None) -> None:
        self._deaths_in_a_row += 1
        if self._deaths_in_a_row > 2 * self.slots + 2:
            # workers that die at start (a script without an ``if __name__ == "__main__":`` guard, a broken
            # install) would be replaced for ever
            raise PoolError(
                f"{self._deaths_in_a_row} worker processes died in a row, the last with exit code "
                f"{w.proc.exitcode}: the workers cannot run (if this is a script, guard its code "
                "with if __name__ == '__main__':)"
            )
        if w.job is not None and why is not None:
            self._lost.append(Outcome(w.job, error=why, worker=w.proc.pid or 0))
        w.conn.close()
        w.proc.join(timeout=1.0)
        self._workers[self._workers.index(w)] = _Worker(self._ctx)
        self._dispatch()

    def collect(self, timeout_s: float | None = None) -> list[Outcome]:
        """Outcomes finished by now (waiting up to ``timeout_s`` for the first)."""
        done, self._lost = self._lost, []
        busy = [w for w in self._workers if w.job is not None]
        if not busy:
            return done
        ready = wait([w.conn for w in busy] + [w.proc.sentinel for w in busy], timeout_s)
        for w in busy:
            if w.conn in ready:
                try:
                    out = w.conn.recv()
                except (EOFError, OSError):
                    out = None
                if out is not None:
                    w.job = None
                    self._deaths_in_a_row = 0
                    done.append(out)
                    continue
            if w.proc.sentinel in ready or not w.proc.is_alive():
                w.proc.join(timeout=1.0)
                self._replace(w, f"the worker process died (exit code {w.proc.exitcode}) while flying it")
        done += self._lost
        self._lost = []
        self._dispatch()
        return done

    def close(self) -> None:
        """End every worker this pool started: ask, then terminate, then kill."""
        for w in self._workers:
            try:
                w.conn.send(None)
            except (BrokenPipeError, OSError):
                pass
        deadline = time.monotonic() + 2.0
        for w in self._workers:
            w.proc.join(timeout=max(0.0, deadline - time.monotonic()))
            if w.proc.is_alive():
                w.proc.terminate()
                w.proc.join(timeout=2.0)
            if w.proc.is_alive():
                w.proc.kill()
                w.proc.join()
            w.conn.close()
        self._workers = []
