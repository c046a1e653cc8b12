"""Where jobs run: ``serial``, ``process`` (one machine) or ``dask`` (a cluster).

One API for all three: :func:`run_jobs` takes a picklable top-level function and a list of
picklable job descriptions and yields ``(job, result)`` as results arrive (in completion
order, which differs between backends). Results do not depend on the backend or on the
order: every job carries its own seed (the caller derives it from the job's identity, not
from its position), and the function must not share state between jobs other than
read-only caches — so same seeds give the same results on every backend (tested with a
Dask ``LocalCluster``). Used by the planning pipeline (one job per entry point) and by the
benchmarks and studies.

``process``: a pool of ``workers`` processes started with ``start_method`` (``spawn`` by
default: numba and OMPL hold threads/state that a forked child must not inherit; the
platform's default where the method is not available). ``initializer(*initargs)`` runs
once in each worker before its first job — the way to send large read-only data (a scene)
once per worker instead of once per job; with ``serial`` it runs once in this process. A
worker that dies (a crash in compiled code, the out-of-memory killer, a signal) breaks
the pool: :class:`WorkerDiedError` then names the job(s) that worker was running. Each
worker writes its pid into a shared slot of the job it starts, and the dead one is told
apart from the pool's other workers (which the executor then terminates with SIGTERM) by
its exit code; when that cannot be decided, every job in flight is named.

``dask``: ``dask.distributed`` connects to ``scheduler`` (an address such as
``tcp://10.0.0.5:8786``) or, when none is given, starts a ``LocalCluster`` of ``workers``
single-threaded worker processes. Dask is an optional extra, imported only here and only
for this backend. The package must be importable on the workers.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from typing import Callable, Iterable, Iterator

from ..errors import BadInputError, NeedlenavError

BACKENDS = ("serial", "process", "dask")


def default_workers() -> int:
    return max(1, min(2, os.cpu_count() or 1))


def exit_text(exitcode: int | None) -> str:
    """`` (killed by signal 9)`` / `` (exit code 3)`` for a process's exit code; "" when unknown."""
    if exitcode is None:
        return ""
    return f" (killed by signal {-exitcode})" if exitcode < 0 else f" (exit code {exitcode})"


class WorkerDiedError(NeedlenavError):
    """A worker process died while running ``jobs`` (positions ``indices`` in the job list).

    ``exitcode``: the dead worker's exit code (negative: the signal), None when it could not
    be told apart from the others — then ``jobs`` are all the jobs in flight.
    """

    def __init__(self, jobs: tuple, indices: tuple, exitcode: int | None, message: str | None = None):
        self.jobs, self.indices, self.exitcode = tuple(jobs), tuple(indices), exitcode
        if message is None:
            which = ", ".join(f"#{i}" for i in self.indices) or "unknown"
            message = f"a worker process died{exit_text(exitcode)} while running job {which}; the run was abandoned"
        super().__init__(message)


def check_backend(backend: str, scheduler: str | None = None) -> None:
    """BadInputError unless ``backend`` is known, ``scheduler`` goes with it and its optional
    dependency is installed — so a caller can refuse before it writes anything."""
    if backend not in BACKENDS:
        raise BadInputError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    if scheduler is not None and backend != "dask":
        raise BadInputError(f"a scheduler address is only used with backend 'dask', not {backend!r}")
    if backend == "dask":
        try:
            import dask.distributed  # noqa: F401  (optional: imported only to see whether it is there)
        except ImportError as exc:
            raise BadInputError(f"backend 'dask' needs the optional dependency dask[distributed] ({exc}): "
                                'pip install "needlenav[dask]"') from None


def run_jobs(fn: Callable, jobs: Iterable, backend: str = "serial", workers: int | None = None,
             scheduler: str | None = None, *, initializer: Callable | None = None, initargs: tuple = (),
             start_method: str = "spawn") -> Iterator[tuple[object, object]]:
    """Yield ``(job, fn(job))`` for every job, as they complete."""
    jobs = list(jobs)
    workers = workers or default_workers()
    check_backend(backend, scheduler)
    if initializer is not None and backend == "dask":
        raise ValueError("an initializer is supported by the serial and process backends only")
    if not jobs:
        return
    if backend == "serial":
        if initializer is not None:
            initializer(*initargs)
        for job in jobs:
            yield job, fn(job)
    elif backend == "process":
        yield from _process(fn, jobs, workers, initializer, initargs, start_method)
    else:
        yield from _dask(fn, jobs, workers, scheduler)


# ---------------------------------------------------------------- process

_STARTED = None  # in a worker: the shared array of the pid that started each job (0: not started)


def _init_worker(started, initializer, initargs) -> None:
    global _STARTED
    _STARTED = started
    if initializer is not None:
        initializer(*initargs)


def _run_traced(fn, index: int, job):
    _STARTED[index] = os.getpid()  # so that a death of this process can be traced to this job
    return fn(job)


def _process(fn, jobs, workers, initializer, initargs, start_method):
    ctx = mp.get_context(start_method if start_method in mp.get_all_start_methods() else None)
    started = ctx.Array("q", len(jobs), lock=False)
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker,
                               initargs=(started, initializer, tuple(initargs)))
    futures: dict = {}
    try:
        for i, job in enumerate(jobs):
            futures[pool.submit(_run_traced, fn, i, job)] = i
        for fut in as_completed(futures):
            yield jobs[futures[fut]], fut.result()
    except BrokenProcessPool:
        # the worker processes (a private attribute of the executor, cleared by shutdown; without
        # it every job in flight is named). shutdown(wait=True) waits for the executor's own
        # thread, which terminates the survivors and reaps them all, so the exit codes read
        # afterwards are final (reaping them from this thread too would race with it).
        procs = dict(getattr(pool, "_processes", None) or {})
        pool.shutdown(wait=True)
        raise _worker_died(procs, futures, started, jobs) from None
    except BaseException:
        # a job's error, an error of the consumer, Ctrl-C or an abandoned generator: do not run
        # every queued job before it reaches the caller
        pool.shutdown(wait=True, cancel_futures=True)
        raise
    pool.shutdown(wait=True)


def _worker_died(procs: dict, futures, started, jobs) -> WorkerDiedError:
    """The error for a broken pool, naming the job(s) the dead worker was running.

    ``procs``: pid -> Process of the pool's workers, all of them reaped. The dead worker is the
    one whose exit code is neither 0 nor the SIGTERM the executor sent the others."""
    finished = {i for fut, i in futures.items()  # results that arrived before the break are not in doubt
                if fut.done() and not fut.cancelled() and fut.exception() is None}
    in_flight = [i for i in range(len(jobs)) if started[i] and i not in finished]
    codes = {pid: proc.exitcode for pid, proc in procs.items()}
    dead = [i for i in in_flight if codes.get(started[i]) not in (None, 0, -signal.SIGTERM)]
    named = dead or in_flight
    exitcode = codes[started[dead[0]]] if len(dead) == 1 else None
    return WorkerDiedError(tuple(jobs[i] for i in named), tuple(named), exitcode)


# ---------------------------------------------------------------- dask


def _dask(fn, jobs, workers, scheduler):
    from dask.distributed import Client, LocalCluster, as_completed  # checked by check_backend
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
