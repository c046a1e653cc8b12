"""The job runner (needlenav.jobs.runner) on its own: initializer, a dying worker, an error.

The jobs are top-level functions of this module, so spawned workers can import them.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest

from needlenav.errors import BadInputError
from needlenav.jobs.runner import WorkerDiedError, check_backend, run_jobs

_STATE: dict = {}


def _remember(value) -> None:
    _STATE["value"] = value


def _add_state(job: int) -> int:
    return job + _STATE["value"]


def _die_on_three(job: int) -> int:
    if job == 3:
        os.kill(os.getpid(), signal.SIGKILL)
    time.sleep(0.05)
    return job


def _fail_first_then_mark(job: tuple) -> int:
    index, folder = job
    if index == 0:
        raise ValueError("job 0 fails")
    time.sleep(0.2)
    Path(folder, f"{index}.done").write_text("")
    return index


@pytest.mark.parametrize("backend", ["serial", "process"])
def test_initializer_runs_before_the_jobs_on_every_backend(backend):
    out = dict(run_jobs(_add_state, range(6), backend=backend, workers=2, initializer=_remember, initargs=(100,)))
    assert out == {i: i + 100 for i in range(6)}


def test_a_killed_spawned_worker_is_named_with_its_signal():
    with pytest.raises(WorkerDiedError) as err:
        list(run_jobs(_die_on_three, range(8), backend="process", workers=2))
    assert err.value.indices == (3,) and err.value.jobs == (3,)
    assert err.value.exitcode == -signal.SIGKILL
    assert "killed by signal 9" in str(err.value) and "job #3" in str(err.value)


def test_a_failing_job_stops_the_queued_ones(tmp_path):
    jobs = [(i, str(tmp_path)) for i in range(30)]
    with pytest.raises(ValueError, match="job 0 fails"):
        for _ in run_jobs(_fail_first_then_mark, jobs, backend="process", workers=2):
            pass
    done = len(list(tmp_path.glob("*.done")))
    assert done < 10, f"{done} of the 29 queued jobs ran after the failure"


def test_backend_checks_name_the_parameter():
    with pytest.raises(BadInputError, match="unknown backend 'threads'"):
        check_backend("threads")
    with pytest.raises(BadInputError, match="only used with backend 'dask'"):
        check_backend("process", "tcp://127.0.0.1:8786")
