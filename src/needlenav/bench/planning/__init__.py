"""needlenav.bench.planning: the chapter-3 planning benchmark (:func:`run_planning_bench`)."""

from .experiment import run_planning_bench

__all__ = ["run_planning_bench"]
