"""The ellipsoidal baseline: Favaro et al. 2018b as described in thesis §3.2.2 and §3.4.2.

Raw paths come from the *same* RRT* as the KSV planner, with the same safety margin while
searching (1 mm, ramped with slope 0.2 from EP and TP; ``validity.FreeSpace``), (:func:`~needlenav.planning.rrt_star.
grow_raw_paths`: 1.3 mm grid samples in random order, 40 mm maximum edge, TP offered with
probability 10 %, at most 1000 samples, every shorter EP→TP path recorded as sol_j, at most
N_sol^max = 20); only the sample region differs: an ellipsoid with foci EP and TP
(:class:`~needlenav.planning.search_volume.EllipsoidRegion`, |q−EP| + |q−TP| ≤ 2a,
a = √(b² + (D/2)²)) whose minor semi-axis b starts at 10 mm and is multiplied by k = 1.5
whenever

    N_v = 5 · k · N_reshape

vertices have been added to the graph since the last reshape without reaching TP
(N_reshape = number of reshapes so far + 1, so the first reshape comes after 7.5 → 8
vertices, then 15, 22.5, …; the thesis's N_reshape would make the first threshold 0).
Once TP is reached the ellipsoid is left as it is.

Reading of "minor axis from 10 mm": we take 10 mm as the *semi*-minor axis b₀. Favaro 2018b
also shrinks the region with the best length found; the thesis's description of the
baseline (§3.4.2) mentions only growth, and that is what is implemented.

Smoothing (Favaro 2018b): each raw path sol_j is interpolated by a cardinal spline through
its vertices (:mod:`needlenav.geometry.cardinal_spline`, tension 0, chord-length knots) and
kept when its curvature is ≤ k_max everywhere, its surface clearance ≥ 0 at points ≤ 0.25 mm
apart and it stays in the workspace. Among the kept curves the one of lowest F_cost
(thesis eq. of §3.3.4, the same cost the KSV planner ranks with) is returned.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ...errors import NoFeasiblePathError
from ...geometry.cardinal_spline import CardinalSpline
from ..metrics import path_cost
from ..problem import PathResult, PlanningProblem
from ..rrt_star import GridSampler, RRTStarParams, grow_raw_paths
from ..search_volume import EllipsoidRegion
from ..validity import FreeSpace

CHECK_SPACING_MM = 0.25


class GrowingEllipsoid:
    """Sample stream: the RRT*'s grid sampler over an ellipsoid that grows (see module doc)."""

    def __init__(self, problem: PlanningProblem, free, semi_minor_mm: float = 10.0, factor: float = 1.5,
                 spacing_mm: float = 1.3):
        self.factor = float(factor)
        self.region = EllipsoidRegion(np.asarray(problem.entry, float), np.asarray(problem.target, float),
                                      float(semi_minor_mm))
        self.sampler = GridSampler(problem, self.region, free, spacing_mm)
        self.reshapes = 0
        self._added_since = 0
        self._max_semi_minor = 0.5 * float(np.linalg.norm(np.subtract(*_box_of(problem.scene))))

    def threshold(self) -> float:
        """N_v = 5 · k · N_reshape with N_reshape = reshapes so far + 1."""
        return 5.0 * self.factor * (self.reshapes + 1)

    def draw(self, rng):
        point = self.sampler.draw(rng)
        while point is None and self.region.semi_minor_mm < self._max_semi_minor:
            self._grow()  # the current ellipsoid has run dry before TP was reached: grow it
            point = self.sampler.draw(rng)
        return point

    def _grow(self):
        self.region = self.region.grown(self.factor)
        self.sampler.set_region(self.region)
        self.reshapes += 1
        self._added_since = 0

    def notify(self, event) -> None:
        if event.goal_reached:
            return
        if event.added:
            self._added_since += 1
        if self._added_since >= self.threshold() and self.region.semi_minor_mm < self._max_semi_minor:
            self._grow()


def _box_of(scene):
    ijk = np.array(scene.obstacles.shape) - 1
    return scene.obstacles.voxel_to_world(np.zeros(3)), scene.obstacles.voxel_to_world(ijk)


@dataclass(frozen=True)
class EllipsoidalPlanner:
    """RRT* in a growing ellipsoid + cardinal-spline smoothing (Favaro 2018b)."""

    semi_minor_mm: float = 10.0
    growth: float = 1.5
    tension: float = 0.0
    max_samples: int = 1000
    max_solutions: int = 20
    search_margin_mm: float = 1.0  # the KSV planner's raw-path margin, so Table 3.3 compares regions only
    margin_slope: float = 0.2
    name: str = "ellipsoidal"
    curvature_bounded: bool = True

    def raw_paths(self, problem: PlanningProblem, rng) -> tuple[list[np.ndarray], dict]:
        """The raw paths sol_j (list of ndarray(K,3)) and search info."""
        free = FreeSpace(problem, self.search_margin_mm, self.margin_slope)
        stream = GrowingEllipsoid(problem, free, self.semi_minor_mm, self.growth)
        params = RRTStarParams(max_samples=self.max_samples, max_solutions=self.max_solutions)
        sols = grow_raw_paths(problem, stream, rng, params, free)
        return sols, {"reshapes": stream.reshapes, "semi_minor_mm": stream.region.semi_minor_mm}

    def plan(self, problem: PlanningProblem, rng) -> PathResult:
        rng = np.random.default_rng(rng)
        t0 = time.perf_counter()
        sols, info = self.raw_paths(problem, rng)
        t_raw = time.perf_counter() - t0
        if not sols:
            raise NoFeasiblePathError(f"ellipsoidal: the RRT* found no raw path "
                                      f"(ellipsoid grown {info['reshapes']} times)")
        kmax, r = problem.needle.kmax_per_mm, problem.needle.radius_mm
        best, best_cost, reasons = None, np.inf, {"curvature": 0, "clearance": 0}
        for sol in sols:
            pts, kappa = CardinalSpline.through(sol, self.tension).evaluate(CHECK_SPACING_MM)
            if kappa.max() > kmax:
                reasons["curvature"] += 1
                continue
            if not problem.scene.is_free(pts, r).all():
                reasons["clearance"] += 1
                continue
            cost = float(path_cost(problem, pts, float(kappa.max())))  # F_cost with the KSV planner's weights
            if cost < best_cost:
                best, best_cost = (pts, kappa), cost
        if best is None:
            raise NoFeasiblePathError(
                f"ellipsoidal: none of the {len(sols)} cardinal-spline paths is feasible "
                f"({reasons['curvature']} over k_max, {reasons['clearance']} too close to an obstacle)")
        t_total = time.perf_counter() - t0
        pts, kappa = best
        info.update(raw_paths=len(sols), spline_k_max_per_mm=float(kappa.max()))
        return PathResult(points=pts, curve=None,
                          timing_s={"raw_paths": t_raw, "smoothing": t_total - t_raw, "total": t_total}, info=info)
