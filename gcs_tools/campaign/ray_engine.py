"""The campaign's jobs as Ray tasks: ``--ray local`` (a Ray instance on this machine) or ``--ray ADDRESS``
(a running cluster: ``ray start --head`` on one node, ``ray start --address HEAD:6379`` on the others).

Each job is one task of one CPU running the same :func:`.engines.execute` as the process pool, with one
BLAS/OpenMP thread, so a cell gives the same numbers bit for bit on either engine. Ray keeps its worker
processes between tasks, so what a flight loads once stays loaded. A learned model travels once per run
through Ray's object store (``ray.put``), not with every task: the worker writes it to a local file
named by its digest, so nodes without a shared file system fly it too. Ray is an optional extra:
``pip install 'morph-sitl[cluster]'``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import os
import tempfile
from pathlib import Path

from morph_core.threads import ONE_THREAD_ENV

from .cells import CampaignError
from .engines import Outcome, execute
from .runner import FlyJob


def _local_model(data: bytes) -> Path:
    """The model's bytes as a file on this node (once per digest; atomic, so concurrent tasks agree)."""
    digest = hashlib.sha256(data).hexdigest()
    folder = Path(tempfile.gettempdir()) / "morph-campaign-models"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{digest}.morph"
    if not path.exists():
        tmp = folder / f".{digest}.{os.getpid()}.tmp"
        tmp.write_bytes(data)
        os.replace(tmp, path)
    return path


def _run(index: int, fn, arg, model: bytes | None) -> Outcome:
    if model is not None:
        arg = FlyJob(arg.fly, dataclasses.replace(arg.task, model=_local_model(model)))
    return execute(index, fn, arg)


class RayEngine:
    name = "ray"

    def __init__(self, address: str, cpus: int | None = None):
        try:
            import ray
        except ImportError:
            raise CampaignError("--ray needs Ray: pip install 'morph-sitl[cluster]'") from None
        self._ray = ray
        env = {"env_vars": dict(ONE_THREAD_ENV)}
        try:
            if address == "local":
                ray.init(
                    num_cpus=cpus,
                    include_dashboard=False,
                    runtime_env=env,
                    logging_level=logging.ERROR,
                    _node_ip_address="127.0.0.1",
                    log_to_driver=False,
                )
            else:
                ray.init(address=address, runtime_env=env, logging_level=logging.ERROR, log_to_driver=False)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise CampaignError(f"--ray {address}: cannot start or join Ray: {exc}") from None
        self.slots = max(1, int(ray.cluster_resources().get("CPU", 1)))
        self._task = ray.remote(num_cpus=1, max_retries=0)(_run)
        self._running: dict = {}
        self._models: dict[Path, object] = {}

    def _model_ref(self, path: Path):
        if path not in self._models:
            self._models[path] = self._ray.put(Path(path).read_bytes())
        return self._models[path]

    def submit(self, index: int, fn, arg) -> None:
        model = None
        if isinstance(arg, FlyJob) and arg.task.model is not None:
            model = self._model_ref(arg.task.model)
            arg = FlyJob(arg.fly, dataclasses.replace(arg.task, model=None))
        self._running[self._task.remote(index, fn, arg, model)] = index

    def collect(self, timeout_s: float | None = None) -> list[Outcome]:
        if not self._running:
            return []
        ready, _ = self._ray.wait(list(self._running), num_returns=1, timeout=timeout_s)
        if ready:
            ready, _ = self._ray.wait(list(self._running), num_returns=len(self._running), timeout=0)
        out = []
        for ref in ready:
            index = self._running.pop(ref)
            try:
                out.append(self._ray.get(ref))
            except self._ray.exceptions.RayError as exc:  # the worker died, or the task could not run
                out.append(Outcome(index, error=f"Ray: {type(exc).__name__}: {_last_line(exc)}"))
        return out

    def close(self) -> None:
        """Disconnect; a local instance started here is shut down with its processes."""
        for ref in self._running:
            self._ray.cancel(ref, force=True)
        self._running = {}
        self._ray.shutdown()


def _last_line(exc: Exception) -> str:
    """Ray's error text is a remote traceback; its last non-empty line says what happened."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return (lines[-1] if lines else type(exc).__name__)[:300]
