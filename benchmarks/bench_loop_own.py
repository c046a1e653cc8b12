"""The closed loop on plans of queries of our own (issue 15: not only the 10 demo queries).

    python benchmarks/bench_loop_own.py --out DIR [--count 15] [--seed 7] [--workers 2]

Queries: :func:`bench_planning_speed.own_queries` with ``--seed`` (a free target >= 2 mm
from every obstacle, >= 25 mm deep, off the midline; an entry on the free brain surface of
its hemisphere 45-85 mm away and above it) — drawn, not chosen, and never used to tune the
loop. Each is planned as ``needlenav bench loop`` plans the demo queries (tilt 0 and the
12 degree tilted pose plan, :func:`needlenav.bench.loop.make_plans`); every feasible path is
inserted with the nominal mismatch preset, one seed, by each strategy of ``--strategies``
(:func:`needlenav.bench.loop.run_job`: the same insertion as the bench). Writes
``DIR/results.csv`` (the bench's columns), ``DIR/summary.json`` and ``DIR/report.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from bench_planning_speed import own_queries  # noqa: E402

from needlenav.bench.loop import COLUMNS, LoopBenchConfig, make_jobs, make_plans, run_job, summarise  # noqa: E402
from needlenav.io.atomic import json_safe, write_csv, write_json, write_text  # noqa: E402
from needlenav.jobs.runner import run_jobs  # noqa: E402
from needlenav.scene.loading import load_scene  # noqa: E402


def table(records: list[dict], strategies) -> str:
    lines = ["| strategy | n | target error median mm | p95 mm | max mm | > 1.5 mm | touching |",
             "|---|---|---|---|---|---|---|"]
    for s in strategies:
        rows = [r for r in records if r["strategy"] == s]
        e = np.array([r["target_error_mm"] for r in rows])
        c = np.array([r["min_true_surface_clearance_mm"] for r in rows])
        lines.append(f"| {s} | {len(rows)} | {np.median(e):.2f} | {np.percentile(e, 95):.2f} | {e.max():.2f} | "
                     f"{int((e > 1.5).sum())} | {int((c < 0).sum())} |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--count", type=int, default=15)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--strategies", default="feedback-no-roll,feedback,replan")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    scene = load_scene(builtin="mni")
    queries = [{"name": f"own{i:02d}", "entry": e, "target": t}
               for i, (e, t) in enumerate(own_queries(scene, args.count, args.seed))]
    strategies = tuple(args.strategies.split(","))
    config = LoopBenchConfig(queries=tuple(range(len(queries))), seeds=1, strategies=strategies,
                             presets=("nominal",), seed=args.seed)
    paths = make_plans(out, scene, config, queries=queries)
    t_plans = time.perf_counter() - t0
    jobs = make_jobs(config, paths)
    records = [rec for _, rec in run_jobs(run_job, jobs, backend="process", workers=args.workers)]
    records.sort(key=lambda r: r["key"])
    wall = time.perf_counter() - t0
    write_csv(out / "results.csv", COLUMNS, records)
    write_json(out / "summary.json", json_safe(summarise(records, config)))
    feasible = [p for p in paths if p["feasible"]]
    text = (f"# The closed loop on queries of our own\n\n`python benchmarks/bench_loop_own.py --out {out.name} "
            f"--count {args.count} --seed {args.seed}`: {len(queries)} drawn queries x tilts 0/12 deg = "
            f"{len(paths)} plans, {len(feasible)} feasible; {len(records)} insertions (nominal mismatch, one seed "
            f"each); planning {t_plans:.0f} s, wall {wall:.0f} s on {args.workers} workers.\n\n"
            + table(records, strategies) + "\n\nQueries (entry -> target, RAS mm):\n\n"
            + "\n".join(f"* {q['name']}: {np.round(q['entry'], 1).tolist()} -> {np.round(q['target'], 1).tolist()}"
                        for q in queries)
            + "\n\nPlans without a feasible path: "
            + (", ".join(f"{p['query']} tilt {p['tilt_deg']:g}" for p in paths if not p["feasible"]) or "none")
            + "\n")
    write_text(out / "report.md", text)
    print(text)
    print(json.dumps({"wall_s": wall}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
