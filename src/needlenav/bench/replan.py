"""`needlenav bench replan`: planning from mid-insertion poses, ours against OMPL's Vana, in one run.

For each demo query of the built-in brain (``needlenav.scene.mni.mni_queries``):

1. the pre-operative plan: :func:`needlenav.planning.pipeline.plan_entry_area` with
   entry radius 0 (the query's EP0 only, one process) — its best path is the insertion;
2. poses on that path at ``depths`` (30 % and 60 %) of its length: the point there,
   displaced sideways (perpendicular to the tangent, random direction) by U(0.5, 2) mm and
   turned by U(2, 8) degrees about a random axis perpendicular to the tangent (the
   heading); ``per_depth`` poses each, from ``numpy.random.default_rng(seed)``; a draw whose
   tip has no clearance (or lies outside the brain) is redrawn (at most 50 times);
3. on every pose, one after the other in this process (one core): ``ksv`` (our pose
   planner, :func:`needlenav.planning.from_pose.solve_pose`, no budget: run to its limits)
   and ``ompl-vana`` (OMPL's Dubins-airplane RRT from the same start pose, budget
   ``vana_budget_s``). Numba kernels are warmed on a throw-away pose first.

Per pose and method (``results.csv``): success, why not (``failure_kind``: "unreachable"
— the reachability certificate — or "not found"), whether the single arc was free, the
stage that produced the path, ``seconds_first_verified`` and ``seconds_total`` (wall
time of the call; the scene is loaded once before), the metrics of CONTRACTS §3, and
``length_ratio`` = length / the shortest length any method found for that pose.
``summary.json``: per method the success rate, the failures by kind, the median and 95th
percentile of both times, the median length ratio, and the time ratio Vana / ours (median
over the poses both solved). ``report.md``: the same as tables. Written atomically at
the end (not resumable: a full run takes a few minutes).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from ..errors import BadInputError
from ..geometry.polyline import cumulative_length
from ..io.atomic import json_safe, write_csv, write_json, write_text

COLUMNS = ("method", "query", "depth_pct", "pose_index", "tip_x", "tip_y", "tip_z", "heading_x", "heading_y",
           "heading_z", "offset_mm", "turn_deg", "success", "failure_kind", "single_arc_free", "stage",
           "length_mm", "length_ratio", "normalized_length_pct", "d_min_mm", "d_mean_mm", "k_max_per_mm", "cost",
           "seconds_first_verified", "seconds_total", "reason")
METHODS = ("ksv", "ompl-vana")


@dataclass(frozen=True)
class ReplanConfig:
    queries: int = 10
    depths: tuple = (0.3, 0.6)
    per_depth: int = 3
    offset_mm: tuple = (0.5, 2.0)
    turn_deg: tuple = (2.0, 8.0)
    vana_budget_s: float = 1.0
    seed: int = 0
    methods: tuple = METHODS

    @classmethod
    def make(cls, quick: bool, **overrides) -> "ReplanConfig":
        base = cls(queries=3, per_depth=1, vana_budget_s=0.5) if quick else cls()
        return replace(base, **overrides)


@dataclass(frozen=True)
class Pose:
    query: str
    depth_pct: float
    index: int
    tip: np.ndarray
    heading: np.ndarray
    target: np.ndarray
    offset_mm: float
    turn_deg: float


def _unit_perpendicular(t: np.ndarray, rng) -> np.ndarray:
    v = rng.normal(size=3)
    v -= (v @ t) * t
    return v / np.linalg.norm(v)


def poses_on_path(scene, name: str, points: np.ndarray, target, config: ReplanConfig, rng, needle) -> list[Pose]:
    """The perturbed poses of one pre-operative path (see the module docstring, step 2)."""
    from ..planning.from_pose import tip_problem

    s = cumulative_length(points)
    out = []
    for depth in config.depths:
        at = depth * s[-1]
        p = np.array([np.interp(at, s, points[:, a]) for a in range(3)])
        ahead = np.array([np.interp(min(at + 1.0, s[-1]), s, points[:, a]) for a in range(3)])
        behind = np.array([np.interp(max(at - 1.0, 0.0), s, points[:, a]) for a in range(3)])
        t = (ahead - behind) / np.linalg.norm(ahead - behind)
        for k in range(config.per_depth):
            for _ in range(50):
                off = rng.uniform(*config.offset_mm)
                turn = rng.uniform(*config.turn_deg)
                tip = p + off * _unit_perpendicular(t, rng)
                m = _unit_perpendicular(t, rng)
                h = math.cos(math.radians(turn)) * t + math.sin(math.radians(turn)) * m
                if tip_problem(scene, tip, needle) is None:
                    out.append(Pose(name, 100 * depth, k, tip, h, np.asarray(target, float), off, turn))
                    break
    return out


def _row(method, pose: Pose, res) -> dict:
    plan = res.plan
    row = {"method": method, "query": pose.query, "depth_pct": pose.depth_pct, "pose_index": pose.index,
           "tip_x": pose.tip[0], "tip_y": pose.tip[1], "tip_z": pose.tip[2], "heading_x": pose.heading[0],
           "heading_y": pose.heading[1], "heading_z": pose.heading[2], "offset_mm": pose.offset_mm,
           "turn_deg": pose.turn_deg, "success": plan.feasible, "failure_kind": res.info.get("failure_kind"),
           "single_arc_free": res.info.get("single_arc_free"), "stage": res.info.get("stage"),
           "seconds_first_verified": plan.timing_s.get("first_verified"), "seconds_total": plan.timing_s["total"],
           "reason": plan.failures[0].reason if plan.failures else ""}
    if plan.feasible:
        row.update(plan.best.metrics)
    return row


def _stats(values) -> dict:
    v = np.asarray([x for x in values if x is not None], float)
    if not len(v):
        return {"median": None, "p95": None, "n": 0}
    return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)), "n": int(len(v))}


def summarise(rows: list[dict], methods) -> dict:
    summary = {}
    for m in methods:
        mine = [r for r in rows if r["method"] == m]
        ok = [r for r in mine if r["success"]]
        fails = [r for r in mine if not r["success"]]
        arc = [r for r in rows if r["method"] == "ksv" and r["single_arc_free"]]
        summary[m] = {
            "poses": len(mine), "success_rate": len(ok) / len(mine) if mine else None,
            "failures": {"unreachable": sum(r["failure_kind"] == "unreachable" for r in fails),
                         "not_found": sum(r["failure_kind"] != "unreachable" for r in fails)},
            "seconds_first_verified": _stats(r["seconds_first_verified"] for r in ok),
            "seconds_total": _stats(r["seconds_total"] for r in ok),
            "length_ratio_median": _stats(r["length_ratio"] for r in ok)["median"],
            "d_min_median_mm": _stats(r["d_min_mm"] for r in ok)["median"],
        }
        if m == "ksv":
            summary[m]["single_arc_free_poses"] = len(arc)
            summary[m]["stages"] = {s: sum(r["stage"] == s for r in ok) for s in sorted({r["stage"] for r in ok})}
    if "ksv" in methods and "ompl-vana" in methods:
        by_pose = {}
        for r in rows:
            by_pose.setdefault((r["query"], r["depth_pct"], r["pose_index"]), {})[r["method"]] = r
        both = [(p["ksv"], p["ompl-vana"]) for p in by_pose.values()
                if "ksv" in p and "ompl-vana" in p and p["ksv"]["success"] and p["ompl-vana"]["success"]]
        ratio = [v["seconds_total"] / k["seconds_total"] for k, v in both]
        first = [v["seconds_first_verified"] / k["seconds_first_verified"] for k, v in both]
        summary["vana_over_ksv_seconds"] = {"median": float(np.median(ratio)) if ratio else None,
                                            "first_verified_median": float(np.median(first)) if first else None,
                                            "poses": len(ratio)}
    return summary


def run_replan_bench(out_dir, quick: bool = False, progress=None, scene=None, queries=None, **overrides) -> dict:
    """Run the replanning benchmark into ``out_dir``; returns the summary (see the module docstring)."""
    from ..planning.from_pose import solve_pose
    from ..planning.pipeline import plan_entry_area
    from ..planning.problem import NeedleSpec
    from ..planning.registry import missing_dependency
    from ..planning.warm import warm_up

    config = ReplanConfig.make(quick, **overrides)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise BadInputError(f"--out {out} exists and is not a folder")
    methods = tuple(m for m in config.methods if m != "ompl-vana" or missing_dependency(m) is None)
    if scene is None:
        from ..scene.loading import load_scene

        scene = load_scene(builtin="mni")
    if queries is None:
        from ..scene.mni import mni_queries

        queries = mni_queries()
    queries = list(queries)[: config.queries]
    needle = NeedleSpec()
    rng = np.random.default_rng(config.seed)
    t0 = time.perf_counter()
    poses, preop = [], {}
    for q in (progress(queries, total=len(queries), desc="pre-operative plans") if progress else queries):
        t = time.perf_counter()
        plan = plan_entry_area(scene, q["entry"], q["target"], needle, entry_radius_mm=0.0, seed=config.seed)
        preop[q["name"]] = {"feasible": plan.feasible, "seconds": time.perf_counter() - t}
        if plan.feasible:
            poses += poses_on_path(scene, q["name"], plan.best.points, q["target"], config, rng, needle)
    rows = []
    warm_up(scene, needle)
    if poses:  # warm-up: numba kernels (cache=True) loaded, OMPL imported; not recorded
        w = poses[0]
        for m in methods:
            solve_pose(scene, w.tip, w.heading, w.target, needle, planner=m, seed=config.seed,
                       budget_s=config.vana_budget_s if m == "ompl-vana" else None)
    for pose in (progress(poses, total=len(poses), desc="poses") if progress else poses):
        found = []
        for m in methods:
            budget = config.vana_budget_s if m == "ompl-vana" else None
            res = solve_pose(scene, pose.tip, pose.heading, pose.target, needle, planner=m, seed=config.seed,
                             budget_s=budget)
            found.append(_row(m, pose, res))
        shortest = min((r["length_mm"] for r in found if r["success"]), default=None)
        for r in found:
            r["length_ratio"] = r["length_mm"] / shortest if r["success"] else None
        rows += found
    summary = summarise(rows, methods)
    summary["config"] = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(config).items()}
    summary["preoperative"] = preop
    summary["wall_s"] = time.perf_counter() - t0
    write_csv(out / "results.csv", COLUMNS, rows)
    write_json(out / "summary.json", json_safe(summary))
    write_text(out / "report.md", render_report(summary, methods))
    return summary


def _ms(v) -> str:
    return "—" if v is None else f"{1000 * v:.1f}"


def render_report(summary: dict, methods) -> str:
    cfg = summary["config"]
    lines = ["# Replanning from mid-insertion poses", "",
             f"{len([p for p in summary['preoperative'].values() if p['feasible']])} pre-operative paths "
             f"(entry radius 0); poses at {', '.join(f'{100 * d:g} %' for d in cfg['depths'])} of the depth, "
             f"{cfg['per_depth']} per depth, displaced {cfg['offset_mm'][0]:g}–{cfg['offset_mm'][1]:g} mm and "
             f"turned {cfg['turn_deg'][0]:g}–{cfg['turn_deg'][1]:g}°; one process, one core; "
             f"ompl-vana budget {cfg['vana_budget_s']:g} s.", "",
             "| method | poses | success | unreachable | not found | first verified ms (median / p95) | "
             "returned ms (median / p95) | length / shortest | d_min mm |",
             "|---|---|---|---|---|---|---|---|---|"]
    for m in methods:
        s = summary[m]
        fv, tt = s["seconds_first_verified"], s["seconds_total"]
        rate = "—" if s["success_rate"] is None else f"{100 * s['success_rate']:.0f} %"
        ratio = "—" if s["length_ratio_median"] is None else f"{s['length_ratio_median']:.3f}"
        dmin = "—" if s["d_min_median_mm"] is None else f"{s['d_min_median_mm']:.2f}"
        lines.append(f"| {m} | {s['poses']} | {rate} | {s['failures']['unreachable']} | {s['failures']['not_found']} "
                     f"| {_ms(fv['median'])} / {_ms(fv['p95'])} | {_ms(tt['median'])} / {_ms(tt['p95'])} "
                     f"| {ratio} | {dmin} |")
    if "ksv" in summary:
        k = summary["ksv"]
        lines += ["", f"ksv: {k['single_arc_free_poses']} poses had a free single arc; paths by stage: "
                      + ", ".join(f"{n} {s}" for s, n in k["stages"].items()) + "."]
    if "vana_over_ksv_seconds" in summary:
        v = summary["vana_over_ksv_seconds"]
        if v["median"] is not None:
            lines += ["", f"Time ratio ompl-vana / ksv on the poses both solved (n = {v['poses']}): median "
                          f"{v['median']:.1f}× to the returned path, {v['first_verified_median']:.1f}× to the first "
                          "verified one (Vana stops at its first solution)."]
    lines += ["", "Targets (issue): median ≤ 50 ms to the first verified path, ≤ 150 ms to the returned one, "
                  "p95 ≤ 300 ms. Times are wall seconds of the call, the scene loaded before, kernels warmed.", ""]
    return "\n".join(lines)


__all__ = ["ReplanConfig", "run_replan_bench", "poses_on_path", "summarise", "render_report"]
