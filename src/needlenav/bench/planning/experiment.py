"""`needlenav bench planning`: the thesis's chapter-3 experiments on the built-in brain (§3.4.2).

Jobs (one planner run each, all independent, each with its own seed):

- ``grid``: every method × query × entry point (the Fig. 3.7 comparison). Entry points come
  from :func:`needlenav.scene.entry.entry_points` (at most 20 per entry area, 5 with
  ``--quick``; the first is the free point nearest the area's centre EP0).
- ``t32``: Table 3.2 — 5 repetitions of the KSV planner (seeds 0..4) on entry area 1's
  centre; A* is deterministic and its ``grid`` row for that point is the reference.
- ``first``: the KSV planner stopped at its first raw path (``max_solutions = 1``) on each
  area's centre: our time to the first curvature-feasible path, beside OMPL's.

Table 3.3 (raw-path time, KSV vs ellipsoidal, one trial per area centre) is read from the
``grid`` rows' ``seconds_raw_paths``.

Every job's path is verified (:func:`needlenav.planning.verify.verify_path`; curvature
only for curvature-bounded planners) before its metrics count: a path that fails
verification is a failure with the verifier's reason. Metrics: CONTRACTS §3
(:func:`needlenav.planning.metrics.path_metrics`).

Seeds: a job's seed is ``SeedSequence([seed, method#, query#, entry#, rep])`` — a function
of what the job is, never of when or where it runs — so every backend gives the same
results (timing columns and the OMPL planners excepted: wall-clock budgets).

Resumable: every finished job is appended (one JSON line, flushed and fsynced) to
``DIR/jobs.jsonl``; a restarted run on the same DIR skips the jobs already there (a torn
last line from a kill is ignored) and refuses a DIR whose ``DIR/bench_config.json`` holds
other settings. ``results.csv``, ``summary.json``, ``stats.json``, ``table_3_2.csv``,
``report.md`` and ``fig_3_7.png`` are written atomically at the end from all the jobs.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...errors import BadInputError, NoFeasiblePathError
from ...io.atomic import atomic_path, write_json, write_text
from ...jobs.runner import run_jobs
from .. import stats

METHODS = ("ksv", "ellipsoidal", "rg-rrt", "astar", "ompl-rrtstar", "ompl-bitstar",
           "ompl-informed-rrtstar", "ompl-vana")
OMPL_METHODS = tuple(m for m in METHODS if m.startswith("ompl-"))
METRIC_KEYS = ("length_mm", "normalized_length_pct", "d_min_mm", "d_mean_mm", "k_max_per_mm", "cost")
CSV_HEAD = ("method", "query", "entry_index", "entry_x", "entry_y", "entry_z", "success") + METRIC_KEYS

# Thesis values (Fig. 3.7 medians; Tables 3.2, 3.3).
THESIS_FIG_3_7 = {
    "ksv": {"normalized_length_pct": 1.19, "d_min_mm": 0.19, "d_mean_mm": 9.1, "k_max_per_mm": 6e-4,
            "cost": 0.017, "failure_rate": 0.052},
    "rg-rrt": {"normalized_length_pct": 2.92, "d_min_mm": 0.63, "d_mean_mm": 6.06, "k_max_per_mm": 0.01,
               "cost": 0.35, "failure_rate": 0.337},
    "ellipsoidal": {"normalized_length_pct": 2.35, "d_min_mm": 0.34, "d_mean_mm": 7.26, "k_max_per_mm": 6.2e-3,
                    "cost": 0.215, "failure_rate": 0.211},
}
THESIS_TABLE_3_2 = {  # A*, then KSV 25th / 50th / 75th percentiles
    "l_ratio": (1.017, (1.0005, 1.0015, 1.0029)),
    "d_min_mm": (1.04, (0.028, 0.25, 0.39)),
    "d_mean_mm": (4.89, (5.43, 5.94, 6.17)),
    "seconds": (126.0, (34.0226, 45.2476, 55.5795)),
}
THESIS_TABLE_3_3 = {"ellipsoidal": (89.58, 96.75, 107.95), "ksv": (4.19, 4.28, 5.29)}


@dataclass(frozen=True)
class BenchConfig:
    """What a run is; stored in DIR/bench_config.json so a resume cannot mix settings."""

    quick: bool = False
    queries: int = 10
    max_entries: int = 20
    ompl_budget_s: float = 2.0
    ksv_repetitions: int = 5
    seed: int = 0
    methods: tuple = METHODS
    scene: dict | None = None  # None: the built-in brain; else {"obstacles": path, "brain": path|None}
    query_list: tuple | None = None  # None: the built-in demo queries

    @classmethod
    def make(cls, quick: bool, **overrides) -> "BenchConfig":
        base = dict(queries=3, max_entries=5, ompl_budget_s=1.0) if quick else {}
        base.update(overrides)
        return cls(quick=quick, **base)

    def to_json(self) -> dict:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["methods"] = list(self.methods)
        d["query_list"] = list(self.query_list) if self.query_list is not None else None
        return d


# ---------------------------------------------------------------- jobs (run in workers)

_SCENES: dict = {}  # per-process cache of loaded scenes (read-only; never changes a result)


def _scene(spec: dict | None):
    key = json.dumps(spec, sort_keys=True)
    if key not in _SCENES:
        from ...scene.loading import load_scene

        _SCENES[key] = load_scene(builtin="mni") if spec is None else load_scene(
            obstacles=spec["obstacles"], brain=spec.get("brain"))
    return _SCENES[key]


def run_job(job: dict) -> dict:
    """Run one job (a plain dict, picklable); return its record (a plain dict)."""
    from ...planning.metrics import path_metrics
    from ...planning.problem import NeedleSpec, PlanningProblem, get_planner
    from ...planning.verify import verify_path

    scene = _scene(job["scene"])
    problem = PlanningProblem(scene, np.asarray(job["entry"], float), np.asarray(job["target"], float), NeedleSpec())
    options = dict(job.get("options") or {})
    if job["kind"] == "first":
        from ...planning.rrt_star import RRTStarParams

        options["rrt"] = RRTStarParams(max_solutions=1)
    planner = get_planner(job["method"], **options)
    rng = np.random.default_rng(np.random.SeedSequence(job["seed_key"]))
    record = {k: job[k] for k in ("key", "kind", "method", "query", "entry_index", "rep", "entry")}
    t0 = time.perf_counter()
    try:
        result = planner.plan(problem, rng)
    except NoFeasiblePathError as exc:
        seconds = {k: float(v) for k, v in getattr(exc, "timing_s", {}).items()}  # stage times, when told
        seconds["total"] = time.perf_counter() - t0
        record.update(success=False, reason=str(exc), metrics=None, seconds=seconds)
        return record
    wall = time.perf_counter() - t0
    seconds = {k: float(v) for k, v in result.timing_s.items() if v is not None}
    seconds["total"] = wall
    check = verify_path(problem, result.points, result.curve, check_curvature=planner.curvature_bounded)
    if not check.ok:
        record.update(success=False, reason=f"verification: {check.reason}", metrics=None, seconds=seconds)
        return record
    record.update(success=True, reason="", metrics=path_metrics(problem, result.points, result.curve),
                  seconds=seconds, info=_jsonable(result.info))
    return record


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return obj if isinstance(obj, (str, int, float, bool, type(None))) else repr(obj)


# ---------------------------------------------------------------- job list (parent)


def available_methods(methods) -> list[str]:
    """``methods`` without the OMPL ones when OMPL is not installed."""
    try:
        import ompl  # noqa: F401

        return list(methods)
    except ImportError:
        return [m for m in methods if m not in OMPL_METHODS]


def make_jobs(config: BenchConfig, scene, queries: list[dict]) -> tuple[list[dict], dict]:
    """All jobs of a run and the entry points per query (``{name: ndarray(N,3)}``)."""
    from ...planning.problem import NeedleSpec
    from ...scene.entry import entry_points

    needle = NeedleSpec()
    methods = available_methods(config.methods)
    jobs, entries = [], {}
    for qi, q in enumerate(queries):
        pts = entry_points(scene, np.asarray(q["entry"], float), q["entry_radius_mm"], config.max_entries,
                           needle.radius_mm, rng=config.seed)
        entries[q["name"]] = pts
        for mi, method in enumerate(methods):
            options = {"budget_s": config.ompl_budget_s} if method in OMPL_METHODS else {}
            for ei, ep in enumerate(pts):
                jobs.append(_job("grid", method, mi, q, qi, ei, ep, 0, config, options))
        if "ksv" in methods and not config.quick:
            jobs.append(_job("first", "ksv", METHODS.index("ksv"), q, qi, 0, pts[0], 0, config, {}))
            if qi == 0:
                for rep in range(config.ksv_repetitions):
                    jobs.append(_job("t32", "ksv", METHODS.index("ksv"), q, qi, 0, pts[0], rep + 1, config, {}))
    return jobs, entries


def _job(kind, method, mi, q, qi, ei, ep, rep, config, options) -> dict:
    return {"key": f"{kind}|{method}|{q['name']}|{ei}|{rep}", "kind": kind, "method": method,
            "query": q["name"], "entry_index": int(ei), "rep": int(rep),
            "entry": [float(v) for v in ep], "target": [float(v) for v in q["target"]],
            "scene": config.scene, "options": options,
            "seed_key": [int(config.seed), METHODS.index(method), int(qi), int(ei), int(rep),
                         {"grid": 0, "t32": 1, "first": 2}[kind]]}


# ---------------------------------------------------------------- resume log


def read_log(path: Path) -> dict[str, dict]:
    """Finished job records by key. A torn line (the one a killed run was writing) is dropped
    and the log rewritten without it, so that appending continues on a clean line."""
    done = {}
    if not path.exists():
        return done
    good, torn = [], False
    with open(path, encoding="utf-8") as fh:
        for line in fh:
            try:
                rec = json.loads(line)
                if not line.endswith("\n"):
                    raise ValueError("no newline: the write may not have finished")
            except ValueError:
                torn = True
                continue
            done[rec["key"]] = rec
            good.append(line)
    if torn:
        write_text(path, "".join(good))
    return done


def _append(fh, record: dict) -> None:
    fh.write(json.dumps(record, sort_keys=True) + "\n")
    fh.flush()
    os.fsync(fh.fileno())


# ---------------------------------------------------------------- run


def run_planning_bench(out_dir, quick: bool = False, backend: str = "process", scheduler: str | None = None,
                       progress=None, workers: int | None = None, **overrides) -> dict:
    """Run (or resume) the planning benchmark into ``out_dir``; returns the summary dict.

    ``progress``: a callable ``progress(iterable, total=, desc=)`` (a tqdm bar) or None.
    ``overrides``: BenchConfig fields (``queries``, ``max_entries``, ``ompl_budget_s``,
    ``methods``, ``scene``, ``query_list``, ``seed``, ``ksv_repetitions``) for tests and studies.
    """
    config = BenchConfig.make(quick, **overrides)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise BadInputError(f"--out {out} exists and is not a folder")
    cfg_path = out / "bench_config.json"
    stored = json.loads(cfg_path.read_text()) if cfg_path.exists() else None
    wanted = json.loads(json.dumps(config.to_json()))
    if stored is not None and stored != wanted:
        raise BadInputError(f"{out} holds a benchmark run with other settings ({cfg_path}); "
                            "use another --out or delete it")
    scene = _scene(config.scene)
    if config.query_list is not None:
        queries = [dict(q) for q in config.query_list]
    else:
        from ...scene.mni import mni_queries

        queries = mni_queries()
    queries = queries[: config.queries]
    jobs, entries = make_jobs(config, scene, queries)
    out.mkdir(parents=True, exist_ok=True)
    if stored is None:
        write_json(cfg_path, wanted)
    log_path = out / "jobs.jsonl"
    done = read_log(log_path)
    todo = [j for j in jobs if j["key"] not in done]
    t0 = time.perf_counter()
    with open(log_path, "a", encoding="utf-8") as fh:
        stream = run_jobs(run_job, todo, backend=backend, workers=workers, scheduler=scheduler)
        if progress is not None:
            stream = progress(stream, total=len(todo), desc="bench planning")
        for _job_, record in stream:
            _append(fh, record)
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


# ---------------------------------------------------------------- outputs


def _seconds_columns(records) -> list[str]:
    keys = set()
    for r in records:
        keys.update(r["seconds"].keys())
    ordered = ["total"] + sorted(k for k in keys if k != "total")
    return [f"seconds_{k}" for k in ordered]


def results_csv(records: list[dict]) -> str:
    grid = [r for r in records if r["kind"] == "grid"]
    sec_cols = _seconds_columns(grid)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(list(CSV_HEAD) + sec_cols)
    for r in grid:
        m = r["metrics"] or {}
        row = [r["method"], r["query"], r["entry_index"], *[f"{v:.6f}" for v in r["entry"]],
               "true" if r["success"] else "false"]
        row += [f"{m[k]:.6g}" if k in m else "" for k in METRIC_KEYS]
        row += [f"{r['seconds'][c[8:]]:.6g}" if c[8:] in r["seconds"] else "" for c in sec_cols]
        w.writerow(row)
    return buf.getvalue()


def summarise(records: list[dict], methods: list[str]) -> dict:
    """summary.json (CONTRACTS §5): per method medians, quartiles, FR (median over areas), pooled FR, seconds."""
    grid = [r for r in records if r["kind"] == "grid"]
    out = {}
    for m in methods:
        rows = [r for r in grid if r["method"] == m]
        ok = [r for r in rows if r["success"]]
        per_area = {}
        for r in rows:
            per_area.setdefault(r["query"], []).append(not r["success"])
        med, q25, q75 = {}, {}, {}
        for k in METRIC_KEYS:
            vals = np.array([r["metrics"][k] for r in ok], float)
            med[k] = float(np.median(vals)) if len(vals) else None
            q25[k] = float(np.percentile(vals, 25)) if len(vals) else None
            q75[k] = float(np.percentile(vals, 75)) if len(vals) else None
        stages = sorted({s for r in rows for s in r["seconds"]})
        secs = {s: float(np.median([r["seconds"][s] for r in rows if s in r["seconds"]])) for s in stages}
        out[m] = {"median": med, "q25": q25, "q75": q75,
                  "failure_rate": float(np.median([np.mean(v) for v in per_area.values()])) if per_area else None,
                  "failure_rate_pooled": float(np.mean([not r["success"] for r in rows])) if rows else None,
                  "seconds": secs}
    return out


def _values(records, method: str, key: str) -> dict:
    """{(query, entry_index): value} for successful grid rows of ``method``."""
    return {(r["query"], r["entry_index"]): r["metrics"][key] for r in records
            if r["kind"] == "grid" and r["method"] == method and r["success"]}


def _failure_by_area(records, method: str) -> dict:
    areas = {}
    for r in records:
        if r["kind"] == "grid" and r["method"] == method:
            areas.setdefault(r["query"], []).append(0.0 if r["success"] else 1.0)
    return {q: float(np.mean(v)) for q, v in areas.items()}


def compute_stats(records: list[dict], methods: list[str]) -> dict:
    """Friedman + post-hoc Wilcoxon (KSV vs each) per metric and for FR; A*, Table 3.2/3.3, time ratios."""
    bounded = [m for m in methods if m != "astar"]
    thesis_trio = [m for m in ("ksv", "ellipsoidal", "rg-rrt") if m in methods]
    res = {"metrics": {}}
    for key in METRIC_KEYS + ("failure_rate",):
        if key == "failure_rate":
            vals = {m: _failure_by_area(records, m) for m in bounded}
        else:
            vals = {m: _values(records, m, key) for m in bounded}
        entry = {}
        if len(thesis_trio) >= 3:
            entry["friedman_thesis_methods"] = stats.friedman(vals, thesis_trio).__dict__
        if len(bounded) >= 3:
            entry["friedman_all_curvature_bounded"] = stats.friedman(vals, bounded).__dict__
        if "ksv" in bounded:
            entry["wilcoxon_ksv_vs"] = [p.__dict__ for p in
                                        stats.posthoc_wilcoxon(vals, "ksv", [m for m in bounded if m != "ksv"])]
        res["metrics"][key] = entry
    res["astar_vs_ksv"] = _astar_vs_ksv(records)
    res["table_3_2"] = _table_3_2(records)
    res["table_3_3"] = _table_3_3(records)
    res["first_feasible"] = _first_feasible(records, methods)
    return res


def _astar_vs_ksv(records) -> dict:
    ks, st = _values(records, "ksv", "length_mm"), _values(records, "astar", "length_mm")
    common = sorted(set(ks) & set(st))
    ratio = np.array([ks[c] / st[c] for c in common])
    return {"n": len(common),
            "median_length_ratio_ksv_over_astar": float(np.median(ratio)) if len(ratio) else None,
            "q25": float(np.percentile(ratio, 25)) if len(ratio) else None,
            "q75": float(np.percentile(ratio, 75)) if len(ratio) else None,
            "share_within_1pct": float(np.mean(ratio <= 1.01)) if len(ratio) else None}


def _l_ratio(r) -> float:
    return 1.0 + r["metrics"]["normalized_length_pct"] / 100.0


def _table_3_2(records) -> dict | None:
    reps = [r for r in records if r["kind"] == "t32"]
    astar = [r for r in records if r["kind"] == "grid" and r["method"] == "astar" and r["entry_index"] == 0]
    if not reps:
        return None
    first_query = reps[0]["query"]
    astar = [r for r in astar if r["query"] == first_query]
    ok = [r for r in reps if r["success"]]

    def pct(vals):
        return [float(np.percentile(vals, q)) for q in (25, 50, 75)] if len(vals) else None

    out = {"query": first_query, "repetitions": len(reps), "succeeded": len(ok),
           "ksv": {"l_ratio": pct([_l_ratio(r) for r in ok]),
                   "d_min_mm": pct([r["metrics"]["d_min_mm"] for r in ok]),
                   "d_mean_mm": pct([r["metrics"]["d_mean_mm"] for r in ok]),
                   "seconds": pct([r["seconds"]["total"] for r in reps])},
           "astar": None}
    if astar and astar[0]["success"]:
        a = astar[0]
        out["astar"] = {"l_ratio": _l_ratio(a), "d_min_mm": a["metrics"]["d_min_mm"],
                        "d_mean_mm": a["metrics"]["d_mean_mm"], "seconds": a["seconds"]["total"]}
    return out


def _table_3_3(records) -> dict:
    def raw_times(method):
        return {r["query"]: r["seconds"].get("raw_paths") for r in records
                if r["kind"] == "grid" and r["method"] == method and r["entry_index"] == 0
                and r["seconds"].get("raw_paths") is not None}

    ks, el = raw_times("ksv"), raw_times("ellipsoidal")
    common = sorted(set(ks) & set(el))
    a, b = np.array([el[q] for q in common]), np.array([ks[q] for q in common])
    stat, p = stats.wilcoxon_pair(a, b) if len(common) >= 2 else (float("nan"), float("nan"))

    def pct(v):
        return [float(np.percentile(v, q)) for q in (25, 50, 75)] if len(v) else None

    return {"trials": len(common), "ellipsoidal": pct(a), "ksv": pct(b), "wilcoxon_p": p,
            "median_ratio_ellipsoidal_over_ksv": float(np.median(a / b)) if len(common) else None,
            "ratio_of_medians": float(np.median(a) / np.median(b)) if len(common) else None}


def _first_feasible(records, methods) -> dict:
    """Time to the first curvature-feasible path: ours (``first`` jobs, else KSV total) vs OMPL."""
    ours_first = {r["query"]: r["seconds"]["total"] for r in records if r["kind"] == "first" and r["success"]}
    source = "ksv stopped at its first raw path (max_solutions = 1)"
    if not ours_first:
        ours_first = {r["query"]: r["seconds"]["total"] for r in records
                      if r["kind"] == "grid" and r["method"] == "ksv" and r["entry_index"] == 0 and r["success"]}
        source = "ksv full planning time (upper bound: all raw paths optimised)"
    out = {"ours_source": source, "ours_median_s": float(np.median(list(ours_first.values()))) if ours_first else None,
           "per_method": {}}
    for m in methods:
        if m not in OMPL_METHODS:
            continue
        t = {r["query"]: r["seconds"].get("to_first_feasible") for r in records
             if r["kind"] == "grid" and r["method"] == m and r["entry_index"] == 0
             and r["seconds"].get("to_first_feasible") is not None}
        common = sorted(set(t) & set(ours_first))
        ratio = [t[q] / ours_first[q] for q in common]
        out["per_method"][m] = {"n": len(common), "median_s": float(np.median([t[q] for q in common])) if common else None,
                                "median_ratio_ompl_over_ours": float(np.median(ratio)) if ratio else None,
                                "reached_feasible": len(t)}
    return out


def write_outputs(out: Path, config: BenchConfig, queries, entries, records, timing) -> dict:
    methods = available_methods(config.methods)
    summary = summarise(records, methods)
    st = compute_stats(records, methods)
    st["wall_time"] = timing
    write_text(out / "results.csv", results_csv(records))
    write_json(out / "summary.json", summary)
    write_json(out / "stats.json", _clean(st))
    write_text(out / "table_3_2.csv", _table_3_2_csv(records))
    _figure(out / "fig_3_7.png", records, methods)
    write_text(out / "report.md", render_report(config, queries, entries, summary, _clean(st), records))
    return summary


def _clean(obj):
    """JSON-safe: NaN/inf -> None."""
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _table_3_2_csv(records) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["method", "repetition", "success"] + list(METRIC_KEYS) + ["seconds_total"])
    for r in records:
        is_astar_ref = r["kind"] == "grid" and r["method"] == "astar" and r["entry_index"] == 0
        if r["kind"] == "t32" or (is_astar_ref and any(x["kind"] == "t32" and x["query"] == r["query"] for x in records)):
            m = r["metrics"] or {}
            w.writerow([r["method"], r["rep"], "true" if r["success"] else "false"]
                       + [f"{m[k]:.6g}" if k in m else "" for k in METRIC_KEYS] + [f"{r['seconds']['total']:.6g}"])
    return buf.getvalue()


def _figure(path: Path, records, methods) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    bounded = [m for m in methods if m != "astar"]
    panels = [("k_max_per_mm", "a) k_max [mm⁻¹]"), ("d_min_mm", "b) d_min [mm]"), ("d_mean_mm", "c) d̄ [mm]"),
              ("normalized_length_pct", "d) l̂ [%]"), ("cost", "e) F_cost"), ("failure_rate", "f) FR per entry area")]
    fig, axes = plt.subplots(2, 3, figsize=(15, 8))
    for ax, (key, title) in zip(axes.ravel(), panels):
        if key == "failure_rate":
            data = [list(_failure_by_area(records, m).values()) for m in bounded]
        else:
            data = [list(_values(records, m, key).values()) for m in bounded]
        shown = [d if len(d) else [np.nan] for d in data]
        ax.boxplot(shown, showfliers=True)
        ax.set_xticks(range(1, len(bounded) + 1), bounded, rotation=35, ha="right", fontsize=8)
        ax.set_title(title)
        ax.grid(alpha=0.3)
    fig.suptitle("Fig. 3.7 reproduction: curvature-bounded planners on the built-in brain (successful paths)")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)


# ---------------------------------------------------------------- report.md


def _f(v, digits=3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, (int, np.integer)):
        return str(v)
    av = abs(v)
    if av != 0 and (av < 1e-2 or av >= 1e4):
        return f"{v:.2e}"
    return f"{v:.{digits}g}" if av < 1 else f"{v:.{digits}f}".rstrip("0").rstrip(".") if av < 100 else f"{v:.1f}"


def _p(v) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    return f"{v:.1e}" if v < 1e-3 else f"{v:.3f}"


LABELS = {"normalized_length_pct": "l̂ [%]", "d_min_mm": "d_min [mm]", "d_mean_mm": "d̄ [mm]",
          "k_max_per_mm": "k_max [mm⁻¹]", "cost": "F_cost", "failure_rate": "FR", "length_mm": "length [mm]"}
FIG_KEYS = ("k_max_per_mm", "d_min_mm", "d_mean_mm", "normalized_length_pct", "cost")


def render_report(config, queries, entries, summary, st, records) -> str:
    methods = list(summary)
    bounded = [m for m in methods if m != "astar"]
    wall = st.get("wall_time", {})
    n_entries = {q: len(v) for q, v in entries.items()}
    L = []
    L.append("# Planning benchmark — thesis chapter 3 reproduced on the built-in brain\n")
    kind = "`--quick`" if config.quick else ("full" if config.max_entries >= 20 else
                                             f"medium (`--max-entries {config.max_entries} "
                                             f"--ompl-budget {config.ompl_budget_s:g}`)")
    L.append(f"Run: {kind}; {len(queries)} entry areas × up to {config.max_entries} "
             f"entry points ({sum(n_entries.values())} points: " + ", ".join(f"{q} {n}" for q, n in n_entries.items())
             + f"); seed {config.seed}; OMPL budget {config.ompl_budget_s:g} s per entry point; needle k_max 0.014 mm⁻¹, "
             "diameter 2.5 mm.")
    L.append(f"Wall time: {_f(wall.get('all_runs_s'))} s over {wall.get('invocations', 1)} invocation(s) "
             f"(this invocation {_f(wall.get('this_run_s'))} s), {os.cpu_count()} cores.\n")
    L.append("Every path is verified (CONTRACTS §2: surface clearance ≥ 0 every 0.1 mm, curvature ≤ k_max for "
             "curvature-bounded planners) before its metrics count; metrics are medians over successful entry points "
             "[25th–75th percentile]. FR = median over entry areas of the share of entry points without a verified path "
             "(the thesis's FR); pooled = share over all points. F_cost uses our weights (a = 0.3 mm, b = 1, c = 0.1, "
             "planning/cost.py): it ranks methods within this run; the thesis's F_cost values are context, not a target.\n")
    L.append("## Fig. 3.7 — comparison of the curvature-bounded planners (and A* for reference)\n")
    head = "| method | ok / points | FR | FR pooled | " + " | ".join(LABELS[k] for k in FIG_KEYS) + " |"
    L.append(head)
    L.append("|" + "---|" * (4 + len(FIG_KEYS)))
    for m in methods:
        s = summary[m]
        rows = [r for r in records if r["kind"] == "grid" and r["method"] == m]
        ok = sum(r["success"] for r in rows)
        cells = []
        for k in FIG_KEYS:
            med, a, b = s["median"][k], s["q25"][k], s["q75"][k]
            cells.append(f"{_f(med)} [{_f(a)}–{_f(b)}]" if med is not None else "–")
        fr = _f(100 * s["failure_rate"]) + " %" if s["failure_rate"] is not None else "–"
        frp = _f(100 * s["failure_rate_pooled"]) + " %" if s["failure_rate_pooled"] is not None else "–"
        note = " (not judged on curvature; no FR comparison)" if m == "astar" else ""
        L.append(f"| **{m}**{note} | {ok} / {len(rows)} | {fr} | {frp} | " + " | ".join(cells) + " |")
        if m in THESIS_FIG_3_7:
            t = THESIS_FIG_3_7[m]
            L.append(f"| {m} — thesis | | {_f(100 * t['failure_rate'])} % | | "
                     + " | ".join(_f(t[k]) for k in FIG_KEYS) + " |")
    L.append("")
    L.append("![Fig. 3.7 box plots](fig_3_7.png)\n")
    L.append("### Statistics (thesis: Friedman p < 0.05, then Wilcoxon matched pairs, Bonferroni)\n")
    L.append("Friedman over the thesis's three methods (KSV, ellipsoidal, RG-RRT) and over all curvature-bounded "
             "methods, on the entry points where every method in the test has a path (FR: on entry areas); post-hoc "
             "two-sided Wilcoxon KSV vs each method on the points both solved, p × (number of comparisons).\n")
    others = [m for m in bounded if m != "ksv"]
    L.append("| metric | Friedman (thesis 3) p [n] | Friedman (all) p [n] | " + " | ".join(f"KSV vs {o}: p_bonf [n]" for o in others) + " |")
    L.append("|" + "---|" * (3 + len(others)))
    for key in FIG_KEYS + ("failure_rate",):
        e = st["metrics"].get(key, {})
        ft, fa = e.get("friedman_thesis_methods"), e.get("friedman_all_curvature_bounded")
        cells = [f"{_p(ft['p'])} [{ft['n']}]" if ft else "–", f"{_p(fa['p'])} [{fa['n']}]" if fa else "–"]
        for o in others:
            pr = next((x for x in e.get("wilcoxon_ksv_vs", []) if x["other"] == o), None)
            cells.append(f"{_p(pr['p_bonferroni'])} [{pr['n']}]" if pr else "–")
        L.append(f"| {LABELS[key]} | " + " | ".join(cells) + " |")
    L.append("")
    L.append("### Does KSV beat every curvature-bounded baseline on F_cost and FR (p < 0.05)?\n")
    for o in others:
        verdicts = []
        for key in ("cost", "failure_rate"):
            pr = next((x for x in st["metrics"][key].get("wilcoxon_ksv_vs", []) if x["other"] == o), None)
            if pr is None or pr["n"] < 2 or pr["p_bonferroni"] is None:
                verdicts.append(f"{LABELS[key]}: not testable (n = {pr['n'] if pr else 0})")
                continue
            better = pr["median_reference"] < pr["median_other"]
            sig = pr["p_bonferroni"] < 0.05
            word = "yes" if better and sig else ("lower but not significant" if better else "no")
            verdicts.append(f"{LABELS[key]}: {word} (KSV {_f(pr['median_reference'])} vs {_f(pr['median_other'])}, "
                            f"p_bonf {_p(pr['p_bonferroni'])}, n = {pr['n']})")
        L.append(f"- **{o}** — " + "; ".join(verdicts))
    L.append("")
    a = st["astar_vs_ksv"]
    L.append("## KSV vs A* length (all entry points both solved)\n")
    L.append(f"Median length ratio KSV / A* = {_f(a['median_length_ratio_ksv_over_astar'], 4)} "
             f"[{_f(a['q25'], 4)}–{_f(a['q75'], 4)}], n = {a['n']}; share of points with KSV within 1 % of A*: "
             f"{_f(100 * a['share_within_1pct']) if a['share_within_1pct'] is not None else '–'} %. A* keeps the margin "
             "d_min ≥ needle radius (thesis: nominal catheter thickness), so it detours more than a path allowed to "
             "graze at d_min ≥ 0.\n")
    L.append("## Table 3.2 — A* vs 5 KSV repetitions on entry area 1's centre\n")
    t = st.get("table_3_2")
    if not t:
        L.append("Left to the full run (`--quick`).\n")
    else:
        L.append(f"Entry area {t['query']}, centre entry point; KSV succeeded {t['succeeded']} / {t['repetitions']}.\n")
        L.append("| | A* (ours) | A* (thesis) | KSV 25th / 50th / 75th (ours) | KSV 25th / 50th / 75th (thesis) |")
        L.append("|---|---|---|---|---|")
        for key, label in (("l_ratio", "l / l_min"), ("d_min_mm", "d_min [mm]"), ("d_mean_mm", "d̄ [mm]"),
                           ("seconds", "comp. time [s]")):
            ours_a = _f(t["astar"][key], 4) if t["astar"] else "–"
            th_a, th_k = THESIS_TABLE_3_2[key]
            ours_k = " / ".join(_f(v, 4) for v in t["ksv"][key]) if t["ksv"][key] else "–"
            L.append(f"| {label} | {ours_a} | {_f(th_a, 4)} | {ours_k} | {' / '.join(_f(v, 4) for v in th_k)} |")
        L.append("")
    L.append("## Table 3.3 — raw-path search time, ellipsoidal vs KSV (one trial per entry area centre)\n")
    t3 = st["table_3_3"]
    if not t3["trials"]:
        L.append("No matched trials.\n")
    else:
        L.append(f"{t3['trials']} trials{' (quick run: fewer than the thesis’s 10)' if t3['trials'] < 10 else ''}; "
                 f"Wilcoxon p = {_p(t3['wilcoxon_p'])}.\n")
        L.append("| | 25th | median | 75th | thesis 25th / median / 75th |")
        L.append("|---|---|---|---|---|")
        for m in ("ellipsoidal", "ksv"):
            v = t3[m]
            L.append(f"| {m} [s] | {_f(v[0])} | {_f(v[1])} | {_f(v[2])} | {' / '.join(_f(x) for x in THESIS_TABLE_3_3[m])} |")
        L.append("")
        L.append(f"Raw-path time ratio ellipsoidal / KSV: median of per-trial ratios {_f(t3['median_ratio_ellipsoidal_over_ksv'])}×, "
                 f"ratio of medians {_f(t3['ratio_of_medians'])}× (thesis: 96.75 / 4.28 ≈ 22.6×).\n")
    ff = st["first_feasible"]
    L.append("## Time to the first curvature-feasible path: OMPL vs ours (entry area centres)\n")
    L.append(f"Ours: {ff['ours_source']}, median {_f(ff['ours_median_s'])} s. OMPL ℝ³ planners: time to OMPL's first "
             "solution + our EOP on it (only when that yields a verified path); OMPL Vana: its first solution.\n")
    L.append("| method | reached / centres | median time [s] | median ratio OMPL / ours |")
    L.append("|---|---|---|---|")
    for m, v in ff["per_method"].items():
        L.append(f"| {m} | {v['reached_feasible']} / {len(queries)} | {_f(v['median_s'])} | {_f(v['median_ratio_ompl_over_ours'])} |")
    L.append("")
    by_point = {}
    for r in records:
        if r["kind"] == "grid":
            by_point.setdefault((r["query"], r["entry_index"]), {})[r["method"]] = r["success"]
    ksv_missed = {k: [m for m, ok in d.items() if ok and m not in ("ksv", "astar")]
                  for k, d in by_point.items() if d.get("ksv") is False}
    if ksv_missed:
        found = {k: v for k, v in ksv_missed.items() if v}
        L.append("## Entry points KSV failed on\n")
        L.append(f"KSV found no verified path at {len(ksv_missed)} entry points; a curvature-bounded baseline "
                 f"found and verified one at {len(found)} of them"
                 + (": " + "; ".join(f"{q} #{e} ({', '.join(ms)})" for (q, e), ms in sorted(found.items())) if found
                    else "") + ".\n")
    L.append("## Median seconds per stage and method\n")
    for m in methods:
        secs = summary[m]["seconds"]
        L.append(f"- {m}: " + ", ".join(f"{k} {_f(v)}" for k, v in secs.items()))
    L.append("")
    fails = {}
    for r in records:
        if r["kind"] == "grid" and not r["success"]:
            first = r["reason"].split(";")[0]  # the KSV planner lists every attempt: show the first
            generic = re.sub(r"\(.*?\)", "", re.sub(r"-?\d+(\.\d+)?", "N", first)).strip()
            key = (r["method"], generic[:110])
            fails[key] = fails.get(key, 0) + 1
    if fails:
        L.append("## Failure reasons (grid jobs; numbers replaced by N, first attempt's reason)\n")
        for (m, why), n in sorted(fails.items()):
            L.append(f"- {m} × {n}: {why}")
        L.append("")
    return "\n".join(L) + "\n"
