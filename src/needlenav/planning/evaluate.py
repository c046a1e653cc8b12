"""Plan → verify → measure one entry point: what the pipeline and the planning benchmark both do.

:func:`evaluate` runs a planner on one :class:`~.problem.PlanningProblem`, verifies the
path it returns against the hard constraints (:func:`.verify.verify_path`, CONTRACTS §2;
curvature only for curvature-bounded planners) and measures it
(:func:`.metrics.path_metrics`, CONTRACTS §3). A path that fails verification is a failure
with the verifier's reason, never a result.

Timing is the caller's: ``timing_s["total"]`` is the wall time of ``planner.plan`` measured
here, for a success and for a failure alike (``cpu_total``: its CPU seconds, unless the
planner reports its own); a successful planner's own stage times
(``raw_paths``, ``optimisation``, ...) are kept beside it. A planner that fails reports no
stage times.

A planner that is not curvature-bounded (A*) gets ``k_max_per_mm`` and ``cost`` = None
("not judged", CONTRACTS §3): its polyline corners have no meaningful curvature.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ..errors import NoFeasiblePathError
from .metrics import CostWeights, path_metrics
from .problem import PlanningProblem
from .verify import verify_path


@dataclass(frozen=True, eq=False)
class Evaluation:
    """One entry point's outcome.

    ``ok``: a verified path (``points`` ndarray(N,3), ``curve``, ``metrics``, ``info``);
    otherwise ``reason`` says why not — the planner's reason, or the verifier's when
    ``failed_verification``. ``timing_s``: seconds (``total`` always).
    """

    ok: bool
    reason: str = ""
    failed_verification: bool = False
    points: np.ndarray | None = None
    curve: object | None = None
    metrics: dict | None = None
    timing_s: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)


def evaluate(problem: PlanningProblem, planner, rng: np.random.Generator,
             cost: CostWeights = CostWeights()) -> Evaluation:
    """Plan ``problem`` with ``planner`` (a :class:`~.problem.Planner`), verify and measure the path."""
    if np.linalg.norm(problem.entry - problem.target) < 1e-6:
        return Evaluation(False, "entry point coincides with the target", timing_s={"total": 0.0})
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        result = planner.plan(problem, rng)
    except NoFeasiblePathError as exc:
        return Evaluation(False, str(exc), timing_s={"total": time.perf_counter() - t0,
                                                     "cpu_total": time.process_time() - c0})
    timing = {k: float(v) for k, v in result.timing_s.items() if v is not None}
    timing["total"] = time.perf_counter() - t0
    timing.setdefault("cpu_total", time.process_time() - c0)
    check = verify_path(problem, result.points, result.curve, check_curvature=planner.curvature_bounded)
    if not check.ok:
        return Evaluation(False, check.reason, failed_verification=True, timing_s=timing)
    metrics = path_metrics(problem, result.points, result.curve, cost)
    if not planner.curvature_bounded:  # A*: curvature and F_cost not judged, as in the thesis (CONTRACTS §3)
        metrics.update(k_max_per_mm=None, cost=None)
    return Evaluation(True, points=np.asarray(result.points, float), curve=result.curve, metrics=metrics,
                      timing_s=timing, info=dict(result.info))
