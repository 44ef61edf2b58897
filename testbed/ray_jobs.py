"""Jobs on Ray, their results gathered on the driver (``--ray`` of ``generate`` and
``experiment``).

Results come back to the driver, which writes them, so cluster nodes need no shared
filesystem. ``address`` is ``"local"`` for a fresh local instance, else a cluster address.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator
from typing import Any

RAY_HINT = "pip install 'aif-testbed[ray]'  (or: pip install ray)"
#: what the workers must see as the driver does: the GL backend and the thread counts
FORWARDED_ENV = ("MUJOCO_GL", "LP_NUM_THREADS", "PYOPENGL_PLATFORM", "OMP_NUM_THREADS")


class RayUnavailable(RuntimeError):
    """``--ray`` was asked for and Ray is not installed."""


def as_completed(address: str, function: Callable, jobs: Iterable[tuple],
                 on_error: Callable[[tuple, Exception], Any] | None = None,
                 worker_output: bool = False,
                 gpus: Callable[[tuple], float] | None = None) -> Iterator:
    """Run ``function(*job)`` for every job as a one-CPU Ray task (holding ``gpus(job)``
    GPUs as well, if given: Ray hides the GPUs from a task that asks for none); yield each
    result as it returns. A task that fails (an exception, its worker killed) raises here, or yields
    ``on_error(job, error)`` so the other tasks go on. A Ray instance started here is shut
    down when the generator ends or is closed; ``worker_output``: it forwards what the
    workers print to this process's output (Ray's ``log_to_driver``)."""
    try:
        import ray
    except ImportError as error:
        raise RayUnavailable(f"--ray needs Ray: {RAY_HINT}") from error
    started_here = not ray.is_initialized()
    if started_here:
        env_vars = {k: os.environ[k] for k in FORWARDED_ENV if k in os.environ}
        ray.init(address=None if address == "local" else address, include_dashboard=False,
                 log_to_driver=worker_output, runtime_env={"env_vars": env_vars})
    try:
        remote = ray.remote(num_cpus=1)(function)
        pending = {remote.options(num_gpus=gpus(job) if gpus else 0).remote(*job): job
                   for job in jobs}
        while pending:
            (done,), _ = ray.wait(list(pending), num_returns=1)
            job = pending.pop(done)
            try:
                result = ray.get(done)
            except ray.exceptions.RayError as error:
                if on_error is None:
                    raise
                result = on_error(job, error)
            yield result
    finally:
        if started_here:
            ray.shutdown()
