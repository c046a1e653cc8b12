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
4. the planner chosen by name (:func:`needlenav.planning.problem.get_planner`) plans each
   entry point, in ``workers`` processes (``workers=1`` runs in this process); the scene
   goes to each worker once (pool initialiser), not once per task;
5. every returned path is verified again (:func:`..verify.verify_path`) — a path that
   fails is a failure with its reason, never a candidate — and measured
   (:func:`..metrics.path_metrics`);
6. candidates ranked by F_cost (ties: entry index), failures kept with their reasons.

A worker process that dies (a crash in compiled code, the out-of-memory killer, a
signal) breaks the process pool; the plan is then abandoned with a
:class:`WorkerDiedError` that names the entry point that worker was planning — each
worker writes its pid into a shared slot of the entry point it starts, and the dead one
is told apart from the pool's other workers (which the executor then terminates with
SIGTERM) by its exit code. When that cannot be decided, every entry point in flight is
named.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import os
import signal
import time
from typing import Callable

import numpy as np

from ..errors import BadInputError, NeedlenavError, NoFeasiblePathError
from .cost import CostWeights
from .metrics import path_metrics
from .plan import Candidate, Failure, Plan
from .problem import NeedleSpec, PlanningProblem, get_planner
from .verify import verify_path

_WORKER: dict = {}


class WorkerDiedError(NeedlenavError):
    """A worker process died while planning; ``entry_indices``/``entries``: what it was planning."""

    def __init__(self, message: str, entry_indices: tuple, entries: tuple):
        super().__init__(message)
        self.entry_indices = entry_indices
        self.entries = entries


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
        raise BadInputError(f"--entry-radius must be a finite number >= 0 mm, got {entry_radius_mm!r}")
    if isinstance(max_entries, bool) or int(max_entries) != max_entries or int(max_entries) < 1:
        raise BadInputError(f"--max-entries must be an integer >= 1, got {max_entries!r}")
    if not bool(scene.obstacles.contains(target)):
        raise BadInputError(f"the target {_fmt(target)} lies outside the image volume")
    if not bool(scene.inside_workspace(target[None])[0]):
        raise BadInputError(f"the target {_fmt(target)} lies outside the brain mask")
    sc = float(scene.surface_clearance(target[None], needle.radius_mm)[0])
    if sc < 0:
        raise BadInputError(f"the target {_fmt(target)} has surface clearance {sc:.2f} mm < 0 "
                            f"(it is within {needle.radius_mm:g} mm, the needle radius, of an obstacle)")
    if np.linalg.norm(entry - target) < 1e-6:
        raise BadInputError(f"the entry point {_fmt(entry)} and the target are the same point")
    return entry, target


def _init_worker(scene, planner_name, planner_options, needle, target, cost, started=None):
    _WORKER.update(scene=scene, planner=get_planner(planner_name, **planner_options), needle=needle,
                   target=target, cost=cost, started=started)


def _plan_one(index: int, entry: np.ndarray, seed_seq: np.random.SeedSequence) -> dict:
    """Plan, verify and measure one entry point inside a worker. Plain data out."""
    w = _WORKER
    if w.get("started") is not None:
        w["started"][index] = os.getpid()  # so a death of this process can be traced to this entry point
    problem = PlanningProblem(w["scene"], np.asarray(entry, float), np.asarray(w["target"], float), w["needle"])
    planner = w["planner"]
    t0 = time.perf_counter()
    if np.linalg.norm(problem.entry - problem.target) < 1e-6:
        return {"index": index, "entry": entry, "ok": False, "reason": "entry point coincides with the target",
                "timing_s": {"total": 0.0}}
    try:
        result = planner.plan(problem, np.random.default_rng(seed_seq))
    except NoFeasiblePathError as exc:
        return {"index": index, "entry": entry, "ok": False, "reason": str(exc),
                "timing_s": {"total": time.perf_counter() - t0}}
    timing = dict(result.timing_s)
    timing.setdefault("total", time.perf_counter() - t0)
    ok, why = verify_path(problem, result.points, result.curve, check_curvature=planner.curvature_bounded)
    if not ok:
        return {"index": index, "entry": entry, "ok": False, "reason": f"verification failed: {why}",
                "timing_s": timing}
    metrics = path_metrics(problem, result.points, result.curve, w["cost"])
    return {"index": index, "entry": entry, "ok": True, "points": np.asarray(result.points, float),
            "curve": result.curve, "metrics": metrics, "timing_s": timing, "info": dict(result.info)}


def plan_entry_area(scene, entry, target, needle: NeedleSpec | None = None, *, entry_radius_mm: float = 10.0,
                    max_entries: int = 20, planner: str = "ksv", seed: int = 0, workers: int = 1,
                    planner_options: dict | None = None, cost: CostWeights = CostWeights(),
                    on_progress: Callable[[int, int], None] | None = None,
                    entry_points_override: np.ndarray | None = None) -> Plan:
    """Plan every entry point of an entry area; the ranked :class:`~.plan.Plan`.

    ``entry``: EP0, world RAS mm; ``target``: TP; ``seed``: one integer for the whole
    plan; ``workers``: processes (1 = this process); ``on_progress(done, total)`` is
    called after each entry point; ``entry_points_override`` (ndarray(N,3)) skips the
    entry-area step (benchmarks).
    """
    t_start = time.perf_counter()
    needle = needle or NeedleSpec()
    planner_options = dict(planner_options or {})
    entry, target = check_query(scene, entry, target, needle, entry_radius_mm, max_entries)
    get_planner(planner, **planner_options)  # unknown name -> BadInputError before any work
    if entry_points_override is None:
        from ..scene.entry import entry_points

        eps = entry_points(scene, entry, entry_radius_mm, int(max_entries), needle.radius_mm, rng=seed)
    else:
        eps = np.asarray(entry_points_override, dtype=float).reshape(-1, 3)
    seeds = np.random.SeedSequence(int(seed)).spawn(len(eps))
    init_args = (scene, planner, planner_options, needle, target, cost)
    results: list[dict] = [None] * len(eps)
    done = 0
    workers = max(1, int(workers))
    if workers == 1 or len(eps) == 1:
        saved = dict(_WORKER)
        try:
            _init_worker(*init_args)
            for i, ep in enumerate(eps):
                results[i] = _plan_one(i, ep, seeds[i])
                done += 1
                if on_progress:
                    on_progress(done, len(eps))
        finally:
            _WORKER.clear()
            _WORKER.update(saved)
    else:
        ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context()
        started = ctx.Array("q", len(eps), lock=False)  # pid of the worker that started entry i (0: none)
        with cf.ProcessPoolExecutor(max_workers=min(workers, len(eps)), mp_context=ctx,
                                    initializer=_init_worker, initargs=(*init_args, started)) as pool:
            futures = {pool.submit(_plan_one, i, ep, seeds[i]): i for i, ep in enumerate(eps)}
            try:
                for fut in cf.as_completed(futures):
                    res = fut.result()
                    results[res["index"]] = res
                    done += 1
                    if on_progress:
                        on_progress(done, len(eps))
            except cf.process.BrokenProcessPool:
                raise _worker_died(pool, futures, started, results, eps) from None
    return _assemble(scene, entry, target, needle, entry_radius_mm, planner, seed, results, t_start)


def _worker_died(pool, futures, started, results, eps) -> WorkerDiedError:
    """The error for a broken pool, naming the entry point(s) the dead worker was planning."""
    for fut, i in futures.items():  # results that arrived before the break are not in doubt
        if results[i] is None and fut.done() and not fut.cancelled() and fut.exception() is None:
            results[i] = fut.result()
    in_flight = [i for i in range(len(eps)) if started[i] and results[i] is None]
    # exit codes of the pool's processes (a private attribute; without it every entry in flight is
    # named). The executor terminates the survivors and joins them on its own thread: wait for that.
    procs = dict(getattr(pool, "_processes", None) or {})
    for proc in procs.values():
        proc.join(timeout=5.0)
    codes = {pid: proc.exitcode for pid, proc in procs.items()}
    dead = [i for i in in_flight if codes.get(started[i]) not in (None, 0, -signal.SIGTERM)]
    named = dead or in_flight
    how = ""
    if len(dead) == 1:
        code = codes[started[dead[0]]]
        how = f" (killed by signal {-code})" if code < 0 else f" (exit code {code})"
    where = ", ".join(f"{i} at {_fmt(eps[i])}" for i in named) or "unknown"
    what = "entry point" if len(named) == 1 else "one of the entry points"
    return WorkerDiedError(f"a worker process died{how} while planning {what} {where}; the plan was abandoned",
                           tuple(named), tuple(tuple(float(v) for v in eps[i]) for i in named))


def _assemble(scene, entry, target, needle, radius, planner, seed, results, t_start) -> Plan:
    cands, fails, notes = [], [], []
    for r in results:
        if r["ok"]:
            cands.append(Candidate(entry_index=r["index"], entry=np.asarray(r["entry"], float), target=target,
                                   points=r["points"], curve=r["curve"], metrics=r["metrics"],
                                   timing_s=r["timing_s"], info=r["info"]))
            attempt = r["info"].get("attempt")
            if attempt and attempt != "ksv":
                notes.append(f"entry point {r['index']}: search region {attempt}")
        else:
            fails.append(Failure(entry_index=r["index"], entry=np.asarray(r["entry"], float), reason=r["reason"],
                                 timing_s=r["timing_s"]))
    cands.sort(key=lambda c: (c.metrics["cost"], c.entry_index))
    vox = [float(v) for v in scene.obstacles.voxel_sizes]
    return Plan(
        query={"entry": [float(v) for v in entry], "entry_radius_mm": float(radius),
               "target": [float(v) for v in target], "planner": planner, "seed": int(seed)},
        needle={"kmax_per_mm": float(needle.kmax_per_mm), "diameter_mm": float(needle.diameter_mm)},
        scene={"source": str(scene.source), "brain": scene.brain_source, "labels": dict(scene.labels),
               "voxel_size_mm": vox},
        candidates=tuple(cands), failures=tuple(fails),
        timing_s={"total": time.perf_counter() - t_start}, notes=tuple(notes))
