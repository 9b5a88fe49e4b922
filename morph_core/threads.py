"""One BLAS/OpenMP thread for the processes that fly: the environment they start with.

numpy and scipy each bring an OpenBLAS that starts a thread per core when it is imported. A control
loop's matrices are small, yet one of those threads used about 0.1 s of CPU per 60 s flight, on another
core, even under ``threadpoolctl``'s limit of one thread (docs/performance.md): beside a lockstep peer
or a second campaign worker, that core is taken from a process that needs it. The limit at run time
keeps the threads from working, not from existing; the environment at the start does. A process
started with these values has no such threads.
"""

from __future__ import annotations

import os
from collections.abc import Mapping

ONE_THREAD_ENV: Mapping[str, str] = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def one_thread_env(base: Mapping[str, str] | None = None) -> dict[str, str]:
    """``base`` (default: this process's environment) with one BLAS/OpenMP thread where it names none."""
    env = dict(os.environ if base is None else base)
    for name, value in ONE_THREAD_ENV.items():
        env.setdefault(name, value)
    return env
