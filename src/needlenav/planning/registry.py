"""The planners by name: one literal table, name -> (module, class, optional dependency).

:func:`get_planner` imports a planner's module only when that planner is asked for, so
an optional dependency (OMPL) is needed only by the planners that use it; when it is
missing, the BadInputError says what to install. The KSV planner and the baselines plug
into the same interface (:class:`~needlenav.planning.problem.Planner`).
"""

from __future__ import annotations

import importlib

from ..errors import BadInputError
from .problem import Planner

# name -> (module, class, the optional dependency it needs: an extra of needlenav and the
# package of the same name, or None)
PLANNER_TABLE: dict[str, tuple[str, str, str | None]] = {
    "ksv": ("needlenav.planning.planners.ksv", "KSVPlanner", None),
    "ksv-thesis": ("needlenav.planning.planners.ksv", "KSVThesisPlanner", None),
    "ellipsoidal": ("needlenav.planning.planners.ellipsoidal", "EllipsoidalPlanner", None),
    "rg-rrt": ("needlenav.planning.planners.rg_rrt", "RGRRTPlanner", None),
    "astar": ("needlenav.planning.planners.astar", "AStarPlanner", None),
    "ompl-rrtstar": ("needlenav.planning.planners.ompl_peers", "OMPLRRTStarPlanner", "ompl"),
    "ompl-bitstar": ("needlenav.planning.planners.ompl_peers", "OMPLBITStarPlanner", "ompl"),
    "ompl-informed-rrtstar": ("needlenav.planning.planners.ompl_peers", "OMPLInformedRRTStarPlanner", "ompl"),
    "ompl-vana": ("needlenav.planning.planners.ompl_peers", "OMPLVanaPlanner", "ompl"),
}


def missing_dependency(name: str) -> str | None:
    """The optional dependency planner ``name`` needs and this installation lacks, or None."""
    extra = PLANNER_TABLE[name][2]
    if extra is None:
        return None
    try:
        importlib.import_module(extra)
    except ImportError:
        return extra
    return None


def get_planner(name: str, **options) -> Planner:
    """The planner called ``name`` (see PLANNER_TABLE), built with ``options``.

    BadInputError for an unknown name and for a planner whose optional dependency is missing.
    """
    if name not in PLANNER_TABLE:
        raise BadInputError(f"unknown planner {name!r}; choose one of {', '.join(PLANNER_TABLE)}")
    extra = missing_dependency(name)
    if extra is not None:
        raise BadInputError(f"planner {name!r} needs the optional dependency {extra}: "
                            f'pip install "needlenav[{extra}]" (or pip install {extra})')
    module_name, class_name, _ = PLANNER_TABLE[name]
    return getattr(importlib.import_module(module_name), class_name)(**options)
