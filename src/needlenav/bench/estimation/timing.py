"""The estimation benches' clock: the caller times a filter's run, the filter does not time itself."""

from __future__ import annotations

import time
from typing import Callable


def timed(run: Callable, log, *args):
    """``(run(log, *args), seconds, steps per second)``: wall time of the call on this core, and
    ``len(log)`` (rows of the insertion log) over it."""
    t0 = time.perf_counter()
    result = run(log, *args)
    seconds = time.perf_counter() - t0
    return result, seconds, len(log) / max(seconds, 1e-12)
