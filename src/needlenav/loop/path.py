"""The path being followed: arc-length samples of a plan candidate, its tangent and curvature vector.

A :class:`ReferencePath` is built once per path (the pre-operative plan's best candidate,
or a replanned one) from plan.json's NURBS ``curve`` when the candidate has one, else from
its ``points`` (CONTRACTS §3):

* with a curve: parameters u about ``spacing_mm`` apart along the curve
  (:meth:`NurbsCurve.arc_length_parameters`), the points C(u), the unit tangent
  T = C'/|C'| and the curvature vector K = dT/ds = (C' x C'') x C' / |C'|^4 (its size is
  the curve's true curvature |C' x C''| / |C'|^3, its direction the principal normal N, so
  the binormal is B = T x N);
* without one (piece-wise linear planners): the polyline resampled every ``spacing_mm``
  (:func:`needlenav.geometry.polyline.resample`), T by central differences over +-1 mm and
  K = dT/ds by central differences of T over +-1 mm — the discrete counterpart (the window
  keeps the resampling's corners from showing as curvature).

:meth:`ReferencePath.project` is the closest point of a query point on the polyline of
those samples (the exact projection onto the nearest segments, found through a KD-tree);
past the end the path is continued straight along its last tangent (``s`` beyond the
length, K = 0), so a needle that overshoots is steered straight on, never back.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ..geometry import polyline

#: default sample spacing along a path (mm)
SPACING_MM = 0.25


def _central(v: np.ndarray, s: np.ndarray, window_mm: float) -> np.ndarray:
    """dv/ds by central differences over +-window_mm (one-sided at the ends), ndarray like v."""
    n = len(s)
    i = np.arange(n)
    lo = np.searchsorted(s, s - window_mm, side="left")
    hi = np.minimum(np.searchsorted(s, s + window_mm, side="right") - 1, n - 1)
    lo = np.minimum(lo, i)
    hi = np.maximum(hi, i)
    same = hi == lo
    hi[same & (hi < n - 1)] += 1
    lo[same & (lo > 0) & (hi == lo)] -= 1
    return (v[hi] - v[lo]) / (s[hi] - s[lo])[:, None]


@dataclass(frozen=True)
class Projection:
    """The closest path point of a query point: arc length ``s`` (mm), point ``p``, unit
    tangent ``t``, curvature vector ``kappa`` (mm^-1, perpendicular to t), all ndarray(3)
    but ``s``; ``beyond`` True past the end."""

    s: float
    p: np.ndarray
    t: np.ndarray
    kappa: np.ndarray
    beyond: bool


@dataclass(frozen=True, eq=False)
class ReferencePath:
    """Samples of a path: s ndarray(S) mm, points ndarray(S,3), tangents ndarray(S,3) (unit),
    kappa ndarray(S,3) mm^-1 (curvature vectors)."""

    s: np.ndarray
    points: np.ndarray
    tangents: np.ndarray
    kappa: np.ndarray
    tree: cKDTree

    @property
    def length(self) -> float:
        return float(self.s[-1])

    @property
    def target(self) -> np.ndarray:
        return self.points[-1]

    @property
    def end_tangent(self) -> np.ndarray:
        return self.tangents[-1]

    @classmethod
    def from_arrays(cls, points: np.ndarray, tangents: np.ndarray, kappa: np.ndarray) -> "ReferencePath":
        pts = np.ascontiguousarray(points, dtype=float)
        return cls(s=polyline.cumulative_length(pts), points=pts, tangents=np.asarray(tangents, float),
                   kappa=np.asarray(kappa, float), tree=cKDTree(pts))

    @classmethod
    def from_candidate(cls, points: np.ndarray, curve=None, spacing_mm: float = SPACING_MM,
                       window_mm: float = 1.0) -> "ReferencePath":
        """The path of a plan candidate (``points`` ndarray(N,3), ``curve`` a NurbsCurve or None);
        ``window_mm``: half-width of the central differences of a polyline (no curve)."""
        if curve is not None:
            u = curve.arc_length_parameters(spacing_mm)
            c, d1, d2 = curve.derivatives(u)
            speed = np.linalg.norm(d1, axis=1, keepdims=True)
            t = d1 / speed
            kappa = np.cross(np.cross(d1, d2), d1) / speed ** 4
            return cls.from_arrays(c, t, kappa)
        _, pts = polyline.resample(np.asarray(points, float), spacing_mm)
        s = polyline.cumulative_length(pts)
        t = _central(pts, s, window_mm)
        t /= np.linalg.norm(t, axis=1, keepdims=True)
        kappa = _central(t, s, window_mm)
        kappa -= np.sum(kappa * t, axis=1, keepdims=True) * t
        return cls.from_arrays(pts, t, kappa)

    def project(self, q: np.ndarray) -> Projection:
        """The closest point of ``q`` ndarray(3) on the path (module docstring)."""
        q = np.asarray(q, dtype=float)
        end_off = float((q - self.points[-1]) @ self.tangents[-1])
        _, j, f = self._closest(q)
        if j + 1 == len(self.s) - 1 and f >= 1.0 and end_off > 0:
            t = self.tangents[-1]
            return Projection(self.length + end_off, self.points[-1] + end_off * t, t, np.zeros(3), True)
        t = (1 - f) * self.tangents[j] + f * self.tangents[j + 1]
        t /= np.linalg.norm(t)
        k = (1 - f) * self.kappa[j] + f * self.kappa[j + 1]
        k = k - (k @ t) * t
        p = (1 - f) * self.points[j] + f * self.points[j + 1]
        return Projection(float(self.s[j] + f * (self.s[j + 1] - self.s[j])), p, t, k, False)

    def distance(self, q: np.ndarray) -> np.ndarray:
        """Distance (mm) of points ndarray(..., 3) to the path's polyline (ends not extended)."""
        q = np.asarray(q, dtype=float)
        flat = q.reshape(-1, 3)
        return np.array([self._closest(x)[0] for x in flat]).reshape(q.shape[:-1])

    def _closest(self, q: np.ndarray) -> tuple[float, int, float]:
        """(distance, segment j, fraction f): the closest point a_j + f (a_{j+1} - a_j) of the
        polyline to ``q`` ndarray(3), among the segments at the 4 nearest vertices (the first
        on ties)."""
        _, idx = self.tree.query(q, k=min(4, len(self.s)))
        best = None
        for i in np.atleast_1d(idx):
            for j in (int(i) - 1, int(i)):
                if j < 0 or j + 1 >= len(self.s):
                    continue
                a, b = self.points[j], self.points[j + 1]
                ab = b - a
                f = float(np.clip((q - a) @ ab / max(ab @ ab, 1e-18), 0.0, 1.0))
                d = float(np.linalg.norm(a + f * ab - q))
                if best is None or d < best[0]:
                    best = (d, j, f)
        return best
