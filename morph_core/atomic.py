"""Atomic file replacement: a reader (or a crash) sees the old file or the new one, never half."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path


def write_atomic(path: str | Path, data: bytes, mode: int | None = None) -> None:
    """Write ``data`` to a temp file beside ``path``, fsync it, rename over ``path``, fsync the dir.

    A kill -9 at any point leaves either the previous content or the new one.
    ``mode`` sets the permissions (0o600 for a secret); by default an existing
    file keeps its own, a new one gets what open() would give it.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if mode is None:
        try:
            mode = path.stat().st_mode & 0o7777  # keep an existing file's permissions
        except FileNotFoundError:
            umask = os.umask(0)
            os.umask(umask)
            mode = 0o666 & ~umask  # as open() would create it (mkstemp uses 0600)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, mode)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def remove_stale_temps(path: str | Path) -> int:
    """Delete temp files a killed writer left beside ``path``; returns how many."""
    path = Path(path)
    n = 0
    for stale in path.parent.glob(f".{path.name}.*.tmp"):
        try:
            stale.unlink()
            n += 1
        except OSError:
            pass
    return n


class BackgroundWriter:
    """Atomic writes on a thread of their own, so a fsync never delays the caller's loop.

    ``submit(path, data)`` keeps only the newest content per path (a burst of
    changes costs one write); every write is :func:`write_atomic`, so a crash
    leaves the previous or the new file whole. ``flush()`` waits until all
    submitted content is on disk; ``close()`` flushes and stops the thread.
    Write errors are kept in ``errors`` (newest last) and passed to ``on_error``.

    Acknowledged means durable: ``when_written(path, callback)`` calls back once
    everything submitted for ``path`` so far is on disk (``callback(None)``) or
    its write failed (``callback("reason")``). Callbacks never run on the writer's
    thread: they wait until the owner of their state (the control loop) calls
    :meth:`deliver`, in the order they became due, so a ground station's answer
    goes out from the thread that owns the links and never before the fsync.
    """

    def __init__(self, on_error=None):
        import threading

        self._pending: dict[Path, tuple[bytes, int | None, int]] = {}  # path -> (data, mode, serial)
        self._cond = threading.Condition()
        self._busy = False
        self._closed = False
        self._serial = 0  # one number per submit, increasing
        self._latest: dict[Path, int] = {}  # path -> serial of its newest submit
        self._finished: dict[Path, tuple[int, str | None]] = {}  # path -> (serial, error) of its last write
        # (path, serial, callback), oldest first
        self._waiting: list[tuple[Path, int, Callable[[str | None], object]]] = []
        self._due: list[tuple[Callable[[str | None], object], str | None]] = []  # callbacks ready for deliver()
        self.on_error = on_error
        self.errors: list[str] = []
        self.writes = 0
        self._thread = threading.Thread(target=self._run, name="background-writer", daemon=True)
        self._thread.start()

    def submit(self, path: str | Path, data: bytes, mode: int | None = None) -> None:
        path = Path(path)
        with self._cond:
            if self._closed:
                raise RuntimeError("BackgroundWriter is closed")
            self._serial += 1
            self._pending[path] = (bytes(data), mode, self._serial)
            self._latest[path] = self._serial
            self._cond.notify_all()

    def when_written(self, path: str | Path, callback: Callable[[str | None], object]) -> None:
        """``callback(error)`` at the next :meth:`deliver` once what was submitted for ``path`` so far is
        written (``error`` None) or failed (``error`` the reason); at once due if nothing is pending."""
        path = Path(path)
        with self._cond:
            self._waiting.append((path, self._latest.get(path, 0), callback))
            self._settle()

    def _settle(self) -> None:
        """Move every callback whose write has finished to the due list (with ``_cond`` held)."""
        still = []
        for path, serial, callback in self._waiting:
            done_serial, error = self._finished.get(path, (0, None))
            if serial <= done_serial:
                self._due.append((callback, error if serial > 0 else None))
            else:
                still.append((path, serial, callback))
        self._waiting = still

    def deliver(self) -> int:
        """Run the callbacks that are due, on the calling thread; returns how many ran."""
        with self._cond:
            due, self._due = self._due, []
        for callback, error in due:
            callback(error)
        return len(due)

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._pending and not self._closed:
                    self._cond.wait()
                if not self._pending and self._closed:
                    return
                path, (data, mode, serial) = next(iter(self._pending.items()))
                del self._pending[path]
                self._busy = True
            error = None
            try:
                write_atomic(path, data, mode)
                self.writes += 1
            except OSError as exc:
                error = f"{path}: {exc.strerror or exc}"
                self.errors = (self.errors + [error])[-10:]
                if self.on_error is not None:
                    try:
                        self.on_error(path, exc)
                    except Exception:
                        pass
            finally:
                with self._cond:
                    self._busy = False
                    self._finished[path] = (serial, error)
                    self._settle()
                    self._cond.notify_all()

    def flush(self, timeout_s: float | None = None) -> bool:
        """Wait until everything submitted is written; False on timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: not self._pending and not self._busy, timeout_s)

    def close(self, timeout_s: float | None = 10.0) -> None:
        self.flush(timeout_s)
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._thread.join(timeout_s)


def after_saved(store, callback) -> None:
    """``callback(error)`` once what ``store`` (anything with ``path`` and ``writer``) persisted so far is
    on disk: through its writer's :meth:`BackgroundWriter.when_written`, or at once when it writes in
    place (already done) or keeps nothing on disk."""
    writer, path = getattr(store, "writer", None), getattr(store, "path", None)
    if writer is None or path is None:
        callback(None)
    else:
        writer.when_written(path, callback)
