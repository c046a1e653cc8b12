"""needlenav.bench.estimation: the chapter-4 estimation benchmark (:func:`run_estimation_bench`) and
the batch studies (:mod:`.batch`)."""

from .experiment import run_estimation_bench

__all__ = ["run_estimation_bench"]
