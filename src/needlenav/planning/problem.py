"""The planner interface shared by the KSV planner and every baseline (after OMPL's split).

A planner is given a :class:`PlanningProblem` — the scene (clearance field, workspace),
one entry point, the target and the needle — and a random generator, and returns one
:class:`PathResult`: the path it proposes for that entry point. It raises
:class:`~needlenav.errors.NoFeasiblePathError` with a reason when it finds none. The
caller, not the planner, verifies every returned path against the hard constraints
(CONTRACTS §2) and computes the metrics (:func:`needlenav.planning.evaluate.evaluate`, used
by the pipeline, which ranks the entry area, and by the planning benchmark).

Planners are chosen by name through :func:`needlenav.planning.registry.get_planner`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from ..errors import BadInputError
from ..scene import Scene

KMAX_RANGE = (0.0, 1.0)  # mm^-1, open below, closed above (CONTRACTS §3)
DIAMETER_RANGE = (0.0, 20.0)  # mm, open below, closed above
_NEEDLE_LIMITS = {"kmax_per_mm": (KMAX_RANGE, "mm^-1"), "diameter_mm": (DIAMETER_RANGE, "mm")}


def check_needle_value(field: str, value, name: str | None = None) -> float:
    """``value`` as a float when it is a valid needle ``field`` ("kmax_per_mm": (0, 1] mm^-1,
    "diameter_mm": (0, 20] mm); otherwise a BadInputError that names ``name`` (default: the
    field; the command line passes its flag)."""
    (lo, hi), unit = _NEEDLE_LIMITS[field]
    v = float(value)
    if not (np.isfinite(v) and lo < v <= hi):
        raise BadInputError(f"{name or field} must lie in ({lo:g}, {hi:g}] {unit}, got {value}")
    return v


@dataclass(frozen=True)
class NeedleSpec:
    """The needle as the planner sees it: maximum curvature (mm^-1) and diameter (mm)."""

    kmax_per_mm: float = 0.014
    diameter_mm: float = 2.5

    def __post_init__(self):
        check_needle_value("kmax_per_mm", self.kmax_per_mm)
        check_needle_value("diameter_mm", self.diameter_mm)

    @property
    def radius_mm(self) -> float:
        return self.diameter_mm / 2.0


@dataclass(frozen=True, eq=False)
class PlanningProblem:
    """One entry point to one target through one scene with one needle (world RAS mm)."""

    scene: Scene
    entry: np.ndarray  # ndarray(3)
    target: np.ndarray  # ndarray(3)
    needle: NeedleSpec


@dataclass(frozen=True, eq=False)
class PathResult:
    """A planner's proposal for one entry point.

    ``points``: ndarray(N,3) dense centreline, entry first, target last, spacing <= 0.5 mm.
    ``curve``: the smooth curve behind it (a NURBS for the KSV planner), or None.
    ``timing_s``: seconds per stage (e.g. {"raw_paths": t, "optimisation": t}).
    ``info``: anything else worth reporting (number of raw paths, fallbacks taken, ...).
    """

    points: np.ndarray
    curve: object | None = None
    timing_s: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)


class Planner(Protocol):
    """What every planner provides."""

    name: str
    curvature_bounded: bool  # False for A*: judged on length and clearance only

    def plan(self, problem: PlanningProblem, rng: np.random.Generator) -> PathResult: ...
