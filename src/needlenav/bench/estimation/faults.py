"""EM tracking faults for studies: logs with outliers, dropouts or a frozen sensor.

Pure functions, seeded (``rng``: a seed or Generator), each returning a new
:class:`~needlenav.estimation.data.InsertionLog` and the mask of affected samples
ndarray(T, N) bool:

* :func:`inject_outliers` — a share of sensor samples displaced by ``magnitude_mm`` in a
  uniformly random direction (e.g. 2 % at 5 mm).
* :func:`inject_dropouts` — stretches of ``span`` consecutive missing samples, of one
  random sensor or of all sensors at once, until ``fraction`` of the samples are gone.
* :func:`inject_freeze` — a sensor that repeats its last reading for a stretch.

What the filters do about them (gating, frozen-sensor detection, confidence columns) is
:mod:`needlenav.estimation.filters.monitoring`.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from ...errors import BadInputError
from ...estimation.data import InsertionLog
from ...estimation.filters.monitoring import without_samples


def _check_fraction(x: float, name: str) -> float:
    if not (0.0 <= x < 1.0 and math.isfinite(x)):
        raise BadInputError(f"{name}: must lie in [0, 1), got {x!r}")
    return float(x)


def inject_outliers(log: InsertionLog, fraction: float = 0.02, magnitude_mm: float = 5.0, rng=None):
    """(log', mask): ``fraction`` of the present sensor samples moved by ``magnitude_mm`` in a
    random direction (uniform on the sphere)."""
    fraction = _check_fraction(fraction, "outlier fraction")
    rng = np.random.default_rng(rng)
    T, N = log.valid.shape
    mask = (rng.random((T, N)) < fraction) & log.valid
    d = rng.normal(size=(T, N, 3))
    d /= np.linalg.norm(d, axis=2, keepdims=True)
    sensors = log.sensors.copy()
    sensors[mask] += magnitude_mm * d[mask]
    return replace(log, sensors=sensors), mask


def inject_dropouts(log: InsertionLog, fraction: float = 0.05, span: int = 10, which: str = "one", rng=None):
    """(log', mask): stretches of ``span`` samples missing — of one random sensor per stretch
    (``which="one"``) or of every sensor (``"all"``) — until ``fraction`` of the samples are
    missing. The first row keeps its samples (a log needs each sensor somewhere)."""
    fraction = _check_fraction(fraction, "dropout fraction")
    if which not in ("one", "all"):
        raise BadInputError(f"dropout which: 'one' or 'all', got {which!r}")
    if span < 1:
        raise BadInputError(f"dropout span: must be >= 1, got {span}")
    rng = np.random.default_rng(rng)
    T, N = log.valid.shape
    mask = np.zeros((T, N), dtype=bool)
    target = fraction * T * N
    for _ in range(100 * T):
        if mask.sum() >= target:
            break
        start = int(rng.integers(1, max(T - span, 2)))
        cols = slice(None) if which == "all" else int(rng.integers(N))
        mask[start:start + span, cols] = True
    mask &= log.valid
    return without_samples(log, mask), mask


def inject_freeze(log: InsertionLog, sensor: int, start: int, length: int):
    """(log', mask): sensor ``sensor`` (0-based) repeats its reading of row ``start - 1`` for
    rows ``start .. start + length - 1``."""
    T, N = log.valid.shape
    if not (0 <= sensor < N) or not (1 <= start < T) or length < 1:
        raise BadInputError(f"freeze: sensor {sensor}, start {start}, length {length} out of range")
    sensors = log.sensors.copy()
    valid = log.valid.copy()
    mask = np.zeros((T, N), dtype=bool)
    stop = min(T, start + length)
    ref = start - 1
    while ref > 0 and not valid[ref, sensor]:
        ref -= 1
    sensors[start:stop, sensor] = log.sensors[ref, sensor]
    valid[start:stop, sensor] = bool(log.valid[ref, sensor])
    mask[start:stop, sensor] = True
    directions = None
    if log.directions is not None:
        directions = log.directions.copy()
        directions[start:stop, sensor] = log.directions[ref, sensor]
    return replace(log, sensors=sensors, valid=valid, directions=directions), mask
