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
from contextlib import contextmanager
from typing import Any

__all__ = ["map_on_workers", "ray_session"]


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
        if _holds:
            _holds[-1] = True  # the enclosing ray_session shuts it down
    remote: Any = ray.remote(num_cpus=1)(worker)
    actors = [remote.remote(*args(i)) for i in range(min(workers, len(jobs)))]
    try:
        pool = ActorPool(actors)
        for i, result in enumerate(
            pool.map_unordered(lambda a, job: a.run.remote(*job), list(jobs)), start=1
        ):
            yield result
            if progress is not None:
                progress(i, len(jobs))
    finally:
        for actor in actors:  # free their CPUs for the next pool of the same Ray runtime
            ray.kill(actor)
        if started and not _holds:
            ray.shutdown()


_holds: list[bool] = []  # open ray_session blocks: whether a pool started Ray inside each


@contextmanager
def ray_session() -> Iterator[None]:
    """Keep a Ray runtime that a pool starts inside the block alive until the block ends, so that a job
    of many pools (the demo) pays Ray's start-up once, and only if some pool runs at all."""
    _holds.append(False)
    try:
        yield
    finally:
        if _holds.pop():
            import ray

            ray.shutdown()
