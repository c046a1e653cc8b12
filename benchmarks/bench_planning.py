"""Speed, memory and quality of the KSV planner on the built-in brain's demo queries.

    python benchmarks/bench_planning.py --out bench_out                 # 10 queries x 20 entry points, 2 workers
    python benchmarks/bench_planning.py --queries 3 --max-entries 5 --out quick
    python benchmarks/bench_planning.py --profile 2 --out prof           # cProfile of query 2's first entry points

Measures (issue 3, "Must show"):
- per entry point: raw-path search time (``timing_s.raw_paths``) and whole planning time
  (``timing_s.total``), medians and quartiles over all entry points;
- per entry area: wall time of ``plan_entry_area`` with ``--workers`` processes;
- failure rate FR (per area: entry points without a feasible path / all; median over
  areas as the thesis, and pooled) and the medians of l_hat, d_min, d_bar, k_max, F_cost
  beside the thesis's KSV medians (Fig. 3.7);
- peak memory (max RSS) of a 20-point plan: this process and its worker processes.

Writes ``OUT/results.json`` (every entry point), ``OUT/summary.json`` and prints a
Markdown summary. Timings depend on the machine's load: the note prints the load average.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import resource
import sys
import time
from pathlib import Path

import numpy as np

THESIS_KSV = {"normalized_length_pct": 1.19, "d_min_mm": 0.19, "d_mean_mm": 9.1, "k_max_per_mm": 6e-4,
              "cost": 0.017, "failure_rate": 0.052, "raw_path_s": 4.28, "total_s": 45.25}
METRICS = ("normalized_length_pct", "d_min_mm", "d_mean_mm", "k_max_per_mm", "cost")


def run(args) -> int:
    from needlenav.planning.pipeline import plan_entry_area
    from needlenav.scene.mni import load_mni_scene, mni_queries

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t = time.perf_counter()
    scene = load_mni_scene()
    t_scene = time.perf_counter() - t
    queries = mni_queries()[: args.queries]
    rows, areas = [], []
    for q in queries:
        t0 = time.perf_counter()
        plan = plan_entry_area(scene, q["entry"], q["target"], entry_radius_mm=q["entry_radius_mm"],
                               max_entries=args.max_entries, seed=args.seed, workers=args.workers)
        wall = time.perf_counter() - t0
        n = len(plan.candidates) + len(plan.failures)
        areas.append({"query": q["name"], "entry_points": n, "failures": len(plan.failures),
                      "failure_rate": len(plan.failures) / n, "wall_s": wall})
        for c in plan.candidates:
            rows.append({"query": q["name"], "entry_index": c.entry_index, "success": True, **c.metrics,
                         "seconds_raw_paths": c.timing_s.get("raw_paths"), "seconds_total": c.timing_s.get("total"),
                         "cpu_raw_paths": c.timing_s.get("cpu_raw_paths"), "cpu_total": c.timing_s.get("cpu_total"),
                         "attempt": c.info.get("attempt")})
        for f in plan.failures:
            rows.append({"query": q["name"], "entry_index": f.entry_index, "success": False, "reason": f.reason,
                         "seconds_raw_paths": f.timing_s.get("raw_paths"), "seconds_total": f.timing_s.get("total")})
        print(f"{q['name']}: {n - len(plan.failures)}/{n} feasible, {wall:.1f} s", file=sys.stderr, flush=True)
    ok = [r for r in rows if r["success"]]
    med = {m: float(np.median([r[m] for r in ok])) if ok else None for m in METRICS}
    q25 = {m: float(np.percentile([r[m] for r in ok], 25)) if ok else None for m in METRICS}
    q75 = {m: float(np.percentile([r[m] for r in ok], 75)) if ok else None for m in METRICS}
    tot = [r["seconds_total"] for r in rows if r["seconds_total"] is not None]
    raw = [r["seconds_raw_paths"] for r in rows if r.get("seconds_raw_paths") is not None]
    cpu = [r["cpu_total"] for r in rows if r.get("cpu_total") is not None]
    cpu_raw = [r["cpu_raw_paths"] for r in rows if r.get("cpu_raw_paths") is not None]
    self_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    child_rss = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
    summary = {
        "queries": len(queries), "max_entries": args.max_entries, "workers": args.workers, "seed": args.seed,
        "median": med, "q25": q25, "q75": q75,
        "failure_rate": float(np.median([a["failure_rate"] for a in areas])),
        "failure_rate_pooled": sum(a["failures"] for a in areas) / sum(a["entry_points"] for a in areas),
        "seconds_per_entry_point": {"raw_paths_median": float(np.median(raw)) if raw else None,
                                    "raw_paths_q25": float(np.percentile(raw, 25)) if raw else None,
                                    "raw_paths_q75": float(np.percentile(raw, 75)) if raw else None,
                                    "total_median": float(np.median(tot)), "total_q25": float(np.percentile(tot, 25)),
                                    "total_q75": float(np.percentile(tot, 75)), "total_max": float(np.max(tot)),
                                    "cpu_total_median": float(np.median(cpu)) if cpu else None,
                                    "cpu_raw_paths_median": float(np.median(cpu_raw)) if cpu_raw else None,
                                    "cpu_total_sum": float(np.sum(cpu)) if cpu else None},
        "seconds_per_area": {"median": float(np.median([a["wall_s"] for a in areas])),
                             "max": float(np.max([a["wall_s"] for a in areas]))},
        "seconds_scene_load": t_scene,
        "peak_rss_mb": {"main": self_rss, "largest_worker": child_rss},
        "load_average": os.getloadavg(), "areas": areas, "fallbacks": sum(1 for r in ok if r["attempt"] != "ksv"),
        "thesis_ksv": THESIS_KSV,
    }
    (out / "results.json").write_text(json.dumps(rows, indent=1))
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    print(markdown(summary))
    return 0


def markdown(s: dict) -> str:
    m, t = s["median"], s["thesis_ksv"]
    lines = ["| metric (median) | ours | thesis KSV |", "|---|---|---|"]
    names = {"normalized_length_pct": "l_hat (%)", "d_min_mm": "d_min (mm)", "d_mean_mm": "d_bar (mm)",
             "k_max_per_mm": "k_max (mm^-1)", "cost": "F_cost (ours: a=0.3, b=1, c=0.1)"}
    for k, label in names.items():
        lines.append(f"| {label} | {m[k]:.4g} | {t[k]:.4g} |")
    lines.append(f"| FR (median over areas) | {100 * s['failure_rate']:.1f} % | {100 * t['failure_rate']:.1f} % |")
    lines.append(f"| FR (pooled) | {100 * s['failure_rate_pooled']:.1f} % | - |")
    sp = s["seconds_per_entry_point"]
    lines.append(f"| raw paths per entry point (s) | {sp['raw_paths_median']:.2f} | {t['raw_path_s']} |")
    lines.append(f"| whole planning per entry point (s) | {sp['total_median']:.2f} "
                 f"(q25 {sp['total_q25']:.2f}, q75 {sp['total_q75']:.2f}, max {sp['total_max']:.1f}) | {t['total_s']} |")
    lines.append(f"| CPU seconds per successful entry point | total {sp['cpu_total_median']:.2f}, raw paths "
                 f"{sp['cpu_raw_paths_median']:.2f} | - |")
    lines.append(f"| entry area, {s['workers']} workers (s) | median {s['seconds_per_area']['median']:.1f}, "
                 f"max {s['seconds_per_area']['max']:.1f} | - |")
    lines.append(f"| peak RSS (MB) | main {s['peak_rss_mb']['main']:.0f}, worker {s['peak_rss_mb']['largest_worker']:.0f} | - |")
    lines.append(f"\nload average during the run: {', '.join(f'{v:.1f}' for v in s['load_average'])} "
                 f"(2 cores); {s['fallbacks']} candidates needed a fallback attempt")
    return "\n".join(lines)


def profile(args) -> int:
    from needlenav.planning.planners.ksv import KSVPlanner
    from needlenav.planning.problem import NeedleSpec, PlanningProblem
    from needlenav.scene.entry import entry_points
    from needlenav.scene.mni import load_mni_scene, mni_queries

    scene = load_mni_scene()
    q = mni_queries()[args.profile]
    eps = entry_points(scene, q["entry"], q["entry_radius_mm"], args.max_entries, 1.25, rng=args.seed)
    planner = KSVPlanner()
    warm = PlanningProblem(scene, eps[0], np.asarray(q["target"], float), NeedleSpec())
    planner.plan(warm, 0)  # compile / load the numba kernels outside the profile
    prof = cProfile.Profile()
    prof.enable()
    for i, ep in enumerate(eps):
        try:
            planner.plan(PlanningProblem(scene, ep, np.asarray(q["target"], float), NeedleSpec()), i)
        except Exception as exc:  # a failure is part of the profile too
            print(f"entry {i}: {exc}", file=sys.stderr)
    prof.disable()
    Path(args.out).mkdir(parents=True, exist_ok=True)
    prof.dump_stats(str(Path(args.out) / "planning.prof"))
    pstats.Stats(prof).sort_stats("cumulative").print_stats(25)
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--queries", type=int, default=10)
    ap.add_argument("--max-entries", type=int, default=20)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--profile", type=int, default=None, metavar="QUERY", help="cProfile the entry points of one query")
    args = ap.parse_args(argv)
    return profile(args) if args.profile is not None else run(args)


if __name__ == "__main__":
    sys.exit(main())
