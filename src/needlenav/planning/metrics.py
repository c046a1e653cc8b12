"""The metrics of a path (CONTRACTS §3; thesis §3.4.2) and the selection cost F_cost (§3.3.4).

- ``length_mm``: length of the polyline through ``points`` (spacing <= 0.5 mm; for a
  NURBS its chord error is below 1e-4 mm);
- ``normalized_length_pct`` l_hat = 100 (length - |TP - EP|) / |TP - EP|;
- ``d_min_mm``, ``d_mean_mm``: minimum and mean *exact* surface clearance
  (``Scene.surface_clearance``: distance to the nearest obstacle voxel centre - needle
  radius, CONTRACTS §2) over the polyline through ``points`` sampled every 0.1 mm
  (:func:`~needlenav.geometry.polyline.densify`, the samples :func:`.verify.verify_path`
  checks; the mean is over those samples, equally spaced within each segment), so d_min
  is the margin the verification saw;
- ``k_max_per_mm``: largest curvature of the curve (true curvature of the NURBS every
  0.1 mm; Menger curvature of the points for a planner without a curve);
- ``cost``: F_cost,

    F_cost = a / (d_min + d_bar) + b (l - l_min) / l_min + c k_max / k_PBN

with l_min = |TP - EP| and k_PBN the needle's maximum curvature.

Table 3.1's a, b, c are illegible, so we choose them so that one *clinically meaningful*
difference costs the same in each term: 1 mm more clearance around d_min + d_bar ~ 5 mm
(a/5 - a/6 = a/30), 1 % more length (0.01 b) and a curvature 10 % of k_PBN higher
(0.1 c). With b = 1 this gives **a = 0.3 mm, b = 1, c = 0.1**. A cost value compares
paths within one run only.

The thesis also names a safety margin d_safe that "linearly increases as the insertion
proceeds" without a legible slope. We do not fold it into F_cost (it would make a path's
cost depend on an arbitrary offset); it is the margin the KSV planner keeps while it
searches (:class:`needlenav.planning.validity.FreeSpace`): slope 0.2 mm/mm from the
entry and into the target, capped (1.0 mm in the raw-path search, 0.5 mm in the EOP),
which is what pushes d_min above the thesis's 0.19 mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import polyline
from .problem import PlanningProblem
from .verify import VERIFY_STEP_MM, path_curvature


@dataclass(frozen=True)
class CostWeights:
    a: float = 0.3  # mm
    b: float = 1.0
    c: float = 0.1


def f_cost(d_min_mm: float, d_mean_mm: float, length_mm: float, l_min_mm: float, k_max_per_mm: float,
           k_pbn_per_mm: float, weights: CostWeights = CostWeights()) -> float:
    """F_cost of one path (dimensionless)."""
    clearance = max(d_min_mm + d_mean_mm, 1e-6)
    return float(weights.a / clearance + weights.b * (length_mm - l_min_mm) / l_min_mm
                 + weights.c * k_max_per_mm / k_pbn_per_mm)


def _clearance_and_length(problem: PlanningProblem, pts: np.ndarray) -> tuple[float, float, float, float]:
    """(d_min, d_mean, length, l_min) of a path ndarray(N,3), mm: exact surface clearances over
    the polyline sampled every VERIFY_STEP_MM (0.1 mm)."""
    sc = problem.scene.surface_clearance(polyline.densify(pts, VERIFY_STEP_MM), problem.needle.radius_mm)
    length = float(polyline.length(pts))
    l_min = float(np.linalg.norm(np.asarray(problem.target) - np.asarray(problem.entry)))
    return float(sc.min()), float(sc.mean()), length, l_min


def path_cost(problem: PlanningProblem, points: np.ndarray, k_max_per_mm: float,
              weights: CostWeights = CostWeights()) -> float:
    """F_cost of a dense path (ndarray(N,3)) for ``problem``: exact clearances along it (0.1 mm)."""
    d_min, d_mean, length, l_min = _clearance_and_length(problem, np.asarray(points, dtype=float))
    return f_cost(d_min, d_mean, length, l_min, k_max_per_mm, problem.needle.kmax_per_mm, weights)


def path_metrics(problem: PlanningProblem, points: np.ndarray, curve=None,
                 weights: CostWeights = CostWeights()) -> dict:
    """dict of the six metrics (floats) for one path."""
    pts = np.asarray(points, dtype=float)
    d_min, d_mean, length, l_min = _clearance_and_length(problem, pts)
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
