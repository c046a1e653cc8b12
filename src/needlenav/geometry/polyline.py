"""Polylines (points ndarray(..., N, 3), world mm): lengths, resampling and discrete curvature.

- segment lengths |p_{i+1} - p_i|, their total and their running sum (arc length at each point);
- :func:`densify`: the same polyline with samples inserted so that none are more than a
  step apart (the vertices kept; the verification samples a path this way, CONTRACTS §2);
- :func:`resample`: samples evenly spaced in arc length (linear interpolation, per axis);
- Menger curvature: the curvature of the circle through three points,
  4 area / (product of the sides) = 2 |a x b| / (|a| |b| |c|) with a = p1 - p0, b = p2 - p1,
  c = p2 - p0; exact on circular arcs, 0 for collinear (or coincident) points.
"""

from __future__ import annotations

import numpy as np


def segment_lengths(points: np.ndarray) -> np.ndarray:
    """ndarray(..., N-1): the length of each segment (mm)."""
    return np.linalg.norm(np.diff(points, axis=-2), axis=-1)


def length(points: np.ndarray) -> np.ndarray:
    """ndarray(...) (a 0-d array for one polyline): the total length (mm)."""
    return segment_lengths(points).sum(axis=-1)


def cumulative_length(points: np.ndarray) -> np.ndarray:
    """ndarray(..., N): arc length from the first point to each point (mm); ndarray(0) for no points."""
    points = np.asarray(points, dtype=float)
    if points.shape[-2] == 0:
        return np.zeros(points.shape[:-1])
    seg = segment_lengths(points)
    zeros = np.zeros(seg.shape[:-1] + (1,))
    return np.concatenate([zeros, np.cumsum(seg, axis=-1)], axis=-1)


def densify(points: np.ndarray, step_mm: float) -> np.ndarray:
    """ndarray(M,3): the polyline through ``points`` ndarray(N,3) with samples at most ``step_mm``
    apart: each segment divided into ceil(length / step) equal parts, the last point kept."""
    points = np.asarray(points, dtype=float)
    seg = np.diff(points, axis=0)
    lengths = np.linalg.norm(seg, axis=1)
    counts = np.maximum(1, np.ceil(lengths / step_mm).astype(int))
    starts = np.repeat(points[:-1], counts, axis=0)
    dirs = np.repeat(seg, counts, axis=0)
    t = np.concatenate([np.arange(c) / c for c in counts])
    return np.concatenate([starts + t[:, None] * dirs, points[-1:]])


def resample(points: np.ndarray, step_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """(s ndarray(M), pts ndarray(M,3)): the polyline every ``step_mm`` of arc length s, from the
    first point to the last (both kept; M = ceil(length / step) + 1). A polyline of fewer than
    two points, or of length 0, gives its first point alone."""
    s = cumulative_length(points)
    if len(points) < 2 or s[-1] == 0:
        return s[:1], np.asarray(points, dtype=float)[:1]
    n = int(np.ceil(s[-1] / step_mm)) + 1
    grid = np.linspace(0.0, s[-1], n)
    pts = np.stack([np.interp(grid, s, np.asarray(points)[:, a]) for a in range(3)], axis=1)
    return grid, pts


def triangle_curvature(p0: np.ndarray, p1: np.ndarray, p2: np.ndarray) -> np.ndarray:
    """ndarray(...): Menger curvature (mm^-1) of the circle through p0, p1, p2 (each ndarray(..., 3))."""
    a = p1 - p0
    b = p2 - p1
    c = p2 - p0
    area2 = np.linalg.norm(np.cross(a, b), axis=-1)  # twice the triangle area
    denom = np.linalg.norm(a, axis=-1) * np.linalg.norm(b, axis=-1) * np.linalg.norm(c, axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        k = 2.0 * area2 / denom
    return np.where(denom > 0, k, 0.0)


def menger_curvature(points: np.ndarray) -> np.ndarray:
    """ndarray(N-2): curvature of the circle through each three consecutive points (mm^-1)."""
    return triangle_curvature(points[:-2], points[1:-1], points[2:])


def windowed_curvature(points: np.ndarray, window_mm: float = 2.0,
                       step_mm: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """(s, kappa): Menger curvature (mm^-1) of a polyline at arc lengths s, over a window.

    The polyline is resampled every ``step_mm`` of arc length and, at each sample, the
    circle through the samples ``window_mm`` before and after it gives kappa. The window
    trades resolution for robustness against the rounding of stored coordinates (a bend of
    0.014 mm^-1 moves the middle point of a 4 mm chord by only 0.028 mm). Within one window
    of an end the nearest full-window value is held. A sharp corner (a piece-wise linear
    path) shows as a spike of about 2 sin(theta/2) / window.
    """
    s, pts = resample(points, step_mm)
    n = len(pts)
    if n < 3:
        return s, np.zeros(n)
    m = max(1, int(round(window_mm / step_mm)))
    m = min(m, (n - 1) // 2)
    # within one window of an end there is no symmetric circle: those samples hold the
    # value of the first (last) sample that has one
    centre = np.clip(np.arange(n), m, n - 1 - m)
    return s, triangle_curvature(pts[centre - m], pts[centre], pts[centre + m])
