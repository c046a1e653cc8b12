"""The warm worker pool (needlenav.jobs.runner.WorkerPool): several batches on the same workers.

The jobs are top-level functions of this module, so spawned workers can import them.
"""

from __future__ import annotations

import os
import signal
import time

import pytest

from needlenav.jobs.runner import WorkerDiedError, WorkerPool, run_jobs

_STATE: dict = {"inits": 0}


def _init(value) -> None:
    _STATE["inits"] += 1
    _STATE["value"] = value


def _add(job: int) -> tuple:
    """job + the initializer's value, and who ran it: (result, pid, how often the initializer ran there)."""
    time.sleep(0.01)
    return job + _STATE["value"], os.getpid(), _STATE["inits"]


def _plain_add(job: int) -> int:
    return job + _STATE["value"]


def _scaled(job: tuple) -> int:
    """Per-batch data travels in the job: (x, factor)."""
    x, factor = job
    return x * factor + _STATE["value"]


def _fail_on_two(job: int) -> int:
    if job == 2:
        raise ValueError("job 2 fails")
    return job


def _die_on_one(job: int) -> int:
    if job == 1:
        os.kill(os.getpid(), signal.SIGKILL)
    time.sleep(0.05)
    return job


def _sleep_unless_zero(job: int) -> int:
    if job:
        time.sleep(30)
    return job


def _failing_init() -> None:
    raise OSError("no scene here")


def _unpicklable(job: int):
    return lambda: job


def _alive(pid: int) -> bool:
    """Running or a zombie not yet reaped (a reaped child's /proc entry is gone)."""
    return os.path.exists(f"/proc/{pid}")


@pytest.mark.parametrize("start_method", ["spawn", "fork"])
def test_two_batches_give_the_results_of_run_jobs_and_initialize_each_worker_once(start_method):
    with WorkerPool(2, initializer=_init, initargs=(100,), start_method=start_method) as pool:
        pids = set(pool.pids)
        first = list(pool.run(_add, range(10)))
        second = list(pool.run(_add, range(10, 16)))
        third = dict(pool.run(_scaled, [(x, 3) for x in range(4)]))
        assert set(pool.pids) == pids  # the same processes throughout
    reference = dict(run_jobs(_plain_add, range(16), backend="process", workers=2, initializer=_init,
                              initargs=(100,), start_method=start_method))
    assert {job: r[0] for job, r in first + second} == reference
    assert third == {(x, 3): 3 * x + 100 for x in range(4)}
    assert {r[1] for _, r in first + second} <= pids
    assert {r[2] for _, r in first + second} == {1}  # the initializer ran once in each worker
    assert pool.closed and not any(_alive(pid) for pid in pids)


def test_an_exception_in_a_job_propagates_and_closes_the_pool():
    pool = WorkerPool(2, initializer=_init, initargs=(0,))
    pids = pool.pids
    assert dict(pool.run(_plain_add, range(3))) == {0: 0, 1: 1, 2: 2}
    with pytest.raises(ValueError, match="job 2 fails") as err:
        list(pool.run(_fail_on_two, range(6)))
    assert "_fail_on_two" in str(err.value.__cause__)  # the worker's traceback
    assert pool.closed and not any(_alive(pid) for pid in pids)
    with pytest.raises(RuntimeError, match="pool is closed .*ValueError"):
        pool.run(_plain_add, range(3))


def test_a_dead_worker_is_named_and_closes_the_pool():
    with WorkerPool(2) as pool:
        list(pool.run(_die_on_one, [0, 2, 3]))
        with pytest.raises(WorkerDiedError) as err:
            list(pool.run(_die_on_one, range(6)))
        assert err.value.jobs == (1,) and err.value.indices == (1,) and err.value.exitcode == -signal.SIGKILL
        assert pool.closed
        with pytest.raises(RuntimeError, match="closed"):
            pool.run(_die_on_one, [0])


def test_closing_the_generator_terminates_the_running_jobs_at_once():
    pool = WorkerPool(2)
    pids = pool.pids
    stream = pool.run(_sleep_unless_zero, range(4))
    assert next(stream) == (0, 0)  # the other worker is now 30 s into job 1, job 2 just started
    with pytest.raises(RuntimeError, match="already running a batch"):
        pool.run(_plain_add, [0])
    t0 = time.monotonic()
    stream.close()
    assert time.monotonic() - t0 < 5, "closing waited for the running jobs"
    assert pool.closed and not any(_alive(pid) for pid in pids)


def test_a_failing_initializer_raises_its_error():
    with pytest.raises(OSError, match="no scene here"), WorkerPool(2, initializer=_failing_init) as pool:
            list(pool.run(_plain_add, range(4)))
    assert pool.closed


def test_a_result_that_cannot_be_pickled_is_an_error_that_says_so():
    with pytest.raises(RuntimeError, match="result cannot be sent"), WorkerPool(1) as pool:
        list(pool.run(_unpicklable, [1]))


def _die_in_init() -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def test_a_worker_dying_in_its_initializer_is_no_jobs_fault():
    with pytest.raises(WorkerDiedError, match="while starting .*killed by signal 9") as err:
        with WorkerPool(1, initializer=_die_in_init) as pool:
            list(pool.run(_plain_add, range(3)))
    assert err.value.jobs == () and err.value.exitcode == -signal.SIGKILL


def test_a_worker_that_died_between_batches_is_reported_before_any_job_is_sent():
    with WorkerPool(2, initializer=_init, initargs=(1,)) as pool:
        assert dict(pool.run(_plain_add, range(4))) == {i: i + 1 for i in range(4)}
        os.kill(pool.pids[0], signal.SIGKILL)
        time.sleep(0.2)
        with pytest.raises(WorkerDiedError, match="between jobs") as err:
            list(pool.run(_plain_add, range(4)))
        assert err.value.jobs == () and pool.closed
