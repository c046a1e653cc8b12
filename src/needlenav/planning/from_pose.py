"""Plan from the needle's current pose (intra-operative replanning; CONTRACTS §3 "Planning from a pose").

::

    from needlenav.planning.from_pose import plan_from_pose
    plan = plan_from_pose(scene, tip=(-30, 10, 40), heading=(0.3, 0.1, -0.9), target=(-13, 14, 9),
                          needle=NeedleSpec(), budget_s=0.15)

The path starts exactly at the tip (no snapping: the tip may lie deep in the brain) and
leaves along the heading; it is verified as every output is (:func:`.verify.verify_path`
with a :class:`~.problem.PlanningProblem` whose entry is the tip) and heading-checked
(:func:`.pose_planner.heading_error_deg` <= 0.5 degrees over the first 1 mm).

Steps:

1. check the query: tip, heading and target finite 3-vectors, the heading non-zero
   (normalised), tip != target, the target as :func:`.pipeline.check_query` checks it,
   ``budget_s`` None or > 0, a planner that can honour a heading (:data:`POSE_PLANNERS`)
   — a BadInputError otherwise;
2. the tip: outside the volume or the workspace, or with surface clearance < 0, is *not*
   raised but returned as a failed plan with the reason (:func:`tip_problem`: the
   obstacle's label name and the clearance), so that a caller in the middle of an
   insertion can carry on; the command line turns the same reason into bad input;
3. the reachability certificate (:mod:`.reachability`): a target in a dead zone of the
   pose is a failure with that reason, first;
4. ``ksv``: :class:`.pose_planner.PosePlanner` (anytime stages); ``ompl-vana``: OMPL's
   Dubins-airplane RRT with the one start state (tip, heading)
   (:class:`.planners.ompl_peers.OMPLVanaPlanner` with ``start_heading``), its budget
   ``budget_s`` (default its own 2 s);
5. the :class:`~.plan.Plan`: query ``{"entry": tip, "entry_radius_mm": 0, "target",
   "planner", "seed", "heading": unit vector}``, one candidate (the verified path of
   lowest F_cost) or one failure (the reasons, reachability first), ``timing_s`` =
   ``{"total", "first_verified"}`` in seconds from the call (scene loading excluded).

Budget: without ``budget_s`` the planner runs to its iteration limits and the plan is a
function of the seed; with it, every stage stops at the deadline and the best verified
path so far is returned (the answer may then depend on the machine's speed).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from ..errors import BadInputError, NoFeasiblePathError
from .metrics import CostWeights, path_metrics
from .pipeline import check_query
from .plan import Candidate, Failure, Plan
from .pose_planner import HEADING_TOLERANCE_DEG, PoseParams, PosePlanner, heading_error_deg
from .problem import NeedleSpec, PlanningProblem
from .reachability import PoseReach, unit_heading
from .verify import verify_path

#: the planners that honour a start heading (the others refuse ``--tip``)
POSE_PLANNERS = ("ksv", "ompl-vana")


def _fmt(p) -> str:
    return "(" + ", ".join(f"{float(v):g}" for v in p) + ")"


def check_pose_query(scene, tip, heading, target, needle: NeedleSpec, planner: str = "ksv",
                     budget_s: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(tip, unit heading, target) ndarray(3) each, or a BadInputError naming the problem."""
    if planner not in POSE_PLANNERS:
        raise BadInputError(f"planner {planner!r} cannot honour a start heading (--tip/--heading); "
                            f"use one of {', '.join(POSE_PLANNERS)}")
    t = np.asarray(tip, dtype=float)
    if t.shape != (3,) or not np.all(np.isfinite(t)):
        raise BadInputError(f"the tip must be three finite coordinates X,Y,Z, got {tip!r}")
    try:
        h = unit_heading(heading)
    except ValueError as exc:
        raise BadInputError(f"the heading: {exc}") from None
    q = np.asarray(target, dtype=float)
    if q.shape == (3,) and np.all(np.isfinite(q)) and np.linalg.norm(q - t) < 1e-6:
        raise BadInputError(f"the tip {_fmt(t)} and the target are the same point")
    if budget_s is not None and not (isinstance(budget_s, (int, float)) and math.isfinite(budget_s) and budget_s > 0):
        raise BadInputError(f"the time budget must be a number > 0 s, got {budget_s!r}")
    _, q = check_query(scene, t, target, needle, 0.0, 1)
    return t, h, q


def _label_near(scene, point: np.ndarray, reach_mm: float) -> str:
    """The name of the obstacle label nearest ``point`` (voxels within ``reach_mm``), e.g. "'thalamus' (label 2)"."""
    vol = scene.obstacles
    centre = vol.nearest_voxel(point)
    span = np.ceil(reach_mm / np.min(vol.voxel_sizes)).astype(int) + 1
    lo = np.maximum(centre - span, 0)
    hi = np.minimum(centre + span + 1, np.asarray(vol.shape))
    block = np.asarray(vol.data[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]])
    ijk = np.argwhere(block != 0)
    if not len(ijk):
        return "an obstacle"
    world = vol.voxel_to_world(ijk + lo)
    i = int(np.argmin(np.linalg.norm(world - point, axis=1)))
    value = int(block[tuple(ijk[i])])
    name = scene.labels.get(str(value), f"label {value}")
    return f"{name!r} (label {value})" if name != f"label {value}" else f"label {value}"


def tip_problem(scene, tip: np.ndarray, needle: NeedleSpec) -> str | None:
    """Why the needle cannot be at ``tip`` (outside the volume or the workspace, or surface
    clearance < 0 with the nearest obstacle named), or None."""
    tip = np.asarray(tip, dtype=float)
    if not bool(scene.obstacles.contains(tip)):
        return f"the tip {_fmt(tip)} lies outside the image volume"
    if not bool(scene.inside_workspace(tip[None])[0]):
        return f"the tip {_fmt(tip)} lies outside the workspace (brain mask)"
    sc = float(scene.surface_clearance(tip[None], needle.radius_mm)[0])
    if sc < 0:
        inside = int(scene.obstacles.sample_nearest(tip)) != 0
        where = "inside" if inside else f"within the needle radius {needle.radius_mm:g} mm of"
        return (f"the tip {_fmt(tip)} lies {where} the obstacle {_label_near(scene, tip, needle.radius_mm + 1.0)}: "
                f"surface clearance {sc:.2f} mm < 0")
    return None


@dataclass(frozen=True, eq=False)
class PoseResult:
    """A pose plan and what plan.json does not keep: ``info`` holds ``failure_kind``
    ("unreachable", "not found", "bad tip"; absent on success), ``stage`` (of the best
    path), ``single_arc_free``, ``verified_paths``, ``rejected_by_verification``, ``out_of_time``."""

    plan: Plan
    info: dict


def plan_from_pose(scene, tip, heading, target, needle: NeedleSpec | None = None, **options) -> Plan:
    """Plan from the pose (``tip``, ``heading``) to ``target``; a :class:`~.plan.Plan` (see the module docstring).

    ``options`` as :func:`solve_pose`. Raises BadInputError for a malformed query; a tip
    without clearance, an unreachable target or no path found is a plan with a failure.
    """
    return solve_pose(scene, tip, heading, target, needle, **options).plan


def solve_pose(scene, tip, heading, target, needle: NeedleSpec | None = None, *, budget_s: float | None = None,
               planner: str = "ksv", seed: int = 0, params: PoseParams | None = None,
               cost: CostWeights = CostWeights(), vana_options: dict | None = None) -> PoseResult:
    """:func:`plan_from_pose` with its :class:`PoseResult`.

    ``budget_s``: seconds (None: run to the iteration limits, deterministic per ``seed``).
    ``params``: the pose planner's settings; ``vana_options``: extra OMPLVanaPlanner fields.
    """
    t_start = time.perf_counter()
    needle = needle or NeedleSpec()
    tip, h, target = check_pose_query(scene, tip, heading, target, needle, planner, budget_s)
    deadline = None if budget_s is None else t_start + float(budget_s)
    problem = PlanningProblem(scene, tip, target, needle)
    info, stage_s, notes = {}, {}, []
    found, reasons, first = None, [], None
    why = tip_problem(scene, tip, needle)
    reach = PoseReach.build(tip, h, needle.kmax_per_mm)
    if why is None:
        why = reach.certificate(target)
        if why is not None:
            info["failure_kind"] = "unreachable"
    else:
        info["failure_kind"] = "bad tip"
    if why is not None:
        reasons.append(why)
    elif planner == "ksv":
        params = params or PoseParams(cost=cost)
        outcome = PosePlanner(params).solve(problem, h, np.random.default_rng(seed), deadline, t_start)
        stage_s = outcome.stage_s
        info.update(single_arc_free=outcome.single_arc_free, rejected_by_verification=outcome.rejected,
                    verified_paths=len(outcome.paths), out_of_time=outcome.out_of_time)
        best = outcome.best
        if best is not None:
            found = (best.points, best.curve, best.metrics, best.stage)
            first = outcome.first_seconds
            notes.append(f"pose plan: best path from stage '{best.stage}' ({len(outcome.paths)} verified)")
        else:
            reasons.extend(outcome.reasons)
            if outcome.out_of_time:
                reasons.append(f"no verified path within the budget of {1000 * budget_s:g} ms")
            info["failure_kind"] = "not found"
    else:
        found, why = _plan_vana(problem, h, seed, budget_s, cost, vana_options or {})
        if found is None:
            reasons.append(why)
            info["failure_kind"] = "not found"
        else:
            first = time.perf_counter() - t_start
    total = time.perf_counter() - t_start
    timing = {"total": total}
    cands, fails = (), ()
    if found is not None:
        points, curve, metrics, stage = found
        timing["first_verified"] = first
        info["stage"] = stage
        cand_timing = {"first_verified": first, "total": total, **{f"stage_{k}": v for k, v in stage_s.items()}}
        cands = (Candidate(entry_index=0, entry=tip, target=target, points=points, curve=curve, metrics=metrics,
                           timing_s=cand_timing, info=info),)
    else:
        fails = (Failure(entry_index=0, entry=tip, reason="; ".join(reasons), timing_s={"total": total}),)
    vox = [float(v) for v in scene.obstacles.voxel_sizes]
    plan = Plan(
        query={"entry": [float(v) for v in tip], "entry_radius_mm": 0.0, "target": [float(v) for v in target],
               "planner": planner, "seed": int(seed), "heading": [float(v) for v in h]},
        needle={"kmax_per_mm": float(needle.kmax_per_mm), "diameter_mm": float(needle.diameter_mm)},
        scene={"source": str(scene.source), "brain": scene.brain_source, "labels": dict(scene.labels),
               "voxel_size_mm": vox},
        candidates=cands, failures=fails, timing_s=timing, notes=tuple(notes))
    return PoseResult(plan, info)


def _plan_vana(problem, h, seed, budget_s, cost, options):
    """(points, None, metrics, "ompl-vana") verified, or (None, reason)."""
    from .registry import get_planner

    opts = dict(options)
    if budget_s is not None:
        opts["budget_s"] = float(budget_s)
    vana = get_planner("ompl-vana", start_heading=tuple(float(v) for v in h), **opts)
    try:
        result = vana.plan(problem, np.random.default_rng(seed))
    except NoFeasiblePathError as exc:
        return None, str(exc)
    points = np.asarray(result.points, dtype=float)
    check = verify_path(problem, points, result.curve)
    if not check.ok:
        return None, f"ompl-vana: verification failed: {check.reason}"
    err = heading_error_deg(points, h)
    if err > HEADING_TOLERANCE_DEG:
        return None, f"ompl-vana: the path leaves {err:.2f} deg off the heading"
    return (points, result.curve, path_metrics(problem, points, result.curve, cost), "ompl-vana"), ""
