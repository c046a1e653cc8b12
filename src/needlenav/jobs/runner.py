"""Where benchmark jobs run: ``serial``, ``process`` (one machine) or ``dask`` (a cluster).

One API for all three: :func:`run_jobs` takes a picklable top-level function and a list of
picklable job descriptions and yields ``(job, result)`` as results arrive (in completion
order, which differs between backends). Results do not depend on the backend or on the
order: every job carries its own seed (the caller derives it from the job's identity, not
from its position), and the function must not share state between jobs other than
read-only caches — so same seeds give the same results on every backend (tested with a
Dask ``LocalCluster``).

``dask``: ``dask.distributed`` connects to ``scheduler`` (an address such as
``tcp://10.0.0.5:8786``) or, when none is given, starts a ``LocalCluster`` of ``workers``
single-threaded worker processes. Dask is an optional extra, imported only here and only
for this backend. The package must be importable on the workers.
"""

from __future__ import annotations

import os
from typing import Callable, Iterable, Iterator

from ..errors import BadInputError

BACKENDS = ("serial", "process", "dask")


def default_workers() -> int:
    return max(1, min(2, os.cpu_count() or 1))


def run_jobs(fn: Callable, jobs: Iterable, backend: str = "serial", workers: int | None = None,
             scheduler: str | None = None) -> Iterator[tuple[object, object]]:
    """Yield ``(job, fn(job))`` for every job, as they complete."""
    jobs = list(jobs)
    workers = workers or default_workers()
    if backend not in BACKENDS:
        raise BadInputError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    if scheduler is not None and backend != "dask":
        raise BadInputError("--scheduler is only used with --backend dask")
    if not jobs:
        return
    if backend == "serial":
        for job in jobs:
            yield job, fn(job)
    elif backend == "process":
        yield from _process(fn, jobs, workers)
    else:
        yield from _dask(fn, jobs, workers, scheduler)


def _process(fn, jobs, workers):
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    # spawn, not fork: numba and OMPL hold threads/state that a forked child must not inherit
    with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
        futures = {pool.submit(fn, job): job for job in jobs}
        for fut in as_completed(futures):
            yield futures[fut], fut.result()


def _dask(fn, jobs, workers, scheduler):
    try:
        from dask.distributed import Client, LocalCluster, as_completed
    except ImportError as exc:
        raise BadInputError(f"--backend dask needs the optional dependency dask[distributed]: {exc}") from None
    cluster = None
    try:
        if scheduler:
            try:
                client = Client(scheduler, timeout=10)
            except (OSError, TimeoutError) as exc:
                raise BadInputError(f"cannot reach the Dask scheduler at {scheduler!r}: {exc}") from None
        else:
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                   dashboard_address=None)
            client = Client(cluster)
        with client:
            futures = [client.submit(fn, job, pure=False) for job in jobs]
            index = {f.key: job for f, job in zip(futures, jobs)}
            for fut in as_completed(futures):
                yield index[fut.key], fut.result()
    finally:
        if cluster is not None:
            cluster.close()
