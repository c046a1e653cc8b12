"""The loop bench's insertions steered by the rear-frame law instead of the receding horizon.

    python benchmarks/bench_loop_law.py --plans DIR/plans --out DIR2 [--strategies ...] [--workers 2]

The same jobs as ``needlenav bench loop`` (:func:`needlenav.bench.loop.make_jobs`: the demo
paths in ``--plans`` — a full bench's ``plans/`` folder —, 3 seeds, 3 presets, the same
insertion seeds), run by the bench's own :func:`~needlenav.bench.loop.run_job` with ``law``
set (``run_insertion(horizon=None)``):
the law of :mod:`needlenav.loop.controller` steers. For judging each estimator with the
controller that suits it best (the geometric pose does better with the law). ``replan``
is not offered: its policy reads the horizon's prediction. Writes ``DIR2/results.csv`` (the
bench's columns) and ``DIR2/report.md``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from needlenav.bench.loop import COLUMNS, LoopBenchConfig, make_jobs, run_job
from needlenav.io.atomic import write_csv, write_text
from needlenav.jobs.runner import run_jobs


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plans", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--strategies", default="feedback-no-roll,feedback-geometric,feedback")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    strategies = tuple(args.strategies.split(","))
    if "replan" in strategies:
        print("replan reads the horizon's prediction: not with the law", file=sys.stderr)
        return 2
    from needlenav.io.plan_json import read_plan_json
    from needlenav.scene.mni import mni_queries

    config = LoopBenchConfig(strategies=strategies)
    names = [q["name"] for q in mni_queries()]
    paths = []
    for qi in config.queries:
        for ti, tilt in enumerate(config.tilts_deg):
            file = Path(args.plans) / f"{names[qi]}_tilt{tilt:g}.json"
            plan = read_plan_json(file)
            rec = {"query": names[qi], "qi": qi, "ti": ti, "tilt_deg": float(tilt), "plan_file": str(file),
                   "feasible": plan.feasible}
            if plan.feasible:
                rec.update(length_mm=plan.best.metrics["length_mm"], kmax=plan.best.metrics["k_max_per_mm"])
            paths.append(rec)
    jobs = [{**job, "law": True} for job in make_jobs(config, paths)]
    t0 = time.perf_counter()
    records = sorted((r for _, r in run_jobs(run_job, jobs, backend="process", workers=args.workers)),
                     key=lambda r: r["key"])
    wall = time.perf_counter() - t0
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "results.csv", COLUMNS, records)
    lines = ["| strategy | mismatch | n | target error median mm | p95 mm | max mm | > 1.5 mm | touching |",
             "|---|---|---|---|---|---|---|---|"]
    for s in strategies:
        for p in config.presets:
            rows = [r for r in records if r["strategy"] == s and r["mismatch"] == p]
            e = np.array([r["target_error_mm"] for r in rows])
            c = np.array([r["collided"] for r in rows], bool)
            lines.append(f"| {s} | {p} | {len(rows)} | {np.median(e):.2f} | {np.percentile(e, 95):.2f} | "
                         f"{e.max():.2f} | {int((e > 1.5).sum())} | {int(c.sum())} |")
    text = (f"# The loop bench steered by the rear-frame law (`horizon=None`)\n\n`python benchmarks/bench_loop_law.py "
            f"--plans {args.plans} --out {out}`: {len(records)} insertions, {wall:.0f} s on {args.workers} workers; "
            "the same paths, seeds and presets as `needlenav bench loop`.\n\n" + "\n".join(lines) + "\n")
    write_text(out / "report.md", text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
