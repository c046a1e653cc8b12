"""``needlenav plan``: plan an entry area to a target (CONTRACTS §3).

Writes ``DIR/plan.json``, ``DIR/best_path.mrk.json`` (Slicer Curve) and
``DIR/entry_target.mrk.json`` (Slicer fiducials) — plus ``DIR/candidates.mrk.json``
(every candidate as a Curve) — and prints the ranked candidates. Exit status 0 with at
least one feasible path, 3 with none (plan.json still written, with the failures),
2 on bad input (one line on stderr, nothing written under DIR: every check runs before
any output, and outputs are staged and moved into DIR at the end).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from ..errors import BadInputError
from ._common import parse_integer, parse_number, parse_point, progress

EXIT_NO_PATH = 3

EXAMPLE = """examples:
  needlenav plan --scene mni --entry -41,8,62 --target -13,14,9 --out plan_L1
  needlenav plan --obstacles obstacles_label.nii.gz --brain brain_mask.nii.gz \\
      --entry -38.5,21,57 --target -12,-14,-6 --entry-radius 0 --kmax 0.01 --workers 2 --out plan_dir
"""


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "plan",
        help="plan curvature-bounded needle paths from an entry area to a target",
        description=("Plan, for every entry point of the entry area around --entry, a smooth path to --target "
                     "that keeps surface clearance >= 0 and curvature <= --kmax; rank them by F_cost. "
                     "Coordinates are world RAS mm. Exit 0: a path found; 3: none (plan.json lists why); "
                     "2: bad input."),
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=EXAMPLE,
    )
    src = parser.add_argument_group("scene (one of)")
    src.add_argument("--scene", metavar="NAME", help="built-in scene: 'mni'")
    src.add_argument("--obstacles", metavar="LABELS", help="obstacle label map (.nii, .nii.gz, .nrrd, .seg.nrrd)")
    src.add_argument("--brain", metavar="MASK", help="workspace mask on the label map's grid (with --obstacles)")
    src.add_argument("--labels", metavar="NAMES.json", help="label names {\"1\": \"ventricles\", ...}")
    parser.add_argument("--entry", required=True, metavar="X,Y,Z", help="entry point EP0 (snapped to the surface)")
    parser.add_argument("--target", required=True, metavar="X,Y,Z", help="target point")
    parser.add_argument("--entry-radius", default="10", metavar="MM", help="entry area radius (default 10; 0 = EP0 only)")
    parser.add_argument("--max-entries", default="20", metavar="N", help="at most N entry points (default 20)")
    parser.add_argument("--kmax", default="0.014", metavar="PER_MM", help="maximum curvature in (0, 1] (default 0.014)")
    parser.add_argument("--diameter", default="2.5", metavar="MM", help="needle diameter in (0, 20] (default 2.5)")
    parser.add_argument("--planner", default="ksv", metavar="NAME", help="planner (default ksv)")
    parser.add_argument("--seed", default="0", metavar="N", help="random seed (default 0)")
    parser.add_argument("--workers", default=None, metavar="N",
                        help="worker processes (default: the number of CPUs); the plan is the same for any N")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder")
    parser.set_defaults(func=run)


def run(args) -> int:
    from ..io.atomic import staged_directory
    from ..io.markups import write_best_path, write_candidates, write_entry_target
    from ..io.plan_json import write_plan_json
    from ..planning.pipeline import plan_entry_area
    from ..planning.problem import NeedleSpec, check_needle_value
    from ..planning.registry import get_planner
    from ..scene.loading import load_scene

    # every argument is checked before the (slow) scene and before any output
    entry = parse_point(args.entry, "--entry")
    target = parse_point(args.target, "--target")
    radius = parse_number(args.entry_radius, "--entry-radius")
    if radius < 0:
        raise BadInputError(f"--entry-radius must be >= 0 mm, got {args.entry_radius}")
    max_entries = parse_integer(args.max_entries, "--max-entries", minimum=1)
    kmax = check_needle_value("kmax_per_mm", parse_number(args.kmax, "--kmax"), name="--kmax")
    diameter = check_needle_value("diameter_mm", parse_number(args.diameter, "--diameter"), name="--diameter")
    needle = NeedleSpec(kmax_per_mm=kmax, diameter_mm=diameter)
    seed = parse_integer(args.seed, "--seed", minimum=0)
    workers = (os.cpu_count() or 1) if args.workers is None else parse_integer(args.workers, "--workers", minimum=1)
    get_planner(args.planner)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise BadInputError(f"--out {out}: exists and is not a folder")
    if (args.scene is None) == (args.obstacles is None):
        raise BadInputError("give exactly one of --scene NAME and --obstacles LABELS")
    if args.scene is not None and (args.brain or args.labels):
        raise BadInputError("--brain and --labels go with --obstacles, not with --scene")
    if args.scene is not None:
        scene = load_scene(builtin=args.scene)
    else:
        scene = load_scene(obstacles=args.obstacles, brain=args.brain, labels=args.labels)

    bar = progress(total=max_entries, desc="planning")

    def on_progress(done, total):
        bar.total = total
        bar.n = done
        bar.refresh()

    try:
        plan = plan_entry_area(scene, entry, target, needle, entry_radius_mm=radius, max_entries=max_entries,
                               planner=args.planner, seed=seed, workers=workers, on_progress=on_progress)
    finally:
        bar.close()
    with staged_directory(out) as stage:
        write_plan_json(stage / "plan.json", plan)
        write_best_path(stage / "best_path.mrk.json", plan)
        write_entry_target(stage / "entry_target.mrk.json", plan)
        write_candidates(stage / "candidates.mrk.json", plan)
    print(format_table(plan))
    return 0 if plan.feasible else EXIT_NO_PATH


def format_table(plan) -> str:
    """The candidates, best first, and the failures, as a text table."""
    lines = []
    head = f"{'rank':>4} {'entry (RAS mm)':>26} {'length':>8} {'l_hat%':>7} {'d_min':>6} {'d_mean':>6} {'k_max':>8} {'F_cost':>7}"
    lines.append(head)
    for i, c in enumerate(plan.candidates):
        m = c.metrics
        e = ",".join(f"{v:.1f}" for v in c.entry)
        lines.append(f"{i + 1:>4} {e:>26} {m['length_mm']:8.2f} {m['normalized_length_pct']:7.3f} "
                     f"{m['d_min_mm']:6.2f} {m['d_mean_mm']:6.2f} {m['k_max_per_mm']:8.5f} {m['cost']:7.4f}")
    n = len(plan.candidates) + len(plan.failures)
    lines.append(f"{len(plan.candidates)} of {n} entry points have a feasible path "
                 f"({plan.timing_s.get('total', 0.0):.1f} s)")
    for f in plan.failures:
        e = ",".join(f"{v:.1f}" for v in f.entry)
        lines.append(f"  no path from {e}: {f.reason}")
    return "\n".join(lines)
