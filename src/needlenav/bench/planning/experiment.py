"""`needlenav bench planning`: the thesis's chapter-3 experiments on the built-in brain (§3.4.2).

The jobs (``grid``: Fig. 3.7; ``t32``: Table 3.2; ``first``: time to the first feasible
path) and their seeds are described in :mod:`.jobs`; the tables in :mod:`.tables`; report.md
and the figure in :mod:`.report`. Table 3.3 (raw-path time, KSV vs ellipsoidal, one trial
per area centre) is read from the ``grid`` rows (:func:`.tables.raw_path_seconds`).

Jobs run on any backend of :func:`needlenav.jobs.runner.run_jobs` (serial, process, Dask):
same seeds, same results, timing columns and the OMPL planners excepted.

Resumable (:mod:`needlenav.bench.runlog`): every finished job is appended to
``DIR/jobs.jsonl``; a restarted run on the same DIR skips the jobs already there (a torn
last line from a kill is dropped) and refuses a DIR whose ``DIR/bench_config.json`` holds
other settings. ``results.csv``, ``summary.json``, ``stats.json``, ``table_3_2.csv``,
``report.md`` and ``fig_3_7.png`` are written atomically at the end from all the jobs;
``wall_times.json`` keeps the wall time of every invocation.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from ...errors import BadInputError
from ...io.atomic import json_safe, write_json, write_text
from ...jobs.runner import check_backend, run_jobs
from ...scene.mni import mni_queries
from ..runlog import RunLog, check_settings, claim_settings
from .jobs import BenchConfig, available_methods, load_bench_scene, make_jobs, run_job
from .report import render_report, write_figure
from .tables import compute_stats, results_csv, summarise, table_3_2_csv

WHAT = "a planning benchmark"


def run_planning_bench(out_dir, quick: bool = False, backend: str = "process", scheduler: str | None = None,
                       progress=None, workers: int | None = None, **overrides) -> dict:
    """Run (or resume) the planning benchmark into ``out_dir``; returns the summary dict.

    ``progress``: a callable ``progress(iterable, total=, desc=)`` (a tqdm bar) or None.
    ``overrides``: BenchConfig fields (``queries``, ``max_entries``, ``ompl_budget_s``,
    ``methods``, ``scene``, ``query_list``, ``seed``, ``ksv_repetitions``) for tests and studies.
    """
    check_backend(backend, scheduler)
    config = BenchConfig.make(quick, **overrides)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise BadInputError(f"--out {out} exists and is not a folder")
    settings = config.to_json()
    check_settings(out, settings, WHAT)  # before the (slow) scene
    scene = load_bench_scene(config.scene)
    queries = [dict(q) for q in config.query_list] if config.query_list is not None else mni_queries()
    queries = queries[: config.queries]
    jobs, entries = make_jobs(config, scene, queries)
    claim_settings(out, settings, WHAT)
    log = RunLog(out / "jobs.jsonl")
    done = {r["key"]: r for r in log.read()}
    todo = [j for j in jobs if j["key"] not in done]
    t0 = time.perf_counter()
    stream = run_jobs(run_job, todo, backend=backend, workers=workers, scheduler=scheduler)
    if progress is not None:
        stream = progress(stream, total=len(todo), desc="bench planning")
    for _, record in stream:
        log.append([record])
        done[record["key"]] = record
    wall = time.perf_counter() - t0
    records = [done[j["key"]] for j in jobs]
    timing = _wall_times(out, wall, len(todo), len(jobs))
    return write_outputs(out, config, queries, entries, records, timing)


def _wall_times(out: Path, wall: float, ran: int, total: int) -> dict:
    """Wall time of this invocation and the sum over invocations (a resumed run adds up)."""
    path = out / "wall_times.json"
    history = json.loads(path.read_text()) if path.exists() else []
    history.append({"seconds": wall, "jobs_run": ran, "jobs_total": total})
    write_json(path, history)
    return {"this_run_s": wall, "all_runs_s": float(sum(h["seconds"] for h in history)),
            "invocations": len(history)}


def write_outputs(out: Path, config: BenchConfig, queries, entries, records, timing) -> dict:
    """Every output file from the job records (atomically); the summary."""
    methods = available_methods(config.methods)
    summary = summarise(records, methods)
    st = compute_stats(records, methods)
    st["wall_time"] = timing
    write_text(out / "results.csv", results_csv(records))
    write_json(out / "summary.json", summary)
    write_json(out / "stats.json", json_safe(st))
    write_text(out / "table_3_2.csv", table_3_2_csv(records))
    write_figure(out / "fig_3_7.png", records, methods)
    write_text(out / "report.md", render_report(config, queries, entries, summary, json_safe(st), records))
    return summary
