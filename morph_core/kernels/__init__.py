"""Compiled kernels of the hot path (numba), and the one switch between them and numpy.

What is compiled (each module says why it is written the way it is):

- :mod:`.physics`: the plant's physics step (actuators, RK4 of the paper's eq. (1));
- :mod:`.sdc`: the learned model's SDC factorization A(x), B_u, B_a, F at one state;
- :mod:`.nash`: the Lyapunov / Newton iterations of the coupled Riccati equations;
- :mod:`.command`: the LQR and ADP command evaluation.
- :mod:`.adp`: the ADP learner's Bellman errors and update laws, and its model's airframe parts on a batch;
- :mod:`.state_frames`: the sim link's state frames of a plant step, packed (the plant) and decoded (the
  autopilot), byte for byte the codec's.

The switch: the environment variable ``MORPH_COMPILED`` (``1``, the default, or ``0`` for the
numpy path). It is read when an object that can use a kernel is built (a plant, an SDC
model, a controller), not at import, so a process can hold both kinds at once (the
benchmarks do, to measure one against the other in one run) with :func:`forced`. Without
numba installed, or with ``MORPH_COMPILED=0``, everything runs on numpy as before.

The cache: every kernel is compiled with ``cache=True``, so numba stores the machine code
beside the source (``__pycache__``) and later processes load it instead of compiling.
``make venv`` fills the cache once after installing (``python -m gcs_tools.warm``).
"""

from __future__ import annotations

import logging
import os
from contextlib import contextmanager

ENV_VAR = "MORPH_COMPILED"
log = logging.getLogger("morph_core.kernels")

_forced: list[bool] = []
_numba_ok: bool | None = None


def numba_available() -> bool:
    """numba imports (checked once; a failure is logged once and the numpy path is used)."""
    global _numba_ok
    if _numba_ok is None:
        try:
            import numba  # noqa: F401

            _numba_ok = True
        except Exception as exc:  # not installed, or a broken llvmlite: numpy does the work
            log.warning("numba unavailable (%s): the numpy path is used", exc)
            _numba_ok = False
    return _numba_ok


def requested() -> bool:
    """What the switch asks for (:func:`forced`, else ``MORPH_COMPILED``; unset means on)."""
    if _forced:
        return _forced[-1]
    return os.environ.get(ENV_VAR, "1").strip().lower() not in ("0", "false", "no", "off")


def enabled() -> bool:
    """Use the compiled kernels: requested and numba available."""
    return requested() and numba_available()


@contextmanager
def forced(on: bool):
    """Objects built inside this block take the compiled (True) or numpy (False) path,
    whatever the environment says (for benchmarks and tests that compare the two)."""
    _forced.append(bool(on))
    try:
        yield
    finally:
        _forced.pop()


class Preload:
    """Kernels loaded from the cache (or compiled) on a background thread, started where their
    owner is built; :meth:`wait` before the first real call. Numba's first call in a process sets
    up LLVM and loads the code: seconds on a busy machine, which would otherwise hold up the
    start of a plant or an autopilot. ``calls``: (kernel, args) pairs, args copied here (arrays)
    so the owner's buffers are never touched by the thread. A failure there is kept quiet: the
    first real call then loads (or compiles, and raises) by itself."""

    def __init__(self, *calls):
        import threading

        import numpy as np

        self._calls = [(k, tuple(a.copy() if isinstance(a, np.ndarray) else a for a in args)) for k, args in calls]
        self._thread: threading.Thread | None = threading.Thread(target=self._run, name="kernel-load", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        for kernel, args in self._calls:
            try:
                kernel(*args)
            except Exception:
                pass

    def wait(self) -> None:
        if self._thread is not None:
            self._thread.join()
            self._thread = None


def preload(kernel, *args) -> None:
    """Call ``kernel`` once on copies of ``args`` (arrays copied, scalars as they are), so numba loads
    its machine code from the cache (or compiles it) now, where its owner is built, instead of in
    the first physics or control step: in real time that first step would otherwise stall for
    ~0.1-0.3 s (the plant then races to catch up) and a wall-clock budget would run out."""
    import numpy as np

    kernel(*(a.copy() if isinstance(a, np.ndarray) else a for a in args))
