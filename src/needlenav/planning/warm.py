"""Warm a process up for planning: what its first plan would otherwise pay, outside its clock.

:func:`warm_up` builds the scene's exact-clearance structure (``Scene.surface_clearance``
builds its KD-tree on first use) and loads the compiled kernels (numba, ``cache=True``:
loaded from the cache, or compiled once, on their first call) of the free test, the
RRT*'s tree and the EOP. A cold process pays ~0.5-2 s for these, which no budget can
interrupt. Callers: the planning pipeline, once in the parent before it forks its
workers (so that they inherit everything instead of each loading it again); planning
from a pose (an intra-operative caller warms up once, when the scene is loaded, so its
``timing_s.total`` excludes it like the scene's loading).
"""

from __future__ import annotations

import numpy as np

from .problem import NeedleSpec, PlanningProblem


def warm_up(scene, needle: NeedleSpec | None = None) -> None:
    """Load the kernels and build the scene's lazy structures for ``needle`` (default NeedleSpec())."""
    from .eop import EOPParams, Evaluator, control_polygon
    from .rrt_star import RRTStarParams, grow_raw_paths
    from .validity import FreeSpace

    needle = needle or NeedleSpec()
    lo, hi = scene.workspace_box
    c = (np.asarray(lo) + np.asarray(hi)) / 2.0
    scene.surface_clearance(c[None], needle.radius_mm)
    problem = PlanningProblem(scene, c, c + 1.0, needle)
    for margin in (0.0, 1.0):
        free = FreeSpace(problem, margin, 0.2)
        free.points_free(np.array([[c, c + 0.5]]))
        free.points_free(c[None], np.zeros(1))
        free.edges_free(c[None], (c + 1.0)[None], 0.5)
        free.point_free(*c)
    grow_raw_paths(problem, _OneSample(c + 0.5), 0, RRTStarParams(max_samples=2), FreeSpace(problem))
    ev = Evaluator(problem, control_polygon(np.stack([c, c + 1.0])), EOPParams(), FreeSpace(problem, 0.5, 0.2))
    ev.evaluate(np.ones((1, ev.n)))


class _OneSample:
    """A sample stream of one point (enough to call the RRT*'s compiled iterations once)."""

    def __init__(self, point):
        self.point = np.asarray(point, dtype=float)

    def draw(self, rng):
        point, self.point = self.point, None
        return point

    def notify(self, event) -> None:
        pass
