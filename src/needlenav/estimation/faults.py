"""EM tracking faults on a stream of sensor rows: dropouts and outliers, one row at a time.

The closed loop (:mod:`needlenav.loop.insertion`) reads its EM sensors row by row, so its
faults are a causal process, seeded (``rng``: a numpy Generator), with the same meaning as
the whole-log injectors of the estimation studies
(:mod:`needlenav.bench.estimation.faults`):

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
from dataclasses import dataclass, field

import numpy as np

from ..errors import BadInputError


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
