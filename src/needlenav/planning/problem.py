"""The planner interface shared by the KSV planner and every baseline (after OMPL's split).

A planner is given a :class:`PlanningProblem` — the scene (clearance field, workspace),
one entry point, the target and the needle — and a random generator, and returns one
:class:`PathResult`: the path it proposes for that entry point. It raises
:class:`~needlenav.errors.NoFeasiblePathError` with a reason when it finds none. The
pipeline, not the planner, verifies every returned path against the hard constraints
(CONTRACTS §2), computes the metrics and ranks the entry area.

Planners are chosen by name through :func:`get_planner`; the table maps names to the
module and class that implement them, so a planner's dependencies (OMPL, numba) are
imported only when it is used.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from ..errors import BadInputError
from ..scene import Scene

KMAX_RANGE = (0.0, 1.0)  # mm^-1, open below, closed above (CONTRACTS §3)
DIAMETER_RANGE = (0.0, 20.0)  # mm, open below, closed above


@dataclass(frozen=True)
class NeedleSpec:
    """The needle as the planner sees it: maximum curvature (mm^-1) and diameter (mm)."""

    kmax_per_mm: float = 0.014
    diameter_mm: float = 2.5

    def __post_init__(self):
        k, d = float(self.kmax_per_mm), float(self.diameter_mm)
        if not (np.isfinite(k) and KMAX_RANGE[0] < k <= KMAX_RANGE[1]):
            raise BadInputError(f"--kmax must lie in (0, 1] mm^-1, got {self.kmax_per_mm}")
        if not (np.isfinite(d) and DIAMETER_RANGE[0] < d <= DIAMETER_RANGE[1]):
            raise BadInputError(f"--diameter must lie in (0, 20] mm, got {self.diameter_mm}")

    @property
    def radius_mm(self) -> float:
        return self.diameter_mm / 2.0

    @property
    def min_bend_radius_mm(self) -> float:
        return 1.0 / self.kmax_per_mm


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


# name -> (module, class). Modules are imported lazily so optional extras stay optional.
PLANNER_TABLE: dict[str, tuple[str, str]] = {
    "ksv": ("needlenav.planning.planners.ksv", "KSVPlanner"),
    "ellipsoidal": ("needlenav.planning.planners.ellipsoidal", "EllipsoidalPlanner"),
    "rg-rrt": ("needlenav.planning.planners.rg_rrt", "RGRRTPlanner"),
    "astar": ("needlenav.planning.planners.astar", "AStarPlanner"),
    "ompl-rrtstar": ("needlenav.planning.planners.ompl_peers", "OMPLRRTStarPlanner"),
    "ompl-bitstar": ("needlenav.planning.planners.ompl_peers", "OMPLBITStarPlanner"),
    "ompl-informed-rrtstar": ("needlenav.planning.planners.ompl_peers", "OMPLInformedRRTStarPlanner"),
    "ompl-vana": ("needlenav.planning.planners.ompl_peers", "OMPLVanaPlanner"),
}


def get_planner(name: str, **options) -> Planner:
    """The planner called ``name`` (see PLANNER_TABLE), built with ``options``."""
    if name not in PLANNER_TABLE:
        raise BadInputError(f"unknown planner {name!r}; choose one of {', '.join(PLANNER_TABLE)}")
    module_name, class_name = PLANNER_TABLE[name]
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise BadInputError(f"planner {name!r} needs an optional dependency that is missing: {exc}") from None
    return getattr(module, class_name)(**options)
