"""One worker pool for every closed-loop job: collection, policy evaluation, paired shield evaluation.

``map_on_workers(Worker, args, jobs, workers=N)`` builds one ``Worker(*args(i))`` per worker (a Ray actor
with one CPU and one torch thread, locally or on a cluster at ``ray_address``) and yields
``worker.run(*job)`` for every job as each finishes (unordered). ``workers=0`` runs in this process, in
order, for tests and debugging. Workers are built once, so the policy and the environments they load are
reused by every job they run.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from typing import Any

__all__ = ["map_on_workers"]


def map_on_workers(
    worker: type,
    args: Callable[[int], tuple],
    jobs: Sequence[tuple],
    *,
    workers: int = 2,
    ray_address: str | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> Iterator[Any]:
    """Results of ``worker.run(*job)`` for every job (module doc); ``args(i)`` builds worker i."""
    if not jobs:
        return
    if workers == 0:
        local = worker(*args(0))
        for i, job in enumerate(jobs, start=1):
            yield local.run(*job)
            if progress is not None:
                progress(i, len(jobs))
        return
    import ray
    from ray.util import ActorPool

    started = not ray.is_initialized()
    if started:
        runtime = {"env_vars": {"OMP_NUM_THREADS": "1", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "")}}
        if ray_address:
            ray.init(address=ray_address, runtime_env=runtime, log_to_driver=False)
        else:
            ray.init(num_cpus=workers, include_dashboard=False, runtime_env=runtime, log_to_driver=False)
    try:
        remote = ray.remote(num_cpus=1)(worker)
        pool = ActorPool([remote.remote(*args(i)) for i in range(min(workers, len(jobs)))])
        for i, result in enumerate(pool.map_unordered(lambda a, job: a.run.remote(*job), jobs), start=1):
            yield result
            if progress is not None:
                progress(i, len(jobs))
    finally:
        if started:
            ray.shutdown()
