"""The metrics of a path (CONTRACTS §3; thesis §3.4.2).

- ``length_mm``: length of the polyline through ``points`` (spacing <= 0.5 mm; for a
  NURBS its chord error is below 1e-4 mm);
- ``normalized_length_pct`` l_hat = 100 (length - |TP - EP|) / |TP - EP|;
- ``d_min_mm``, ``d_mean_mm``: minimum and mean surface clearance over ``points``;
- ``k_max_per_mm``: largest curvature of the curve (true curvature of the NURBS every
  0.1 mm; Menger curvature of the points for a planner without a curve);
- ``cost``: F_cost (:mod:`needlenav.planning.cost`).
"""

from __future__ import annotations

import numpy as np

from .cost import CostWeights, f_cost
from .problem import PlanningProblem
from .verify import path_curvature

METRIC_KEYS = ("length_mm", "normalized_length_pct", "d_min_mm", "d_mean_mm", "k_max_per_mm", "cost")


def path_metrics(problem: PlanningProblem, points: np.ndarray, curve=None,
                 weights: CostWeights = CostWeights()) -> dict:
    """dict of the six metrics (floats) for one path."""
    pts = np.asarray(points, dtype=float)
    length = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum())
    l_min = float(np.linalg.norm(np.asarray(problem.target) - np.asarray(problem.entry)))
    sc = problem.scene.surface_clearance(pts, problem.needle.radius_mm)
    d_min, d_mean = float(sc.min()), float(sc.mean())
    k_max = float(np.max(path_curvature(pts, curve)))
    cost = f_cost(d_min, d_mean, length, l_min, k_max, problem.needle.kmax_per_mm, weights)
    return {
        "length_mm": length,
        "normalized_length_pct": 100.0 * (length - l_min) / l_min,
        "d_min_mm": d_min,
        "d_mean_mm": d_mean,
        "k_max_per_mm": k_max,
        "cost": cost,
    }
