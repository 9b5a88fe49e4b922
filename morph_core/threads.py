"""One BLAS/OpenMP thread for the processes that fly: the environment they start with.

numpy and scipy each bring an OpenBLAS that starts a thread per core when it is imported. A control
loop's matrices are small, so the extra threads do almost no work, but after each call they do take part
in they spin for a while on another core: beside a lockstep peer or a second campaign worker, that core
is taken from a process that needs it. ``threadpoolctl`` can stop them from working once the process
runs, not from existing; the environment at the start can. A process started with these values has
no such threads.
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
