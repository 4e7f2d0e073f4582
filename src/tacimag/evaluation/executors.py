"""Where a study's units run: local subprocesses (the default) or tasks on a Ray cluster.

The study runner (``study.run_units``) decides *when* a unit may start (after
its dependencies, skipping units already done); an executor decides *where*
and *how many at once*:

* :class:`LocalExecutor` runs ``jobs`` units side by side as subprocesses of
  this machine, each with ``cpu_count // jobs`` torch threads.
* :class:`RayExecutor` submits every unit that is ready as a Ray task that
  declares its resources (``Unit.cpus``; one GPU for a training unit when the
  cluster has GPUs), and Ray places and queues them. A task runs the same
  ``tacimag`` command in a subprocess of a Ray worker, in the driver's
  working directory, so the study folder must be the same path on every node
  (a shared filesystem, or a path synced to each node; ``docs/scale.md``).

Both write the same ``units/<id>.json`` markers with the same hashes, so a
study started with one executor can be finished with the other.
"""

from __future__ import annotations

import os
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from pathlib import Path
from typing import Any, Protocol

EXECUTORS = ("local", "ray")


class Executor(Protocol):
    #: units the runner keeps in flight at once (None: every ready unit; the executor queues)
    capacity: int | None
    #: units that run side by side, for the time-left estimate
    parallelism: int

    def submit(self, root: Path, unit: Any, unit_hash: str) -> Any: ...

    def wait(self, handles: list, timeout: float) -> list: ...

    def result(self, handle: Any) -> None: ...

    def close(self) -> None: ...


class LocalExecutor:
    """``jobs`` units at a time as subprocesses of this machine."""

    def __init__(self, jobs: int = 1):
        self.capacity = self.parallelism = max(1, jobs)
        # units side by side: oversubscribed torch threads slow every unit ~10x on a CPU
        self.threads = (max(1, (os.cpu_count() or 1) // self.capacity)
                        if self.capacity > 1 else None)
        self._pool = ThreadPoolExecutor(max_workers=self.capacity)

    def submit(self, root: Path, unit, unit_hash: str) -> Future:
        from tacimag.evaluation.study import run_unit

        return self._pool.submit(run_unit, root, unit, unit_hash, self.threads)

    def wait(self, handles: list, timeout: float) -> list:
        finished, _ = wait(handles, timeout=timeout, return_when=FIRST_COMPLETED)
        return list(finished)

    def result(self, handle: Future) -> None:
        handle.result()  # re-raises a failed unit

    def close(self) -> None:
        self._pool.shutdown(wait=True)


def _run_unit_on_ray(cwd: str, env: dict[str, str], root: str, unit, unit_hash: str,
                     threads: int) -> None:
    """The body of a unit's Ray task: the driver's ``run_unit``, from the driver's folder."""
    from tacimag.evaluation.study import run_unit

    run_unit(Path(root), unit, unit_hash, threads, cwd=cwd, env=env)


class RayExecutor:
    """Every ready unit as a Ray task with declared resources; Ray queues and places them.

    ``address``: None starts a local Ray instance on this machine (its CPUs);
    ``"auto"`` joins the cluster this machine belongs to; ``"ray://HOST:PORT"``
    connects through Ray Client.
    """

    # the driver's environment that units need on every node (rendering, weights, threads)
    FORWARDED_ENV = ("MUJOCO_GL", "PYOPENGL_PLATFORM", "TACIMAG_WEIGHTS", "HF_HUB_OFFLINE")

    def __init__(self, address: str | None = None):
        try:
            import ray
        except ImportError as exc:
            raise RuntimeError('--executor ray needs Ray: pip install "tacimag[ray]"') from exc
        import logging

        self._ray = ray
        self._started_here = not ray.is_initialized()
        if self._started_here:
            kwargs: dict = {"logging_level": logging.WARNING, "log_to_driver": False}
            if address is None:
                kwargs["include_dashboard"] = False
            ray.init(address=address, **kwargs)
        resources = ray.cluster_resources()
        self.gpus = int(resources.get("GPU", 0))
        cpus = int(resources.get("CPU", 1))
        # a task asking for more CPUs than any one node has would never be placed
        self.node_cpus = max([int(n.get("Resources", {}).get("CPU", 0)) for n in ray.nodes()
                              if n.get("Alive")] or [1])
        self.capacity = None
        self.parallelism = max(1, cpus)
        self._task = ray.remote(_run_unit_on_ray)
        self._cwd = os.getcwd()
        self._env = {k: os.environ[k] for k in self.FORWARDED_ENV if k in os.environ}

    def resources(self, unit) -> dict:
        """What a unit's task asks of the cluster: its CPUs (at most a node's), and one
        GPU for a training unit when the cluster has GPUs."""
        wanted = {"num_cpus": max(1, min(unit.cpus, self.node_cpus)), "num_gpus": 0}
        if unit.wants_gpu and self.gpus:
            wanted["num_gpus"] = 1
        return wanted

    def submit(self, root: Path, unit, unit_hash: str):
        wanted = self.resources(unit)
        return self._task.options(**wanted, max_retries=0).remote(
            self._cwd, self._env, str(root), unit, unit_hash, wanted["num_cpus"])

    def wait(self, handles: list, timeout: float) -> list:
        finished, _ = self._ray.wait(handles, num_returns=1, timeout=timeout)
        return finished

    def result(self, handle) -> None:
        try:
            self._ray.get(handle)
        except self._ray.exceptions.RayTaskError as exc:
            cause = getattr(exc, "cause", None)  # the unit's own error, one line
            raise (cause if isinstance(cause, Exception) else RuntimeError(str(exc))) from None

    def close(self) -> None:
        if self._started_here:
            self._ray.shutdown()


def make_executor(name: str, jobs: int = 1, address: str | None = None) -> Executor:
    """The executor called ``name`` (``EXECUTORS``)."""
    if name == "local":
        if address is not None:
            raise ValueError("--address is for --executor ray")
        return LocalExecutor(jobs)
    if name == "ray":
        if jobs != 1:
            raise ValueError("--jobs is for the local executor; on Ray the cluster's "
                             "resources decide how many units run at once")
        return RayExecutor(address)
    raise ValueError(f"unknown executor {name!r}; choose one of {', '.join(EXECUTORS)}")
