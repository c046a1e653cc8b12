"""Entry area -> entry points -> a path per entry point (in parallel) -> verified, ranked Plan.

::

    from needlenav.scene.mni import load_mni_scene
    from needlenav.planning.pipeline import plan_entry_area
    plan = plan_entry_area(load_mni_scene(), entry=(-38.5, 21, 57), target=(-12, -14, -6))

Steps (thesis Fig. 3.1):

1. check the query (target inside the volume and the workspace with surface clearance
   >= 0, entry != target, radius >= 0, max_entries >= 1) — BadInputError otherwise;
2. entry points: :func:`needlenav.scene.entry.entry_points` (snap EP0, free surface
   points within the radius, farthest-point decimation; its rng is ``seed``);
3. one child seed per entry point, ``SeedSequence(seed).spawn(N)[i]``, so entry point i
   gets the same random stream whatever the number of workers;
4. the planner chosen by name (:func:`needlenav.planning.registry.get_planner`) plans each
   entry point, in ``workers`` processes (``workers=1`` runs in this process); the scene
   goes to each worker once (pool initialiser), not once per task;
5. every returned path is verified again and measured (:func:`.evaluate.evaluate`:
   :func:`.verify.verify_path`, :func:`.metrics.path_metrics`) — a path that fails is a
   failure with its reason, never a candidate;
6. candidates ranked by F_cost (A*, whose cost is not judged: by length; ties: entry index),
   failures kept with their reasons.

Entry points run as jobs of :func:`needlenav.jobs.runner.run_jobs` (``serial`` for one
worker, else ``process`` with forked workers that inherit the scene — warmed up first,
:func:`.warm.warm_up`, so that no worker loads the compiled kernels or builds the
exact-clearance index again — and build each planner on their first job of it (the
plan's settings travel with its jobs, so a warm :class:`PlanningPool` serves many plans).
A worker process that dies (a crash in compiled code, the out-of-memory killer, a signal)
ends the plan with a :class:`WorkerDiedError` that names the entry point that worker was
planning (the runner hands each worker one job at a time, so it knows); Ctrl-C or an error
terminates the workers at once.
"""

from __future__ import annotations

import contextlib
import time
from typing import Callable

import numpy as np

from ..errors import BadInputError
from ..jobs import runner
from ..scene.entry import entry_points
from .evaluate import Evaluation, evaluate
from .metrics import CostWeights
from .plan import Candidate, Failure, Plan
from .problem import NeedleSpec, PlanningProblem
from .registry import get_planner
from .warm import warm_up

_WORKER: dict = {}  # what every job of a plan shares: set once per worker by _init_worker


class WorkerDiedError(runner.WorkerDiedError):
    """A worker process died while planning; ``entry_indices``/``entries``: what it was planning."""

    def __init__(self, died: runner.WorkerDiedError):
        self.entry_indices = tuple(int(job[0]) for job in died.jobs)
        self.entries = tuple(tuple(float(v) for v in job[1]) for job in died.jobs)
        where = ", ".join(f"{i} at {_fmt(e)}" for i, e in zip(self.entry_indices, self.entries))
        what = "entry point" if len(self.entries) == 1 else "one of the entry points"
        message = (f"a worker process died{runner.exit_text(died.exitcode)} while planning {what} {where}; "
                   "the plan was abandoned") if where else f"{died.args[0]}; the plan was abandoned"
        super().__init__(died.jobs, died.indices, died.exitcode, message)


def _fmt(p) -> str:
    return "(" + ", ".join(f"{float(v):g}" for v in p) + ")"


def _as_point(value, what: str) -> np.ndarray:
    p = np.asarray(value, dtype=float)
    if p.shape != (3,):
        raise BadInputError(f"{what} must have three coordinates X,Y,Z, got {np.shape(value)}")
    if not np.all(np.isfinite(p)):
        raise BadInputError(f"{what} must be finite, got {_fmt(p)}")
    return p


def check_query(scene, entry, target, needle: NeedleSpec, entry_radius_mm: float, max_entries: int):
    """Validate a planning query; returns (entry, target) as ndarray(3). Raises BadInputError."""
    entry = _as_point(entry, "the entry point")
    target = _as_point(target, "the target")
    r = float(entry_radius_mm)
    if not np.isfinite(r) or r < 0:
        raise BadInputError(f"entry_radius_mm must be a finite number >= 0 mm, got {entry_radius_mm!r}")
    if isinstance(max_entries, bool) or int(max_entries) != max_entries or int(max_entries) < 1:
        raise BadInputError(f"max_entries must be an integer >= 1, got {max_entries!r}")
    if not bool(scene.obstacles.contains(target)):
        raise BadInputError(f"the target {_fmt(target)} lies outside the image volume")
    if not bool(scene.inside_workspace(target[None])[0]):
        raise BadInputError(f"the target {_fmt(target)} lies outside the brain mask")
    label = int(scene.obstacles.sample_nearest(target))
    if label != 0:  # checked apart: with voxels coarser than 2r/sqrt(3) a point inside can read clearance >= 0
        name = scene.labels.get(str(label), f"label {label}")
        raise BadInputError(f"the target {_fmt(target)} lies inside an obstacle ({name!r}, label {label}): "
                            "no surface clearance")
    sc = float(scene.surface_clearance(target[None], needle.radius_mm)[0])  # exact (CONTRACTS §2)
    if sc < 0:
        raise BadInputError(f"the target {_fmt(target)} has surface clearance {sc:.2f} mm < 0 "
                            f"(it is within {needle.radius_mm:g} mm, the needle radius, of an obstacle)")
    if np.linalg.norm(entry - target) < 1e-6:
        raise BadInputError(f"the entry point {_fmt(entry)} and the target are the same point")
    return entry, target


def _init_worker(scene):
    _WORKER.clear()
    _WORKER.update(scene=scene, planners={})


def _plan_one(job: tuple) -> Evaluation:
    """Plan, verify and measure one entry point ``(index, entry, seed_seq, settings)`` inside a
    worker; ``settings`` = (planner name, planner options, needle, target, cost weights)."""
    _, entry, seed_seq, (name, options, needle, target, cost) = job
    w = _WORKER
    key = (name, repr(sorted(options.items())))  # a warm pool's worker builds each planner once
    if key not in w["planners"]:
        w["planners"][key] = get_planner(name, **options)
    problem = PlanningProblem(w["scene"], np.asarray(entry, float), np.asarray(target, float), needle)
    return evaluate(problem, w["planners"][key], np.random.default_rng(seed_seq), cost)


class PlanningPool:
    """Warm worker processes for many plans on one scene in one process (the API, the closed loop).

    ``with PlanningPool(scene, workers=2) as pool: plan_entry_area(scene, ..., pool=pool)``.
    The workers fork once, after :func:`.warm.warm_up`, and inherit the scene and the loaded
    kernels; each plan's settings travel with its jobs, so one pool serves any planner,
    needle and target on that scene, and a plan on it equals the same plan with
    ``workers=N`` or ``workers=1`` (every entry point has its own seed). A plan that is
    interrupted or fails closes the pool (the runner terminates its workers).
    """

    def __init__(self, scene, workers: int = 2, needle: NeedleSpec | None = None):
        warm_up(scene, needle)
        self.scene = scene
        self.workers = max(1, int(workers))
        self._pool = runner.WorkerPool(self.workers, initializer=_init_worker, initargs=(scene,),
                                       start_method="fork")

    def run(self, jobs):
        return self._pool.run(_plan_one, jobs)

    def close(self) -> None:
        self._pool.close()

    def __enter__(self) -> "PlanningPool":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def plan_entry_area(scene, entry, target, needle: NeedleSpec | None = None, *, entry_radius_mm: float = 10.0,
                    max_entries: int = 20, planner: str = "ksv", seed: int = 0, workers: int = 1,
                    planner_options: dict | None = None, cost: CostWeights = CostWeights(),
                    on_progress: Callable[[int, int], None] | None = None,
                    entry_points_override: np.ndarray | None = None, pool: PlanningPool | None = None) -> Plan:
    """Plan every entry point of an entry area; the ranked :class:`~.plan.Plan`.

    ``entry``: EP0, world RAS mm; ``target``: TP; ``seed``: one integer for the whole
    plan; ``workers``: processes (1 = this process); ``on_progress(done, total)`` is
    called after each entry point; ``entry_points_override`` (ndarray(N,3)) skips the
    entry-area step (benchmarks); ``pool``: a :class:`PlanningPool` on this scene whose
    warm workers plan the entry points (``workers`` is then ignored).
    """
    if pool is not None and pool.scene is not scene:
        raise ValueError("the planning pool was started on another scene")
    t_start = time.perf_counter()
    needle = needle or NeedleSpec()
    planner_options = dict(planner_options or {})
    entry, target = check_query(scene, entry, target, needle, entry_radius_mm, max_entries)
    get_planner(planner, **planner_options)  # unknown name -> BadInputError before any work
    if entry_points_override is None:
        eps = entry_points(scene, entry, entry_radius_mm, int(max_entries), needle.radius_mm, rng=seed)
    else:
        eps = np.asarray(entry_points_override, dtype=float).reshape(-1, 3)
    seeds = np.random.SeedSequence(int(seed)).spawn(len(eps))
    settings = (planner, planner_options, needle, target, cost)
    jobs = [(i, ep, seeds[i], settings) for i, ep in enumerate(eps)]
    workers = min(max(1, int(workers)), len(eps))
    results: list[Evaluation | None] = [None] * len(eps)
    if workers > 1 and pool is None:  # loaded once here and inherited by the forked workers
        warm_up(scene, needle)
    saved = dict(_WORKER)  # the serial backend initialises this process: restored afterwards
    try:
        # one worker: this process; else forked workers, so that the scene (clearance grid,
        # masks: ~100 MB for the built-in brain) is inherited instead of pickled to each. The
        # runner's default is spawn; fork is safe here because the planner is built in each
        # child and nothing but read-only arrays is shared with the parent.
        if pool is not None:
            stream = pool.run(jobs)
        else:
            stream = runner.run_jobs(_plan_one, jobs, backend="serial" if workers == 1 else "process",
                                     workers=workers, initializer=_init_worker, start_method="fork",
                                     initargs=(scene,))
        with contextlib.closing(stream):  # an error below stops the queued entry points too
            for done, ((index, *_), ev) in enumerate(stream, start=1):
                results[index] = ev
                if on_progress:
                    on_progress(done, len(eps))
    except runner.WorkerDiedError as died:
        raise WorkerDiedError(died) from None
    finally:
        _WORKER.clear()
        _WORKER.update(saved)
    return _assemble(scene, entry, target, needle, entry_radius_mm, planner, seed, eps, results, t_start)


def _assemble(scene, entry, target, needle, radius, planner, seed, eps, results, t_start) -> Plan:
    cands, fails, notes = [], [], []
    for i, (ep, ev) in enumerate(zip(eps, results)):
        ep = np.asarray(ep, float)
        if ev.ok:
            cands.append(Candidate(entry_index=i, entry=ep, target=target, points=ev.points, curve=ev.curve,
                                   metrics=ev.metrics, timing_s=ev.timing_s, info=ev.info))
            attempt = ev.info.get("attempt")
            if attempt and attempt != "ksv":
                notes.append(f"entry point {i}: search region {attempt}")
        else:
            reason = f"verification failed: {ev.reason}" if ev.failed_verification else ev.reason
            fails.append(Failure(entry_index=i, entry=ep, reason=reason, timing_s=ev.timing_s))
    # F_cost; a planner whose cost is not judged (A*) is ranked by length
    cands.sort(key=lambda c: (c.metrics["cost"] if c.metrics["cost"] is not None else c.metrics["length_mm"],
                              c.entry_index))
    vox = [float(v) for v in scene.obstacles.voxel_sizes]
    return Plan(
        query={"entry": [float(v) for v in entry], "entry_radius_mm": float(radius),
               "target": [float(v) for v in target], "planner": planner, "seed": int(seed)},
        needle={"kmax_per_mm": float(needle.kmax_per_mm), "diameter_mm": float(needle.diameter_mm)},
        scene={"source": str(scene.source), "brain": scene.brain_source, "labels": dict(scene.labels),
               "voxel_size_mm": vox},
        candidates=tuple(cands), failures=tuple(fails),
        timing_s={"total": time.perf_counter() - t_start}, notes=tuple(notes))
