"""`needlenav bench planning|estimation`: re-run the thesis's experiments (CONTRACTS §5).

    needlenav bench planning   --out DIR [--quick] [--backend serial|process|dask] [--scheduler ADDRESS]
                               [--workers N] [--max-entries N] [--ompl-budget S]
    needlenav bench estimation --out DIR [--quick]
    needlenav bench replan     --out DIR [--quick]
    needlenav bench loop       --out DIR [--quick] [--backend serial|process|dask] [--scheduler ADDRESS]

Each write DIR/results.csv, DIR/summary.json, DIR/report.md and figures; a run restarted on
the same DIR resumes. The benchmarks live in ``needlenav.bench.planning``
(``run_planning_bench``) and ``needlenav.bench.estimation`` (``run_estimation_bench``) and
are imported only when asked for (CLI start-up).
"""

from __future__ import annotations

import argparse
import sys

from ..errors import BadInputError
from ._common import progress


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "bench", help="re-run the thesis's experiments and print its tables beside ours",
        description="Re-run the thesis's chapter-3 (planning) or chapter-4 (estimation) experiments.",
        epilog="examples:\n  needlenav bench planning --out bench_planning --quick\n"
               "  needlenav bench planning --out bench_planning --backend dask --scheduler tcp://10.0.0.5:8786\n"
               "  needlenav bench estimation --out bench_estimation --quick",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="bench", metavar="BENCH", parser_class=type(p))

    pl = sub.add_parser("planning", help="Fig. 3.7, Tables 3.2 and 3.3 on the built-in brain",
                        epilog="example:\n  needlenav bench planning --out bench_planning --quick",
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    pl.add_argument("--out", required=True, metavar="DIR", help="output folder (a rerun on it resumes)")
    pl.add_argument("--quick", action="store_true",
                    help="3 entry areas x 5 entry points, OMPL at 1 s; Tables 3.2/3.3 left to the full run")
    _add_backend_options(pl)
    pl.add_argument("--max-entries", type=int, default=None, metavar="N",
                    help="entry points per entry area (default: 20, --quick 5)")
    pl.add_argument("--ompl-budget", type=float, default=None, metavar="S",
                    help="OMPL time budget per entry point in seconds (default: 2, --quick 1)")
    pl.set_defaults(func=_planning)

    es = sub.add_parser("estimation", help="the chapter-4 filter comparison",
                        epilog="example:\n  needlenav bench estimation --out bench_estimation --quick",
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    es.add_argument("--out", required=True, metavar="DIR", help="output folder (a rerun on it resumes)")
    es.add_argument("--quick", action="store_true", help="a small, fast subset")
    es.set_defaults(func=_estimation)

    rp = sub.add_parser("replan", help="planning from mid-insertion poses: ours against OMPL's Vana",
                        epilog="example:\n  needlenav bench replan --out bench_replan --quick",
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    rp.add_argument("--out", required=True, metavar="DIR", help="output folder")
    rp.add_argument("--quick", action="store_true", help="3 queries x 2 depths x 1 pose, Vana at 0.5 s")
    rp.set_defaults(func=_replan)

    lp = sub.add_parser("loop", help="the closed loop: strategies x mismatch presets x demo paths x seeds",
                        epilog="example:\n  needlenav bench loop --out bench_loop --quick",
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    lp.add_argument("--out", required=True, metavar="DIR", help="output folder (a rerun on it resumes)")
    lp.add_argument("--quick", action="store_true",
                    help="2 queries (L1, L3) x tilts 0 and 12 deg x 1 seed (default: 10 queries x 2 tilts x 3 seeds)")
    _add_backend_options(lp)
    lp.set_defaults(func=_loop)

    p.set_defaults(func=lambda args: _missing(p))



def _add_backend_options(parser) -> None:
    """--backend, --scheduler, --workers: where a benchmark's jobs run (jobs.runner)."""
    parser.add_argument("--backend", choices=("serial", "process", "dask"), default="process",
                        help="where jobs run (default: process)")
    parser.add_argument("--scheduler", metavar="ADDRESS", default=None,
                        help="Dask scheduler address (with --backend dask; default: a LocalCluster)")
    parser.add_argument("--workers", type=int, default=None, metavar="N",
                        help="worker processes for process/dask LocalCluster (default: min(2, cores))")

def _missing(parser) -> int:
    parser.print_help(sys.stderr)
    return 2


def _planning(args) -> int:
    if args.workers is not None and args.workers < 1:
        raise BadInputError(f"--workers must be >= 1, got {args.workers}")
    if args.scheduler is not None and args.backend != "dask":
        raise BadInputError("--scheduler is only used with --backend dask")
    overrides = {}
    if args.max_entries is not None:
        if args.max_entries < 1:
            raise BadInputError(f"--max-entries must be >= 1, got {args.max_entries}")
        overrides["max_entries"] = args.max_entries
    if args.ompl_budget is not None:
        if not (args.ompl_budget > 0):
            raise BadInputError(f"--ompl-budget must be > 0 s, got {args.ompl_budget}")
        overrides["ompl_budget_s"] = args.ompl_budget
    from ..bench.planning import run_planning_bench

    summary = run_planning_bench(args.out, quick=args.quick, backend=args.backend, scheduler=args.scheduler,
                                 progress=progress, workers=args.workers, **overrides)
    for method, s in summary.items():
        med = s["median"]
        fr = s["failure_rate"]
        print(f"{method:24s} FR {100 * fr:5.1f} %  l_hat {_fmt(med['normalized_length_pct'])} %  "
              f"d_min {_fmt(med['d_min_mm'])} mm  d_mean {_fmt(med['d_mean_mm'])} mm  "
              f"k_max {_fmt(med['k_max_per_mm'])}  F_cost {_fmt(med['cost'])}" if fr is not None else method)
    print(f"report: {args.out}/report.md")
    return 0


def _loop(args) -> int:
    if args.workers is not None and args.workers < 1:
        raise BadInputError(f"--workers must be >= 1, got {args.workers}")
    if args.scheduler is not None and args.backend != "dask":
        raise BadInputError("--scheduler is only used with --backend dask")
    from ..bench.loop import run_loop_bench

    summary = run_loop_bench(args.out, quick=args.quick, backend=args.backend, scheduler=args.scheduler,
                             progress=progress, workers=args.workers)
    for strat, by in summary.items():
        cells = "  ".join(f"{m} {_fmt(v['target_error_mm']['median'])}/{_fmt(v['target_error_mm']['p95'])} mm "
                          f"coll {_fmt(v['collision_rate'])}" for m, v in by.items())
        print(f"{strat:20s} {cells}")
    print(f"report: {args.out}/report.md")
    return 0


def _fmt(v) -> str:
    return "   -  " if v is None else f"{v:.4g}"


def _replan(args) -> int:
    from ..bench.replan import run_replan_bench

    summary = run_replan_bench(args.out, quick=args.quick, progress=progress)
    for method in ("ksv", "ompl-vana"):
        s = summary.get(method)
        if not s:
            continue
        fv, tt = s["seconds_first_verified"], s["seconds_total"]
        rate = s["success_rate"]
        print(f"{method:10s} success {'-' if rate is None else f'{100 * rate:.0f} %'}  first verified "
              f"{_ms(fv['median'])}/{_ms(fv['p95'])} ms  returned {_ms(tt['median'])}/{_ms(tt['p95'])} ms "
              "(median/p95)")
    print(f"report: {args.out}/report.md")
    return 0


def _ms(v) -> str:
    return "-" if v is None else f"{1000 * v:.0f}"


def _estimation(args) -> int:
    from ..bench.estimation import run_estimation_bench

    run_estimation_bench(args.out, args.quick, progress)
    print(f"report: {args.out}/report.md")
    return 0
