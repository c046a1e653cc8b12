"""Batch mode: run many insertion logs (a study) through a filter, fast, optionally over processes.

A study is a list of :class:`EstimateJob` (params file, log file, output EST.csv, filter,
seed) or an in-memory list of (params, log). Speed comes from doing the expensive things
once: the numba kernels compile (or load from the cache) once per process, one filter
object is built per distinct parameter set and reused for every log that shares it, and
with ``backend="process"`` the jobs are spread over worker processes (spawned; each warms
up once) through :func:`needlenav.jobs.runner.run_jobs`. Results do not depend on the
backend: each job carries its own seed.

:func:`study_jobs` builds the jobs of a folder of insertions (every sub-folder holding a
``params.toml`` and a ``log.csv``, as ``needlenav simulate`` writes them). Each job writes
its EST.csv atomically and returns a one-line summary (rows, seconds and steps per second of
the filter's run as timed here, share of low-confidence rows, samples rejected); a job whose
inputs are bad returns the error message instead of stopping the study.

The filter is a registry name (``estimate --filter``): the default ``ekf`` uses the sensor
positions only, so a study of 5-DoF logs that should use the sensor axes asks for
``filter="ekf-gated"`` (or ``ukf``/``pf``). Before the layout refactor ``ekf`` switched to
the gated EKF by itself on such logs.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...errors import BadInputError
from ...estimation.registry import get_model, make_filter
from ...io.estimate_csv import write_track
from ...io.insertion_log import read_insertion_log
from ...io.params import read_params
from ...jobs.runner import run_jobs
from .timing import timed


@dataclass(frozen=True)
class EstimateJob:
    params_path: str
    log_path: str
    out_path: str
    filter: str = "ekf"
    seed: int = 0


@dataclass(frozen=True)
class JobResult:
    job: EstimateJob
    ok: bool
    rows: int = 0
    seconds: float = 0.0
    steps_per_s: float = float("nan")
    low_confidence_fraction: float = float("nan")
    rejected: int = 0
    error: str = ""


_FILTER_CACHE: dict = {}


def _filter_for(params_path: str, name: str, seed: int):
    """One filter object per (params file, its mtime, filter, seed) per process."""
    key = (params_path, os.path.getmtime(params_path), name, seed)
    if key not in _FILTER_CACHE:
        params = read_params(params_path)
        _FILTER_CACHE[key] = (params, make_filter(params, name, seed))
    return _FILTER_CACHE[key]


def run_estimate_job(job: EstimateJob) -> JobResult:
    """Filter one log into its EST.csv; never raises for bad input (the result says why)."""
    try:
        params, filt = _filter_for(job.params_path, job.filter, job.seed)
        log = read_insertion_log(job.log_path, get_model(params.model).n_segments)
        track, sec, sps = timed(filt.run, log)
        write_track(job.out_path, track)
    except BadInputError as exc:
        return JobResult(job=job, ok=False, error=str(exc))
    ex = track.extras
    return JobResult(job=job, ok=True, rows=len(log), seconds=sec, steps_per_s=sps,
                     low_confidence_fraction=float(np.mean(ex["low_confidence"])) if "low_confidence" in ex else float("nan"),
                     rejected=int(np.sum(ex["rejected"])) if "rejected" in ex else 0)


def study_jobs(root, filter: str = "ekf", seed: int = 0, out_name: str = "est.csv") -> list[EstimateJob]:
    """The jobs of every insertion folder under ``root`` (sorted, reproducible order)."""
    root = Path(root)
    if not root.is_dir():
        raise BadInputError(f"{root}: not a folder of insertions")
    jobs = []
    for params in sorted(root.rglob("params.toml")):
        log = params.with_name("log.csv")
        if log.exists():
            jobs.append(EstimateJob(str(params), str(log), str(params.with_name(out_name)), filter, seed))
    if not jobs:
        raise BadInputError(f"{root}: no sub-folder with params.toml and log.csv")
    return jobs


def run_study(jobs, backend: str = "serial", workers: int | None = None, progress=None) -> list[JobResult]:
    """Run every job; results in the order of ``jobs`` whatever the backend."""
    jobs = list(jobs)
    it = run_jobs(run_estimate_job, jobs, backend=backend, workers=workers)
    if progress is not None:
        it = progress(it, total=len(jobs), desc="study")
    pos: dict = {}  # positions of each job (frozen dataclasses: equal jobs take theirs in turn)
    for i, j in enumerate(jobs):
        pos.setdefault(j, []).append(i)
    out = [None] * len(jobs)
    for job, res in it:
        out[pos[job].pop(0)] = res
    return out


def run_many(params, logs, filter: str = "ekf", seed: int = 0) -> list:
    """In-process batch: one filter for ``params`` run over every log; list of PoseTrack."""
    filt = make_filter(params, filter, seed)
    return [filt.run(log) for log in logs]
