"""The jobs of `needlenav bench planning`: its settings, the job list and one job's run.

Jobs (one planner run each, all independent, each with its own seed):

- ``grid``: every method × query × entry point (the Fig. 3.7 comparison). Entry points come
  from :func:`needlenav.scene.entry.entry_points` (at most 20 per entry area, 5 with
  ``--quick``; the first is the free point nearest the area's centre EP0).
- ``t32``: Table 3.2 — 5 repetitions of the KSV planner (rep 1..5 in the seed) on entry area 1's
  centre; A* is deterministic and its ``grid`` row for that point is the reference.
- ``first``: the KSV planner stopped at its first verified path (``KSVParams(first_path=True)``:
  the chord, a closed-form arc, or the RRT*'s sol_1 with the EOP's first feasible NURBS) on
  each area's centre: our time to the first curvature-feasible path, beside OMPL's.

Every job's path is planned, verified and measured by :func:`needlenav.planning.evaluate.evaluate`
(curvature verified only for curvature-bounded planners): a path that fails verification is
a failure with the verifier's reason (``"verification: …"``). Metrics: CONTRACTS §3.

Seeds: a job's seed is ``SeedSequence([seed, method#, query#, entry#, rep, kind#])`` — a
function of what the job is, never of when or where it runs — so every backend gives the
same results (timing columns and the OMPL planners excepted: wall-clock budgets).
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from ...errors import BadInputError
from ...planning.evaluate import evaluate
from ...planning.problem import NeedleSpec, PlanningProblem
from ...planning.registry import PLANNER_TABLE, get_planner, missing_dependency
from ...scene.entry import entry_points
from ...scene.loading import load_scene

# the bench's methods, in the order that is part of every job's seed (never reorder)
METHODS = ("ksv", "ellipsoidal", "rg-rrt", "astar", "ompl-rrtstar", "ompl-bitstar",
           "ompl-informed-rrtstar", "ompl-vana", "ksv-thesis")
STRAIGHT_CHORD_TOLERANCE_MM = 1e-3  # a path no farther than this from the segment EP-TP is the straight chord
OMPL_METHODS = tuple(m for m in METHODS if PLANNER_TABLE[m][2] == "ompl")
KINDS = ("grid", "t32", "first")


@dataclass(frozen=True)
class BenchConfig:
    """What a run is; stored in DIR/bench_config.json so a resume cannot mix settings."""

    quick: bool = False
    queries: int = 10
    max_entries: int = 20
    ompl_budget_s: float = 2.0
    ksv_repetitions: int = 5
    seed: int = 0
    methods: tuple = METHODS
    scene: dict | None = None  # None: the built-in brain; else {"obstacles": path, "brain": path|None}
    query_list: tuple | None = None  # None: the built-in demo queries

    @classmethod
    def make(cls, quick: bool, **overrides) -> "BenchConfig":
        base = dict(queries=3, max_entries=5, ompl_budget_s=1.0) if quick else {}
        base.update(overrides)
        unknown = [m for m in base.get("methods", ()) if m not in PLANNER_TABLE]
        if unknown:
            raise BadInputError(f"unknown planner(s) {', '.join(map(repr, unknown))}; "
                                f"choose from {', '.join(PLANNER_TABLE)}")
        return cls(quick=quick, **base)

    def to_json(self) -> dict:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["methods"] = list(self.methods)
        d["query_list"] = list(self.query_list) if self.query_list is not None else None
        return d


# ---------------------------------------------------------------- one job (runs in a worker)

_SCENES: dict = {}  # per-process cache of loaded scenes (read-only; never changes a result)


def load_bench_scene(spec: dict | None):
    """The scene of a run (``BenchConfig.scene``), loaded once per process."""
    key = json.dumps(spec, sort_keys=True)
    if key not in _SCENES:
        _SCENES[key] = load_scene(builtin="mni") if spec is None else load_scene(
            obstacles=spec["obstacles"], brain=spec.get("brain"))
    return _SCENES[key]


def run_job(job: dict) -> dict:
    """Run one job (a plain dict, picklable); return its record (a plain dict)."""
    scene = load_bench_scene(job["scene"])
    problem = PlanningProblem(scene, np.asarray(job["entry"], float), np.asarray(job["target"], float), NeedleSpec())
    options = dict(job.get("options") or {})
    if job["kind"] == "first":  # the planner's first-path mode: stopped at its first verified path
        options["first_path"] = True
    planner = get_planner(job["method"], **options)
    ev = evaluate(problem, planner, np.random.default_rng(np.random.SeedSequence(job["seed_key"])))
    record = {k: job[k] for k in ("key", "kind", "method", "query", "entry_index", "rep", "entry")}
    if not ev.ok:
        reason = f"verification: {ev.reason}" if ev.failed_verification else ev.reason
        record.update(success=False, reason=reason, metrics=None, seconds=ev.timing_s)
        return record
    record.update(success=True, reason="", metrics=ev.metrics, seconds=ev.timing_s, info=_jsonable(ev.info),
                  straight_chord=is_straight_chord(ev.points))
    return record


def is_straight_chord(points: np.ndarray) -> bool:
    """Does the path lie on the segment from its first to its last point (within STRAIGHT_CHORD_TOLERANCE_MM)?"""
    pts = np.asarray(points, float)
    axis = pts[-1] - pts[0]
    axis = axis / np.linalg.norm(axis)
    rel = pts - pts[0]
    off = rel - np.outer(rel @ axis, axis)
    return bool(np.max(np.linalg.norm(off, axis=1)) <= STRAIGHT_CHORD_TOLERANCE_MM)


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return obj if isinstance(obj, (str, int, float, bool, type(None))) else repr(obj)


# ---------------------------------------------------------------- the job list (parent)


def available_methods(methods) -> list[str]:
    """``methods`` without those whose optional dependency (OMPL) is not installed."""
    return [m for m in methods if missing_dependency(m) is None]


def make_jobs(config: BenchConfig, scene, queries: list[dict]) -> tuple[list[dict], dict]:
    """All jobs of a run and the entry points per query (``{name: ndarray(N,3)}``)."""
    needle = NeedleSpec()
    methods = available_methods(config.methods)
    jobs, entries = [], {}
    for qi, q in enumerate(queries):
        pts = entry_points(scene, np.asarray(q["entry"], float), q["entry_radius_mm"], config.max_entries,
                           needle.radius_mm, rng=config.seed)
        entries[q["name"]] = pts
        for method in methods:
            options = {"budget_s": config.ompl_budget_s} if method in OMPL_METHODS else {}
            for ei, ep in enumerate(pts):
                jobs.append(_job("grid", method, q, qi, ei, ep, 0, config, options))
        if "ksv" in methods and not config.quick:
            jobs.append(_job("first", "ksv", q, qi, 0, pts[0], 0, config, {}))
            if qi == 0:
                for rep in range(config.ksv_repetitions):
                    jobs.append(_job("t32", "ksv", q, qi, 0, pts[0], rep + 1, config, {}))
    return jobs, entries


def _job(kind, method, q, qi, ei, ep, rep, config, options) -> dict:
    return {"key": f"{kind}|{method}|{q['name']}|{ei}|{rep}", "kind": kind, "method": method,
            "query": q["name"], "entry_index": int(ei), "rep": int(rep),
            "entry": [float(v) for v in ep], "target": [float(v) for v in q["target"]],
            "scene": config.scene, "options": options,
            "seed_key": [int(config.seed), METHODS.index(method), int(qi), int(ei), int(rep), KINDS.index(kind)]}
