"""``needlenav loop``: the whole system in the loop — plan, insert, track, estimate, steer, replan (CONTRACTS §6).

Exit status 0 when the insertion ran (whatever its outcome), 3 when PLAN_DIR's plan.json
holds no candidate (nothing written), 2 on bad input — no plan.json, a plan for another
needle (diameter != 2.5 mm or kmax_per_mm > 0.8 k 20 mm), an unknown strategy or preset, a
rate outside [1, 200] Hz or a sigma outside [0, 2] mm, a wrong scene combination — with one
line on stderr and nothing written (every check runs before the scene is loaded, and the
outputs are staged and moved into DIR at the end).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..errors import BadInputError
from ._common import parse_integer, parse_number, progress

EXIT_NO_CANDIDATE = 3

EXAMPLE = """examples:
  needlenav plan --scene mni --entry -67,-51,27 --target -13,-14,-7 --entry-radius 0 --out plan_L3
  needlenav loop --plan plan_L3 --scene mni --out loop_L3
  needlenav loop --plan plan_L3 --scene mni --strategy feedback-no-roll --mismatch severe --seed 3 --out loop_nr
  needlenav estimate --params loop_L3/params.toml --log loop_L3/log.csv --out est.csv   # = loop_L3/est.csv
  needlenav report loop_L3
"""


def register(subparsers) -> None:
    from ..estimation.mismatch import PRESETS
    from ..loop.strategies import DEFAULT_STRATEGY, STRATEGIES

    p = subparsers.add_parser(
        "loop", help="insert a plan's best path in closed loop with the simulated four-segment needle",
        description=("Insert PLAN_DIR's best path with the four-segment PBN (CONTRACTS §6): the true needle "
                     "disobeys the model as --mismatch says, EM sensors with noise --sigma at --rate Hz, the "
                     "on-line EKF (k estimated on line), a path-following controller and, with --strategy "
                     "replan, replanning from the estimated pose. Writes log.csv, params.toml, est.csv, "
                     "truth.csv, commands.csv, replans.jsonl and summary.json into DIR."),
        formatter_class=argparse.RawDescriptionHelpFormatter, epilog=EXAMPLE)
    p.add_argument("--plan", required=True, metavar="PLAN_DIR", help="a folder with plan.json (needlenav plan)")
    src = p.add_argument_group("scene (one of; the plan's scene)")
    src.add_argument("--scene", metavar="NAME", help="built-in scene: 'mni'")
    src.add_argument("--obstacles", metavar="LABELS", help="obstacle label map")
    src.add_argument("--brain", metavar="MASK", help="workspace mask (with --obstacles)")
    p.add_argument("--strategy", default=DEFAULT_STRATEGY,
                   help=f"{' | '.join(STRATEGIES)} (default {DEFAULT_STRATEGY})")
    p.add_argument("--mismatch", default="nominal", help=f"{' | '.join(PRESETS)} (default nominal)")
    p.add_argument("--sigma", default="0.14", metavar="MM", help="EM sensor noise, [0, 2] mm (default 0.14)")
    p.add_argument("--rate", default="10", metavar="HZ", help="sample rate, [1, 200] Hz (default 10)")
    p.add_argument("--seed", default="0", metavar="N", help="random seed (default 0)")
    p.add_argument("--dropouts", default="0", metavar="FRACTION",
                   help="share of EM samples missing, in stretches of 10 rows, [0, 1) (default 0)")
    p.add_argument("--outliers", default="0", metavar="FRACTION",
                   help="share of EM samples displaced by 5 mm, [0, 1) (default 0)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.set_defaults(func=run)


def _scene(args):
    from ..scene.loading import load_scene

    if (args.scene is None) == (args.obstacles is None):
        raise BadInputError("give exactly one of --scene NAME and --obstacles LABELS")
    if args.scene is not None and args.brain:
        raise BadInputError("--brain goes with --obstacles, not with --scene")
    if args.scene is not None:
        return load_scene(builtin=args.scene)
    return load_scene(obstacles=args.obstacles, brain=args.brain)


def run(args) -> int:
    from ..estimation.mismatch import PRESETS
    from ..io.atomic import staged_directory
    from ..io.plan_json import read_plan_json
    from ..loop.insertion import check_plan_needle, check_settings, run_insertion
    from ..loop.outputs import write_loop_outputs
    from ..loop.strategies import get_strategy

    get_strategy(args.strategy)
    if args.mismatch not in PRESETS:
        raise BadInputError(f"--mismatch: unknown preset {args.mismatch!r} (known: {', '.join(PRESETS)})")
    sigma = parse_number(args.sigma, "--sigma")
    rate = parse_number(args.rate, "--rate")
    check_settings(sigma, rate)
    seed = parse_integer(args.seed, "--seed", minimum=0)
    from ..estimation.faults import FaultStream

    try:
        faults = FaultStream(dropout_fraction=parse_number(args.dropouts, "--dropouts"),
                             outlier_fraction=parse_number(args.outliers, "--outliers"))
    except BadInputError as exc:
        raise BadInputError(f"--dropouts/--outliers: {exc}") from None
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise BadInputError(f"--out {out}: exists and is not a folder")
    plan_dir = Path(args.plan)
    plan_path = plan_dir / "plan.json" if plan_dir.is_dir() or not plan_dir.name.endswith(".json") else plan_dir
    if not plan_path.is_file():
        raise BadInputError(f"--plan {plan_dir}: no plan.json there (give a folder written by needlenav plan)")
    plan = read_plan_json(plan_path)
    check_plan_needle(plan, str(plan_path))
    if (args.scene is None) == (args.obstacles is None):
        raise BadInputError("give exactly one of --scene NAME and --obstacles LABELS")
    if plan.best is None:
        print(f"needlenav loop: {plan_path} holds no candidate path: nothing to insert", file=sys.stderr)
        return EXIT_NO_CANDIDATE
    scene = _scene(args)
    bar = progress(total=100, desc=f"loop {args.strategy}")

    def on_row(depth, target):
        n = int(min(100.0, 100.0 * depth / max(target, 1e-9)))
        if n != bar.n:
            bar.n = n
            bar.refresh()

    try:
        result = run_insertion(plan, scene, args.strategy, args.mismatch, sigma, rate, seed, faults=faults,
                               on_row=on_row)
    finally:
        bar.close()
    plan_ref = {"plan_json": str(plan_path.resolve()), "scene": {"source": plan.scene["source"],
                                                                 "brain": plan.scene["brain"]}}
    with staged_directory(out) as stage:
        write_loop_outputs(stage, result, plan_ref)
    s = result.summary
    print(f"{s['strategy']} / {s['mismatch']} / seed {s['seed']}: target error {s['target_error_mm']:.2f} mm, "
          f"max deviation {s['max_deviation_mm']:.2f} mm, min true clearance "
          f"{s['min_true_surface_clearance_mm']:.2f} mm{' (COLLIDED)' if s['collided'] else ''}, "
          f"{s['replans']} replan(s), {s['rows']} rows ({s['stop_reason']})")
    return 0
