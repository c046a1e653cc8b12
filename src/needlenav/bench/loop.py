"""`needlenav bench loop`: the closed loop (CONTRACTS §6) over strategies x mismatch x queries x seeds.

Paths. Each demo query of the built-in brain (:func:`needlenav.scene.mni.mni_queries`) is
planned once, inside the bench, as ``needlenav plan --entry-radius 0`` would
(:func:`needlenav.planning.pipeline.plan_entry_area`, ``ksv``, seed 0, one process) — its
best path is the ``tilt 0`` case. On the built-in brain most demo queries have a free
straight chord, which ``ksv`` then returns (k = 0): steering never starts, no torsion is
made, and every strategy is the same. So that the comparison is about steering, each
query also gets a ``tilt T`` case: the path planned from the same entry point with the
heading turned T degrees (12 by default) away from the chord, about the axis
chord x e_S (:func:`needlenav.planning.from_pose.plan_from_pose`, deterministic) — a curved path
to the same target, as an entry made through a fixed trajectory guide would need. A query
whose tilted plan fails is reported and left out. Plans are cached in ``DIR/plans/``.

Jobs: every strategy x mismatch preset x path x seed is one insertion
(:func:`needlenav.loop.insertion.run_insertion`, sigma 0.14 mm, 10 Hz). The insertion's seed is
``SeedSequence([seed, query#, tilt#, rep]).generate_state(1)[0]`` — the same for every strategy
and preset of a path and repetition, so strategies are compared on the same mismatch draw
and sensor noise (paired), and a function of what the job is, never of when or where it
runs: every backend and any number of workers give the same results (replan_ms and
seconds_run excepted).

Resumable (:mod:`needlenav.bench.runlog`): finished jobs go to ``DIR/jobs.jsonl``; a restart on
the same DIR runs the rest; another configuration on the same DIR is refused. Outputs
(CONTRACTS §5), written atomically at the end from all the jobs: ``results.csv`` (one row per
job: the §6 summary fields, nested ones flattened as ``replan_ms_median``,
``estimate_e_t_median_mm``, …), ``summary.json``
(``{STRATEGY: {MISMATCH: {"target_error_mm": {"median", "p95"}, "collision_rate",
"replans_median", "replan_ms": {"median", "p95"}}}}``), ``report.md`` (the table, the paired
differences between strategies, the plans) and ``fig_loop.png``.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from ..errors import BadInputError
from ..io.atomic import json_safe, write_csv, write_json, write_text
from ..jobs.runner import check_backend, run_jobs
from .runlog import RunLog, check_settings, claim_settings

WHAT = "a closed-loop benchmark"
STRATEGIES = ("open", "feedback-no-roll", "feedback-geometric", "feedback", "replan")
PRESETS = ("none", "nominal", "severe")
COLUMNS = ("strategy", "mismatch", "query", "tilt_deg", "seed", "target_error_mm", "max_deviation_mm",
           "min_true_surface_clearance_mm", "collided", "replans", "replans_ok", "replan_ms_median",
           "replan_ms_p95", "replan_ms_max", "estimate_e_t_median_mm", "estimate_roll_p95_deg", "stop_reason",
           "rows", "depth_mm", "path_length_mm", "path_kmax_per_mm", "seconds_run")


@dataclass(frozen=True)
class LoopBenchConfig:
    quick: bool = False
    queries: tuple = tuple(range(10))
    tilts_deg: tuple = (0.0, 12.0)
    seeds: int = 3
    strategies: tuple = STRATEGIES
    presets: tuple = PRESETS
    sigma_mm: float = 0.14
    rate_hz: float = 10.0
    seed: int = 0

    @classmethod
    def make(cls, quick: bool, **overrides) -> "LoopBenchConfig":
        base = cls(quick=True, queries=(0, 2), seeds=1) if quick else cls()
        return replace(base, **overrides)

    def to_json(self) -> dict:
        return json.loads(json.dumps(asdict(self)))


# ------------------------------------------------------------------ plans (parent process)


def _tilted(chord: np.ndarray, deg: float) -> np.ndarray:
    u = chord / np.linalg.norm(chord)
    axis = np.cross(u, [0.0, 0.0, 1.0])
    if np.linalg.norm(axis) < 1e-6:
        axis = np.cross(u, [0.0, 1.0, 0.0])
    axis /= np.linalg.norm(axis)
    a = math.radians(deg)
    return math.cos(a) * u + math.sin(a) * np.cross(axis, u)   # Rodrigues, axis perpendicular to u


def make_plans(out: Path, scene, config: LoopBenchConfig, progress=None,
               queries: list[dict] | None = None) -> list[dict]:
    """Plan (or read from ``DIR/plans/``) every query x tilt; the list of path records.
    ``queries``: ``[{"name", "entry", "target"}]`` (default: the demo queries of the built-in
    brain, :func:`needlenav.scene.mni.mni_queries`), indexed by ``config.queries``."""
    from ..io.plan_json import read_plan_json, write_plan_json
    from ..planning.from_pose import plan_from_pose
    from ..planning.pipeline import plan_entry_area
    from ..scene.entry import entry_points
    from ..scene.mni import mni_queries

    queries = mni_queries() if queries is None else queries
    folder = out / "plans"
    folder.mkdir(parents=True, exist_ok=True)
    items = [(qi, ti) for qi in config.queries for ti in range(len(config.tilts_deg))]
    it = items if progress is None else progress(items, total=len(items), desc="bench loop: plans")
    paths = []
    for qi, ti in it:
        q = queries[qi]
        tilt = float(config.tilts_deg[ti])
        file = folder / f"{q['name']}_tilt{tilt:g}.json"
        if not file.exists():
            if tilt == 0.0:
                plan = plan_entry_area(scene, q["entry"], q["target"], entry_radius_mm=0.0, max_entries=1,
                                       seed=config.seed, workers=1)
            else:
                ep = entry_points(scene, np.asarray(q["entry"], float), 0.0, 1, 1.25, rng=config.seed)[0]  # snapped
                h = _tilted(np.asarray(q["target"], float) - ep, tilt)
                plan = plan_from_pose(scene, ep, h, q["target"], seed=config.seed)
            write_plan_json(file, plan)
        plan = read_plan_json(file)
        rec = {"query": q["name"], "qi": qi, "ti": ti, "tilt_deg": tilt, "plan_file": str(file),
               "feasible": plan.feasible}
        if plan.feasible:
            rec.update(length_mm=plan.best.metrics["length_mm"], kmax=plan.best.metrics["k_max_per_mm"])
        else:
            rec["reason"] = "; ".join(f.reason for f in plan.failures)
        paths.append(rec)
    return paths


def make_jobs(config: LoopBenchConfig, paths: list[dict]) -> list[dict]:
    jobs = []
    for p in paths:
        if not p["feasible"]:
            continue
        for rep in range(config.seeds):
            seed = int(np.random.SeedSequence([config.seed, p["qi"], p["ti"], rep]).generate_state(1)[0])
            for preset in config.presets:
                for strat in config.strategies:
                    jobs.append({"key": f"{strat}|{preset}|{p['query']}|{p['tilt_deg']:g}|{rep}", "strategy": strat,
                                 "mismatch": preset, "query": p["query"], "tilt_deg": p["tilt_deg"], "rep": rep,
                                 "seed": seed, "plan_file": p["plan_file"], "sigma_mm": config.sigma_mm,
                                 "rate_hz": config.rate_hz, "path_length_mm": p["length_mm"],
                                 "path_kmax_per_mm": p["kmax"]})
    return jobs


# ------------------------------------------------------------------ one job (a worker)

_SCENE: dict = {}


def run_job(job: dict) -> dict:
    """One insertion; its results.csv row (a plain dict). ``job["law"]`` true: steered by the
    rear-frame law instead of the receding horizon (``run_insertion(horizon=None)``)."""
    from ..io.plan_json import read_plan_json
    from ..loop.insertion import run_insertion
    from ..loop.predictive import HorizonSettings
    from ..scene.loading import load_scene

    if "mni" not in _SCENE:
        _SCENE["mni"] = load_scene(builtin="mni")
    plan = read_plan_json(job["plan_file"])
    t0 = time.perf_counter()
    res = run_insertion(plan, _SCENE["mni"], job["strategy"], job["mismatch"], job["sigma_mm"], job["rate_hz"],
                        job["seed"], horizon=None if job.get("law") else HorizonSettings())
    s = res.summary
    row = {k: job[k] for k in ("key", "strategy", "mismatch", "query", "tilt_deg", "seed", "path_length_mm",
                               "path_kmax_per_mm")}
    row["seed"] = int(job["seed"])
    row.update({k: s[k] for k in ("target_error_mm", "max_deviation_mm", "min_true_surface_clearance_mm", "collided",
                                  "replans", "replans_ok", "stop_reason", "rows", "depth_mm")})
    for k in ("median", "p95", "max"):
        row[f"replan_ms_{k}"] = s["replan_ms"][k]
    row["estimate_e_t_median_mm"] = s["estimate"]["e_t_median_mm"]
    row["estimate_roll_p95_deg"] = s["estimate"]["roll_p95_deg"]
    row["seconds_run"] = time.perf_counter() - t0
    return json_safe(row)


# ------------------------------------------------------------------ summary and report


def _q(values, p):
    v = np.asarray([x for x in values if x is not None], float)
    return float(np.percentile(v, p)) if len(v) else None


def summarise(records: list[dict], config: LoopBenchConfig) -> dict:
    out = {}
    for strat in config.strategies:
        out[strat] = {}
        for preset in config.presets:
            rows = [r for r in records if r["strategy"] == strat and r["mismatch"] == preset]
            ms = [m for r in rows for m in ([r["replan_ms_median"]] if r["replan_ms_median"] is not None else [])]
            out[strat][preset] = {
                "target_error_mm": {"median": _q([r["target_error_mm"] for r in rows], 50),
                                    "p95": _q([r["target_error_mm"] for r in rows], 95)},
                "collision_rate": float(np.mean([r["collided"] for r in rows])) if rows else None,
                "replans_median": _q([r["replans"] for r in rows], 50),
                "replan_ms": {"median": _q(ms, 50), "p95": _q(ms, 95)},
                "insertions": len(rows)}
    return out


def paired(records: list[dict], a: str, b: str, preset: str, metric: str = "target_error_mm") -> dict:
    """Median and share of (b - a) over the insertions both ran (same path, preset, seed)."""
    key = lambda r: (r["query"], r["tilt_deg"], r["seed"])  # noqa: E731
    ra = {key(r): r[metric] for r in records if r["strategy"] == a and r["mismatch"] == preset}
    rb = {key(r): r[metric] for r in records if r["strategy"] == b and r["mismatch"] == preset}
    d = np.array([rb[k] - ra[k] for k in ra if k in rb], float)
    if not len(d):
        return {"n": 0, "median": None, "a_better_share": None}
    return {"n": int(len(d)), "median": float(np.median(d)), "a_better_share": float(np.mean(d > 0))}


def _f(v, spec=".2f"):
    return "–" if v is None else format(v, spec)


def render_report(config, paths, summary, records, timing) -> str:
    lines = ["# Closed loop: plan, insert, track, estimate the full pose, steer, replan", "",
             "`needlenav bench loop` — CONTRACTS §6 insertions of the four-segment PBN "
             f"(k = 9.25e-4 mm⁻², |δ| ≤ 20 mm, σ = {config.sigma_mm:g} mm, {config.rate_hz:g} Hz, 1 mm/s) on the "
             f"built-in brain; {len(records)} insertions"
             + (" (--quick)" if config.quick else "") + f"; wall time {timing['all_runs_s']:.0f} s.", "",
             "## Target error, collisions, replans (per strategy × mismatch preset)", "",
             "| strategy | mismatch | n | target error median mm | p95 mm | collision rate | replans / insertion "
             "(median) | replan ms median | p95 |", "|---|---|---|---|---|---|---|---|---|"]
    for s in config.strategies:
        for p in config.presets:
            v = summary[s][p]
            lines.append(f"| {s} | {p} | {v['insertions']} | {_f(v['target_error_mm']['median'])} | "
                         f"{_f(v['target_error_mm']['p95'])} | {_f(v['collision_rate'], '.2f')} | "
                         f"{_f(v['replans_median'], '.1f')} | {_f(v['replan_ms']['median'], '.0f')} | "
                         f"{_f(v['replan_ms']['p95'], '.0f')} |")
    lines += ["", "## Paired differences (same path, preset and seed)", "",
              "Median of (other − feedback) target error, and the share of insertions where `feedback` is closer.",
              "", "| mismatch | vs | n | median difference mm | feedback better |", "|---|---|---|---|---|"]
    for p in config.presets:
        for other in ("feedback-no-roll", "feedback-geometric", "open", "replan"):
            if other in config.strategies and "feedback" in config.strategies:
                d = paired(records, "feedback", other, p)
                lines.append(f"| {p} | {other} | {d['n']} | {_f(d['median'])} | {_f(d['a_better_share'], '.0%')} |")
    lines += ["", "Only the curved paths (tilt > 0 or k_max > 0.001 mm⁻¹):", "",
              "| mismatch | vs | n | median difference mm | feedback better |", "|---|---|---|---|---|"]
    curved = [r for r in records if r["tilt_deg"] > 0 or (r["path_kmax_per_mm"] or 0) > 1e-3]
    for p in config.presets:
        for other in ("feedback-no-roll", "feedback-geometric", "open"):
            if other in config.strategies and "feedback" in config.strategies:
                d = paired(curved, "feedback", other, p)
                lines.append(f"| {p} | {other} | {d['n']} | {_f(d['median'])} | {_f(d['a_better_share'], '.0%')} |")
    lines += ["", "## Paths", "", "| query | tilt ° | planned | length mm | k_max mm⁻¹ |", "|---|---|---|---|---|"]
    for p in paths:
        lines.append(f"| {p['query']} | {p['tilt_deg']:g} | {'yes' if p['feasible'] else 'no: ' + p.get('reason', '')} "
                     f"| {_f(p.get('length_mm'), '.1f')} | {_f(p.get('kmax'), '.4f')} |")
    lines += ["", "![target error](fig_loop.png)", "",
              "Definitions: CONTRACTS §6 and docs/closed_loop.md. Target error: final true leading tip to the "
              "target; collision: the true track's exact surface clearance < 0 somewhere (every 0.1 mm); replan "
              "ms: measured wall time of each replan (the loop assumes a fixed 1 mm insertion latency).", ""]
    return "\n".join(lines)


def write_figure(path: Path, records, config) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..io.atomic import atomic_path

    fig, axes = plt.subplots(1, len(config.presets), figsize=(4.2 * len(config.presets), 3.8), sharey=True)
    axes = np.atleast_1d(axes)
    for ax, p in zip(axes, config.presets):
        data = [[r["target_error_mm"] for r in records if r["strategy"] == s and r["mismatch"] == p]
                for s in config.strategies]
        ax.boxplot([d if d else [np.nan] for d in data], showfliers=True)
        ax.set_xticks(range(1, len(config.strategies) + 1), config.strategies, rotation=35, ha="right", fontsize=8)
        ax.set_yscale("log")
        ax.set_title(f"mismatch {p}")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("target error (mm)")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)


def run_loop_bench(out_dir, quick: bool = False, backend: str = "process", scheduler: str | None = None,
                   progress=None, workers: int | None = None, **overrides) -> dict:
    """Run (or resume) the closed-loop benchmark into ``out_dir``; returns the summary dict."""
    from ..scene.loading import load_scene

    check_backend(backend, scheduler)
    config = LoopBenchConfig.make(quick, **overrides)
    unknown = [s for s in config.strategies if s not in STRATEGIES] + [p for p in config.presets if p not in PRESETS]
    if unknown:
        raise BadInputError(f"unknown strategy or preset: {', '.join(map(repr, unknown))}")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise BadInputError(f"--out {out} exists and is not a folder")
    settings = config.to_json()
    check_settings(out, settings, WHAT)
    claim_settings(out, settings, WHAT)
    t0 = time.perf_counter()
    scene = load_scene(builtin="mni")
    paths = make_plans(out, scene, config, progress)
    jobs = make_jobs(config, paths)
    log = RunLog(out / "jobs.jsonl")
    done = {r["key"]: r for r in log.read()}
    todo = [j for j in jobs if j["key"] not in done]
    stream = run_jobs(run_job, todo, backend=backend, workers=workers, scheduler=scheduler)
    if progress is not None:
        stream = progress(stream, total=len(todo), desc="bench loop")
    for _, record in stream:
        log.append([record])
        done[record["key"]] = record
    records = [done[j["key"]] for j in jobs]
    wall = time.perf_counter() - t0
    hist_path = out / "wall_times.json"
    history = json.loads(hist_path.read_text()) if hist_path.exists() else []
    history.append({"seconds": wall, "jobs_run": len(todo), "jobs_total": len(jobs)})
    write_json(hist_path, history)
    timing = {"this_run_s": wall, "all_runs_s": float(sum(h["seconds"] for h in history))}
    summary = summarise(records, config)
    write_csv(out / "results.csv", COLUMNS, records)
    write_json(out / "summary.json", json_safe(summary))
    write_figure(out / "fig_loop.png", records, config)
    write_text(out / "report.md", render_report(config, paths, summary, records, timing))
    return summary
