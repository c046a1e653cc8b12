"""Where jobs run: ``serial``, ``process`` (one machine) or ``dask`` (a cluster).

One API for all three: :func:`run_jobs` takes a picklable top-level function and a list of
picklable job descriptions and yields ``(job, result)`` as results arrive (in completion
order, which differs between backends). Results do not depend on the backend or on the
order: every job carries its own seed (the caller derives it from the job's identity, not
from its position), and the function must not share state between jobs other than
read-only caches — so same seeds give the same results on every backend (tested with a
Dask ``LocalCluster``). Used by the planning pipeline (one job per entry point) and by the
benchmarks and studies.

``process``: a :class:`WorkerPool` of ``workers`` processes started with ``start_method``
(``spawn`` by default: numba and OMPL hold threads/state that a forked child must not
inherit; the platform's default where the method is not available). ``initializer(*initargs)``
runs once in each worker before its first job — the way to send large read-only data (a
scene) once per worker instead of once per job; with ``serial`` it runs once in this
process. :func:`run_jobs` starts a pool for one batch; a caller that plans again and again
keeps a :class:`WorkerPool` open and runs several batches on the same warm workers.

The pool hands each worker one job at a time over its own pipe, so it always knows which
job every worker holds. A worker that dies (a crash in compiled code, the out-of-memory
killer, a signal) ends the batch: :class:`WorkerDiedError` names the job(s) it was running
and its exit code. A job's exception, Ctrl-C (KeyboardInterrupt), a worker's death or the
consumer closing the generator terminate every worker at once (SIGTERM, SIGKILL after
:data:`TERMINATE_GRACE_S`), reap them and re-raise — the queued and running jobs are
abandoned rather than waited for, so Ctrl-C ends a plan within a second.

``dask``: ``dask.distributed`` connects to ``scheduler`` (an address such as
``tcp://10.0.0.5:8786``) or, when none is given, starts a ``LocalCluster`` of ``workers``
single-threaded worker processes. Dask is an optional extra, imported only here and only
for this backend. The package must be importable on the workers.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import time
import weakref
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

    ``exitcode``: the dead worker's exit code (negative: the signal), None when several died
    at once (``jobs``: all of theirs). ``jobs`` is empty when the worker was running none
    (it died in its initializer, or while idle between batches of a :class:`WorkerPool`).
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

#: seconds a terminated worker gets to exit on SIGTERM before it is sent SIGKILL
TERMINATE_GRACE_S = 0.5
#: seconds :meth:`WorkerPool.close` waits for idle workers to exit before terminating them
CLOSE_TIMEOUT_S = 5.0


class _RemoteTraceback(Exception):
    """The traceback of a job's exception in the worker (set as that exception's ``__cause__``)."""

    def __init__(self, text: str):
        super().__init__(text)
        self.text = text

    def __str__(self) -> str:
        return self.text


def _worker_main(conn, initializer, initargs) -> None:
    """A worker: run the initializer, then ``fn(job)`` for every ``(fn, job)`` received, until None or EOF.

    Sends ``("ready", None)`` once the initializer has run (a death before it is not any job's
    fault), then one reply per job: ``("result", value)`` or ``("error", (exception, traceback
    text))``. An initializer that fails sends ``("error", ...)`` and the worker exits."""
    # Ctrl-C in a terminal sends SIGINT to the whole foreground process group, workers
    # included. They ignore it so that only the parent decides: it gets KeyboardInterrupt,
    # terminates every worker and exits 130. A worker that raised KeyboardInterrupt itself
    # would race the parent (its death could be reported as a WorkerDiedError, exit 1) and
    # print a traceback per worker. SIGTERM gets its default action (a forked worker may have
    # inherited a handler), so that terminating a worker ends it at once, even inside
    # compiled code. The parent blocked SIGINT while starting us (the mask is inherited, see
    # WorkerPool._start): a Ctrl-C before this point stays pending and is discarded here.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if hasattr(signal, "pthread_sigmask"):
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    try:
        if initializer is not None:
            initializer(*initargs)
    except BaseException as exc:  # noqa: BLE001 - reported to the parent, which raises it
        _reply(conn, "error", _packed(exc))
        return
    if not _reply(conn, "ready", None):
        return
    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):  # the parent is gone
            return
        if message is None:
            return
        fn, job = message
        try:
            kind, value = "result", fn(job)
        except BaseException as exc:  # noqa: BLE001 - reported to the parent, which raises it
            kind, value = "error", _packed(exc)
        if not _reply(conn, kind, value):
            return


def _packed(exc: BaseException) -> tuple:
    import traceback
    return exc, "".join(traceback.format_exception(exc))


def _reply(conn, kind: str, value) -> bool:
    """Send a reply; False when the parent is gone. A result or an exception that cannot be
    pickled is replaced by an error that says so (send pickles before it writes anything)."""
    try:
        conn.send((kind, value))
        return True
    except (EOFError, OSError):
        return False
    except Exception as exc:  # noqa: BLE001 - pickling failed
        what = "result" if kind != "error" else f"exception ({type(value[0]).__name__}: {value[0]})"
        err = RuntimeError(f"the job's {what} cannot be sent from the worker: {type(exc).__name__}: {exc}")
        return _reply(conn, "error", (err, value[1] if kind == "error" else ""))


def _unpacked(value) -> BaseException:
    exc, text = value
    if text:
        exc.__cause__ = _RemoteTraceback(text)
    return exc


class WorkerPool:
    """``workers`` processes, started once, that run batches of jobs: :meth:`run`.

    ``initializer(*initargs)`` runs once in each worker when it starts (hold a scene, build a
    planner); per-batch data travels inside the jobs. ``start_method``: as for
    :func:`run_jobs`. Use it as a context manager: leaving the block closes the pool (idle
    workers are told to exit; on an exception they are terminated).

    A batch that fails — a job's exception, KeyboardInterrupt, a worker that died
    (:class:`WorkerDiedError`), or the consumer closing :meth:`run`'s generator before the end
    — terminates every worker (SIGTERM, then SIGKILL after :data:`TERMINATE_GRACE_S`), reaps
    them and re-raises: nothing is left running and nothing waits for the jobs in flight. The
    pool is closed then; a later :meth:`run` raises RuntimeError.
    """

    def __init__(self, workers: int | None = None, *, initializer: Callable | None = None, initargs: tuple = (),
                 start_method: str = "spawn"):
        self.workers = max(1, int(workers or default_workers()))
        self._ctx = mp.get_context(start_method if start_method in mp.get_all_start_methods() else None)
        self._procs: list = []
        self._conns: list = []
        self._closed_why: str | None = None
        self._running = False
        self._ready: set[int] = set()  # workers whose initializer has run
        # a pool dropped without close() (or left open at exit) must not leave processes behind;
        # the finalizer holds the lists, not the pool, and also serves terminate()
        self._finalizer = weakref.finalize(self, _stop, os.getpid(), self._procs, self._conns)
        self._start(initializer, tuple(initargs))

    @property
    def pids(self) -> tuple[int, ...]:
        """The worker processes' pids."""
        return tuple(p.pid for p in self._procs)

    @property
    def closed(self) -> bool:
        return self._closed_why is not None

    def __enter__(self) -> WorkerPool:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.terminate(f"the block ended with {exc_type.__name__}")

    def _start(self, initializer, initargs) -> None:
        # SIGINT is blocked while the workers start: they inherit the mask (fork, and exec
        # for spawn) and only unblock it once they ignore SIGINT, so a Ctrl-C while starting
        # cannot kill a half-started worker; here it is delivered when unblocked below.
        mask = hasattr(signal, "pthread_sigmask")
        old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT}) if mask else None
        try:
            for _ in range(self.workers):
                mine, theirs = self._ctx.Pipe(duplex=True)
                proc = self._ctx.Process(target=_worker_main, args=(theirs, initializer, initargs),
                                         name="needlenav-worker")
                try:
                    proc.start()
                finally:
                    theirs.close()  # the worker's end lives in the worker only: its death is EOF here
                self._procs.append(proc)
                self._conns.append(mine)
        except BaseException:
            self.terminate("starting it failed")
            raise
        finally:
            if mask:
                signal.pthread_sigmask(signal.SIG_SETMASK, old)

    def run(self, fn: Callable, jobs: Iterable) -> Iterator[tuple[object, object]]:
        """Yield ``(job, fn(job))`` for every job, in completion order, on this pool's workers.

        RuntimeError at once when the pool is closed or another batch is still running."""
        self._check_usable()
        return self._run(fn, list(jobs))

    def _check_usable(self) -> None:
        if self.closed:
            raise RuntimeError(f"the worker pool is closed ({self._closed_why}); start a new one")
        if self._running:
            raise RuntimeError("the worker pool is already running a batch; finish or close it first")

    def _run(self, fn, jobs):
        self._check_usable()
        self._running = True
        try:
            yield from self._batch(fn, jobs)
        except BaseException as exc:
            # a job's error, a dead worker, Ctrl-C, an error of the consumer or an abandoned
            # generator (GeneratorExit): stop every job in flight now instead of waiting for it
            self.terminate(f"a batch ended with {type(exc).__name__}")
            raise
        finally:
            self._running = False

    def _batch(self, fn, jobs) -> Iterator[tuple[object, object]]:
        from multiprocessing.connection import wait

        gone = {w for w, p in enumerate(self._procs) if p.exitcode is not None}
        if gone:  # died while idle, since the last batch
            raise self._died(gone, {}, jobs)
        queued = iter(range(len(jobs)))
        holding: dict[int, int] = {}  # worker -> index of the job it has been sent
        by_conn = {id(c): w for w, c in enumerate(self._conns)}
        by_sentinel = {p.sentinel: w for w, p in enumerate(self._procs)}
        done = 0
        while done < len(jobs):
            for w in range(len(self._procs)):  # one job at a time per worker: we know who runs what
                if w not in holding:
                    i = next(queued, None)
                    if i is None:
                        break
                    holding[w] = i
                    try:
                        self._conns[w].send((fn, jobs[i]))
                    except (EOFError, OSError):  # it died; its sentinel tells below
                        pass
            ready = wait(self._conns + list(by_sentinel))
            exited = {by_sentinel[obj] for obj in ready if obj in by_sentinel}
            dead = set()
            # every reply there is, also from workers that exited: a result or an error sent
            # just before a death is not lost, and the "ready" before it is seen
            for w in sorted({by_conn[id(obj)] for obj in ready if id(obj) in by_conn} | exited):
                conn = self._conns[w]
                while conn.poll():
                    try:
                        kind, value = conn.recv()
                    except (EOFError, OSError):
                        dead.add(w)
                        break
                    except Exception as exc:  # noqa: BLE001 - cannot unpickle what the worker sent
                        kind, value = "error", (RuntimeError(f"a reply from a worker cannot be read: "
                                                             f"{type(exc).__name__}: {exc}"), "")
                    if kind == "ready":
                        self._ready.add(w)
                        continue
                    if kind == "error":  # a job's exception or, before "ready", the initializer's
                        raise _unpacked(value)
                    done += 1
                    yield jobs[holding.pop(w)], value
                    if self.closed:  # closed by the consumer while this batch was suspended
                        raise RuntimeError(f"the worker pool was closed during a batch ({self._closed_why})")
            dead |= exited
            if dead:
                raise self._died(dead, holding, jobs)

    def _died(self, dead: set, holding: dict, jobs: list) -> WorkerDiedError:
        """The error for workers that died by themselves, naming the jobs they were running.

        A worker that died before its initializer finished, or while idle, was running no job."""
        # others that died at the same moment (the out-of-memory killer) are not in doubt either
        dead |= {w for w, p in enumerate(self._procs) if p.exitcode is not None}
        codes = {}
        for w in dead:
            self._procs[w].join(1.0)  # the sentinel can be ready a moment before the exit status
            codes[w] = self._procs[w].exitcode
        named = sorted(holding[w] for w in dead if w in holding and w in self._ready)
        exitcode = codes[next(iter(dead))] if len(dead) == 1 else None
        message = None
        if not named:
            when = ("while starting (in its initializer)" if any(w not in self._ready for w in dead)
                    else "between jobs")
            codes_text = ", ".join(exit_text(c).strip(" ()") for c in codes.values() if c is not None)
            message = (f"a worker process of the pool died {when}" + (f" ({codes_text})" if codes_text else "")
                       + "; the run was abandoned")
        return WorkerDiedError(tuple(jobs[i] for i in named), tuple(named), exitcode, message)

    def close(self) -> None:
        """Tell the idle workers to exit and reap them (terminated after :data:`CLOSE_TIMEOUT_S`)."""
        if self.closed:
            return
        if self._running:  # a batch left suspended: its jobs in flight are abandoned
            self.terminate("it was closed during a batch")
            return
        self._closed_why = "it was closed"
        for conn in self._conns:
            try:
                conn.send(None)
            except (EOFError, OSError):
                pass
        try:
            deadline = time.monotonic() + CLOSE_TIMEOUT_S
            for proc in self._procs:
                proc.join(max(0.0, deadline - time.monotonic()))
        finally:
            self._finalizer()  # terminates whatever did not exit, closes the pipes

    def terminate(self, why: str = "it was terminated") -> None:
        """End every worker now (SIGTERM, SIGKILL after :data:`TERMINATE_GRACE_S`) and reap them."""
        if self._closed_why is None:
            self._closed_why = why
        self._finalizer()


def _stop(owner: int, procs: list, conns: list) -> None:
    """SIGTERM every live worker, SIGKILL those still alive after the grace, reap all, close the pipes.

    Only in the process that started them (a forked child holds a copy of these lists)."""
    if os.getpid() != owner:
        return
    # a second Ctrl-C must not cut this short and leave workers running or unreaped: SIGINT
    # waits (at most the grace) and raises KeyboardInterrupt once they are all gone
    mask = hasattr(signal, "pthread_sigmask")
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT}) if mask else None
    try:
        for proc in procs:
            if proc.exitcode is None:
                proc.terminate()
        deadline = time.monotonic() + TERMINATE_GRACE_S
        for proc in procs:
            proc.join(max(0.0, deadline - time.monotonic()))
        for proc in procs:
            if proc.exitcode is None:
                proc.kill()
                proc.join()
        for conn in conns:
            conn.close()
    finally:
        if mask:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _process(fn, jobs, workers, initializer, initargs, start_method):
    """The ``process`` backend: one :class:`WorkerPool` for one batch (no more workers than jobs)."""
    with WorkerPool(min(workers, len(jobs)), initializer=initializer, initargs=initargs,
                    start_method=start_method) as pool:
        yield from pool.run(fn, jobs)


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
