"""EM tracking faults: on a whole log (the estimation studies) and on a stream of sensor rows
(the closed loop) — the one home of both.

Whole logs. Pure functions, seeded (``rng``: a seed or Generator), each returning a new
:class:`~needlenav.estimation.data.InsertionLog` and the mask of affected samples
ndarray(T, N) bool:

* :func:`inject_outliers` — a share of sensor samples displaced by ``magnitude_mm`` in a
  uniformly random direction (e.g. 2 % at 5 mm).
* :func:`inject_dropouts` — stretches of ``span`` consecutive missing samples, of one
  random sensor or of all sensors at once, until ``fraction`` of the samples are gone.
* :func:`inject_freeze` — a sensor that repeats its last reading for a stretch.

What the filters do about them (gating, frozen-sensor detection, confidence columns) is
:mod:`needlenav.estimation.filters.monitoring`.

Streams. The closed loop (:mod:`needlenav.loop.insertion`) reads its EM sensors row by row,
so its faults (:class:`FaultStream`) are a causal process, seeded (``rng``: a numpy
Generator), with the same meaning as the whole-log injectors:

* dropouts — stretches of ``dropout_span`` consecutive rows in which a sensor reports
  nothing (a NaN row). Each sensor not already dropped starts a stretch at a row with
  probability q = f / (s (1 - f)) (f = ``dropout_fraction``, s = ``dropout_span``): a
  sensor then alternates stretches of s rows with gaps of 1/q rows on average, so the
  share of missing samples is q s / (1 + q s) = f;
* outliers — each present sample, with probability ``outlier_fraction``, is moved by
  ``outlier_mm`` in a direction uniform on the sphere.

The first row always keeps every sample (a log needs each sensor somewhere).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import BadInputError
from .data import InsertionLog
from .filters.monitoring import without_samples


def _check_fraction(x: float, name: str) -> float:
    if not (math.isfinite(x) and 0.0 <= x < 1.0):
        raise BadInputError(f"{name} must lie in [0, 1), got {x!r}")
    return float(x)


@dataclass
class FaultStream:
    """Dropouts and outliers applied to one sensor row at a time (module docstring)."""

    dropout_fraction: float = 0.0
    outlier_fraction: float = 0.0
    dropout_span: int = 10
    outlier_mm: float = 5.0
    _left: np.ndarray | None = field(default=None, repr=False)  # rows of dropout left, per sensor
    _rows: int = field(default=0, repr=False)

    def __post_init__(self):
        self.dropout_fraction = _check_fraction(float(self.dropout_fraction), "the dropout fraction")
        self.outlier_fraction = _check_fraction(float(self.outlier_fraction), "the outlier fraction")
        if int(self.dropout_span) < 1:
            raise BadInputError(f"the dropout span must be >= 1 row, got {self.dropout_span}")
        if not (math.isfinite(self.outlier_mm) and self.outlier_mm > 0):
            raise BadInputError(f"the outlier distance must be > 0 mm, got {self.outlier_mm}")

    @property
    def active(self) -> bool:
        return self.dropout_fraction > 0 or self.outlier_fraction > 0

    def apply(self, sensors: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The row ``sensors`` ndarray(N,3) as the tracker reports it: NaN rows for dropped
        samples, displaced positions for outliers. Draws from ``rng`` only when active."""
        out = np.array(sensors, dtype=float)
        n = out.shape[0]
        if self._left is None:
            self._left = np.zeros(n, dtype=np.int64)
        first = self._rows == 0
        self._rows += 1
        if not self.active or first:
            return out
        if self.dropout_fraction > 0:
            q = self.dropout_fraction / (self.dropout_span * (1.0 - self.dropout_fraction))
            start = (self._left == 0) & (rng.random(n) < q)
            self._left[start] = int(self.dropout_span)
        dropped = self._left > 0
        self._left[dropped] -= 1
        if self.outlier_fraction > 0:
            hit = (rng.random(n) < self.outlier_fraction) & ~dropped
            d = rng.normal(size=(n, 3))
            d /= np.linalg.norm(d, axis=1, keepdims=True)
            out[hit] += self.outlier_mm * d[hit]
        out[dropped] = np.nan
        return out

    def to_dict(self) -> dict:
        return {"dropout_fraction": self.dropout_fraction, "dropout_span": int(self.dropout_span),
                "outlier_fraction": self.outlier_fraction, "outlier_mm": float(self.outlier_mm)}


def inject_outliers(log: InsertionLog, fraction: float = 0.02, magnitude_mm: float = 5.0, rng=None):
    """(log', mask): ``fraction`` of the present sensor samples moved by ``magnitude_mm`` in a
    random direction (uniform on the sphere)."""
    fraction = _check_fraction(fraction, "the outlier fraction")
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
    fraction = _check_fraction(fraction, "the dropout fraction")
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
