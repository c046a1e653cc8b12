"""``needlenav plan``: plan an entry area to a target (CONTRACTS §3).

Writes ``DIR/plan.json``, ``DIR/best_path.mrk.json`` (Slicer Curve) and
``DIR/entry_target.mrk.json`` (Slicer fiducials) — plus ``DIR/candidates.mrk.json``
(every candidate as a Curve) — and prints the ranked candidates. Exit status 0 with at
least one feasible path, 3 with none (plan.json still written, with the failures),
2 on bad input (one line on stderr, nothing written under DIR: every check runs before
any output, and outputs are staged and moved into DIR at the end).

From a pose (CONTRACTS §3 "Planning from a pose"): ``--tip X,Y,Z --heading DX,DY,DZ``
replace ``--entry``/``--entry-radius``/``--max-entries`` and ``--budget-ms MS`` (> 0) bounds
the planning time; only the planners of
:data:`needlenav.planning.from_pose.POSE_PLANNERS` accept them. A tip outside the workspace
or without surface clearance is bad input here (the Python API returns it as a failed plan).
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
  needlenav plan --scene mni --tip -32,10,45 --heading 0.4,0.1,-0.9 --target -13,14,9 --budget-ms 150 --out replan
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
    parser.add_argument("--entry", metavar="X,Y,Z", help="entry point EP0 (snapped to the surface)")
    parser.add_argument("--target", required=True, metavar="X,Y,Z", help="target point")
    parser.add_argument("--entry-radius", default=None, metavar="MM", help="entry area radius (default 10; 0 = EP0 only)")
    parser.add_argument("--max-entries", default=None, metavar="N", help="at most N entry points (default 20)")
    pose = parser.add_argument_group("plan from a pose (instead of --entry)")
    pose.add_argument("--tip", metavar="X,Y,Z", help="the needle tip now (used as given, not snapped)")
    pose.add_argument("--heading", metavar="DX,DY,DZ", help="the needle's heading at the tip (any non-zero vector)")
    pose.add_argument("--budget-ms", metavar="MS", help="planning time budget in ms (> 0; default: run to the limits)")
    parser.add_argument("--kmax", default="0.014", metavar="PER_MM", help="maximum curvature in (0, 1] (default 0.014)")
    parser.add_argument("--diameter", default="2.5", metavar="MM", help="needle diameter in (0, 20] (default 2.5)")
    parser.add_argument("--planner", default="ksv", metavar="NAME", help="planner (default ksv)")
    parser.add_argument("--seed", default="0", metavar="N", help="random seed (default 0)")
    parser.add_argument("--workers", default=None, metavar="N",
                        help="worker processes (default: the number of CPUs); the plan is the same for any N")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder")
    parser.set_defaults(func=run)


def run(args) -> int:
    from ..planning.pipeline import plan_entry_area
    from ..planning.problem import NeedleSpec, check_needle_value
    from ..planning.registry import get_planner
    from ..scene.loading import load_scene

    if args.tip is not None or args.heading is not None or args.budget_ms is not None:
        return run_pose(args)
    if args.entry is None:
        raise BadInputError("give --entry X,Y,Z (an entry area) or --tip X,Y,Z with --heading DX,DY,DZ (a pose)")
    args.entry_radius = "10" if args.entry_radius is None else args.entry_radius
    args.max_entries = "20" if args.max_entries is None else args.max_entries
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
    return _write_plan(out, plan)


def _scene_options(args):
    """The scene the arguments name (BadInputError on a wrong combination), loaded."""
    from ..scene.loading import load_scene

    if (args.scene is None) == (args.obstacles is None):
        raise BadInputError("give exactly one of --scene NAME and --obstacles LABELS")
    if args.scene is not None and (args.brain or args.labels):
        raise BadInputError("--brain and --labels go with --obstacles, not with --scene")
    if args.scene is not None:
        return load_scene(builtin=args.scene)
    return load_scene(obstacles=args.obstacles, brain=args.brain, labels=args.labels)


def run_pose(args) -> int:
    """``plan --tip --heading``: plan from a pose (CONTRACTS §3 "Planning from a pose")."""
    import numpy as np

    from ..planning.from_pose import check_pose_query, plan_from_pose, tip_problem
    from ..planning.problem import NeedleSpec, check_needle_value
    from ..planning.registry import get_planner
    from ..planning.warm import warm_up

    if args.tip is None:
        raise BadInputError("--heading and --budget-ms go with --tip X,Y,Z (planning from a pose)")
    if args.heading is None:
        raise BadInputError("--tip needs --heading DX,DY,DZ (the needle's direction at the tip)")
    for flag, value in (("--entry", args.entry), ("--entry-radius", args.entry_radius),
                        ("--max-entries", args.max_entries)):
        if value is not None:
            raise BadInputError(f"--tip/--heading replace {flag}: give one or the other")
    if args.workers is not None:
        raise BadInputError("--workers goes with --entry (an entry area); a pose is planned in one process")
    tip = parse_point(args.tip, "--tip")
    heading = parse_point(args.heading, "--heading")
    if not np.linalg.norm(heading) > 0:
        raise BadInputError(f"--heading must be a non-zero vector, got {args.heading!r}")
    target = parse_point(args.target, "--target")
    if np.linalg.norm(tip - target) < 1e-6:
        raise BadInputError(f"--tip and --target are the same point {args.tip}")
    budget_s = None
    if args.budget_ms is not None:
        budget_ms = parse_number(args.budget_ms, "--budget-ms")
        if not budget_ms > 0:
            raise BadInputError(f"--budget-ms must be > 0, got {args.budget_ms}")
        budget_s = budget_ms / 1000.0
    kmax = check_needle_value("kmax_per_mm", parse_number(args.kmax, "--kmax"), name="--kmax")
    diameter = check_needle_value("diameter_mm", parse_number(args.diameter, "--diameter"), name="--diameter")
    needle = NeedleSpec(kmax_per_mm=kmax, diameter_mm=diameter)
    seed = parse_integer(args.seed, "--seed", minimum=0)
    get_planner(args.planner)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise BadInputError(f"--out {out}: exists and is not a folder")
    scene = _scene_options(args)
    check_pose_query(scene, tip, heading, target, needle, args.planner, budget_s)
    why = tip_problem(scene, tip, needle)
    if why is not None:
        raise BadInputError(f"--tip: {why}")
    warm_up(scene, needle)  # once per process, like loading the scene: outside timing_s.total
    plan = plan_from_pose(scene, tip, heading, target, needle, budget_s=budget_s, planner=args.planner, seed=seed)
    return _write_plan(out, plan)


def _write_plan(out, plan) -> int:
    """plan.json and the Slicer markups into ``out`` (all or nothing), the table on stdout; the exit code."""
    from ..io.atomic import staged_directory
    from ..io.markups import write_best_path, write_candidates, write_entry_target
    from ..io.plan_json import write_plan_json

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
        k_max = "-" if m["k_max_per_mm"] is None else f"{m['k_max_per_mm']:.5f}"  # A*: not judged
        cost = "-" if m["cost"] is None else f"{m['cost']:.4f}"
        lines.append(f"{i + 1:>4} {e:>26} {m['length_mm']:8.2f} {m['normalized_length_pct']:7.3f} "
                     f"{m['d_min_mm']:6.2f} {m['d_mean_mm']:6.2f} {k_max:>8} {cost:>7}")
    n = len(plan.candidates) + len(plan.failures)
    if "heading" in plan.query:
        first = plan.timing_s.get("first_verified")
        lines.append(("a feasible path from the tip" if plan.candidates else "no feasible path from the tip")
                     + f" ({1000 * plan.timing_s.get('total', 0.0):.0f} ms"
                     + (f", first verified path at {1000 * first:.0f} ms)" if first is not None else ")"))
    else:
        lines.append(f"{len(plan.candidates)} of {n} entry points have a feasible path "
                     f"({plan.timing_s.get('total', 0.0):.1f} s)")
    for f in plan.failures:
        e = ",".join(f"{v:.1f}" for v in f.entry)
        lines.append(f"  no path from {e}: {f.reason}")
    return "\n".join(lines)
