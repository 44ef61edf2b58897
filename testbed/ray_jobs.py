"""Jobs on Ray, their results gathered on the driver (``--ray`` of ``generate`` and
``experiment``).

Results come back to the driver, which writes them, so cluster nodes need no shared
filesystem. ``address`` is ``"local"`` for a fresh local instance, else a cluster address.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator

RAY_HINT = "pip install 'aif-testbed[ray]'  (or: pip install ray)"
#: what the workers must see as the driver does: the GL backend chosen for rendering
FORWARDED_ENV = ("MUJOCO_GL", "LP_NUM_THREADS", "PYOPENGL_PLATFORM", "OMP_NUM_THREADS")


class RayUnavailable(RuntimeError):
    """``--ray`` was asked for and Ray is not installed."""


def as_completed(address: str, function: Callable, jobs: Iterable[tuple]) -> Iterator:
    """Run ``function(*job)`` for every job as a one-CPU Ray task; yield each result as it
    returns. A Ray instance started here is shut down at the end."""
    try:
        import ray
    except ImportError as error:
        raise RayUnavailable(f"--ray needs Ray: {RAY_HINT}") from error
    started_here = not ray.is_initialized()
    if started_here:
        env_vars = {k: os.environ[k] for k in FORWARDED_ENV if k in os.environ}
        ray.init(address=None if address == "local" else address, include_dashboard=False,
                 log_to_driver=False, runtime_env={"env_vars": env_vars})
    try:
        remote = ray.remote(num_cpus=1)(function)
        pending = [remote.remote(*job) for job in jobs]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            yield ray.get(done[0])
    finally:
        if started_here:
            ray.shutdown()
