"""Cardinal-spline interpolation of a piece-wise linear path (Favaro et al. 2018b).

The ellipsoidal baseline of the thesis (§3.2.2, §3.4.2) smooths its raw RRT* path with a
cardinal spline through the raw path's vertices P_0..P_{n-1}. Each span P_i -> P_{i+1} is a
cubic Hermite segment

    C_i(s) = h00(s) P_i + h10(s) Δ_i m_i + h01(s) P_{i+1} + h11(s) Δ_i m_{i+1},  s ∈ [0,1]

with h00 = 2s³-3s²+1, h10 = s³-2s²+s, h01 = -2s³+3s², h11 = s³-s², Δ_i = t_{i+1}-t_i, and the
cardinal tangents

    m_i = (1 - c) (P_{i+1} - P_{i-1}) / (t_{i+1} - t_{i-1})        (interior vertices)

where c ∈ [0, 1) is the tension (c = 0: Catmull-Rom). Choices where Favaro 2018b is not
explicit (the thesis only names "cardinal splines"):

- the knots t_i are the cumulative chord lengths (chord-length parametrisation), so that
  unevenly spaced RRT* vertices do not overshoot as they do with uniform knots;
- the end tangents are one-sided, m_0 = (1-c)(P_1-P_0)/Δ_0 and likewise at the end, so the
  curve leaves EP along its first edge;
- the curve is only C¹ at the vertices (a cardinal spline is not C²) — the limitation that
  motivated the NURBS of the thesis. Its curvature |C'×C''|/|C'|³ is evaluated analytically
  per span, so a jump of C'' at a vertex shows as two one-sided values, both checked.

Evaluation at parameters (for the verifier, :func:`needlenav.planning.verify.path_curvature`):
the spline's parameter is the chord-length knot parameter u = t ∈ [0, t_{n-1}] (mm).
:meth:`CardinalSpline.derivatives` gives C, dC/du, d²C/du² at any u (span i holds
t_i <= u < t_{i+1}, the last span also u = t_{n-1}); :meth:`CardinalSpline.curvature` is
|C'×C''|/|C'|³ there, and at a vertex (u equal to an interior knot, where C'' jumps) the
larger of the two one-sided values; :meth:`CardinalSpline.arc_length_parameters` inverts the
cumulative chord length of a dense sampling, like the NURBS's method of the same name.

Shapes: points ndarray(N,3) in mm.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import BadInputError
from .nurbs import NurbsCurve
from .polyline import segment_lengths


@dataclass(frozen=True, eq=False)
class CardinalSpline:
    """A C¹ cardinal spline through ``vertices`` (ndarray(n,3)) with tension ``tension``."""

    vertices: np.ndarray  # ndarray(n,3)
    knots: np.ndarray  # ndarray(n) cumulative chord length, mm
    tangents: np.ndarray  # ndarray(n,3) dC/dt at the vertices
    tension: float = 0.0

    @classmethod
    def through(cls, vertices: np.ndarray, tension: float = 0.0) -> "CardinalSpline":
        """The cardinal spline through ``vertices`` (consecutive duplicates removed)."""
        pts = np.asarray(vertices, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 2:
            raise BadInputError(f"a cardinal spline needs at least two 3D vertices, got shape {pts.shape}")
        if not (0.0 <= tension < 1.0):
            raise BadInputError(f"cardinal-spline tension must lie in [0, 1), got {tension}")
        keep = np.ones(len(pts), dtype=bool)
        keep[1:] = segment_lengths(pts) > 1e-9
        pts = pts[keep]
        if len(pts) < 2:
            raise BadInputError("a cardinal spline needs two distinct vertices")
        chords = segment_lengths(pts)
        t = np.concatenate([[0.0], np.cumsum(chords)])
        m = np.empty_like(pts)
        m[1:-1] = (pts[2:] - pts[:-2]) / (t[2:] - t[:-2])[:, None]
        m[0] = (pts[1] - pts[0]) / chords[0]
        m[-1] = (pts[-1] - pts[-2]) / chords[-1]
        m *= 1.0 - tension
        return cls(vertices=pts, knots=t, tangents=m, tension=float(tension))

    def _spans(self, samples_per_span: np.ndarray):
        """Yield (i, s ndarray(k)) for each span i."""
        for i, k in enumerate(samples_per_span):
            yield i, np.linspace(0.0, 1.0, int(k) + 1)[:-1]

    def evaluate(self, spacing_mm: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
        """Points ndarray(M,3) every <= ``spacing_mm`` (by chord) and curvature ndarray(M) mm^-1.

        The last point is the last vertex. Curvature is |C'×C''|/|C'|³ of each span at its
        own samples (one-sided at the vertices).
        """
        P, t, m = self.vertices, self.knots, self.tangents
        delta = np.diff(t)
        counts = np.maximum(np.ceil(delta / spacing_mm).astype(int) * 2, 2)  # x2: Hermite spans are not arc-length uniform
        points, kappa = [], []
        for i, s in self._spans(counts):
            d = delta[i]
            p0, p1, m0, m1 = P[i], P[i + 1], m[i] * d, m[i + 1] * d
            s2, s3 = s * s, s * s * s
            h00, h10, h01, h11 = 2 * s3 - 3 * s2 + 1, s3 - 2 * s2 + s, -2 * s3 + 3 * s2, s3 - s2
            c = h00[:, None] * p0 + h10[:, None] * m0 + h01[:, None] * p1 + h11[:, None] * m1
            # derivatives with respect to s (curvature is parametrisation-invariant)
            d00, d10, d01, d11 = 6 * s2 - 6 * s, 3 * s2 - 4 * s + 1, -6 * s2 + 6 * s, 3 * s2 - 2 * s
            dd00, dd10, dd01, dd11 = 12 * s - 6, 6 * s - 4, -12 * s + 6, 6 * s - 2
            c1 = d00[:, None] * p0 + d10[:, None] * m0 + d01[:, None] * p1 + d11[:, None] * m1
            c2 = dd00[:, None] * p0 + dd10[:, None] * m0 + dd01[:, None] * p1 + dd11[:, None] * m1
            speed = np.linalg.norm(c1, axis=1)
            k = np.linalg.norm(np.cross(c1, c2), axis=1) / np.maximum(speed, 1e-12) ** 3
            # the span's end value (s = 1) is its one-sided curvature at the next vertex
            e1 = m1  # C'(1)
            e2 = 6 * p0 + 2 * m0 - 6 * p1 + 4 * m1  # C''(1)
            k_end = np.linalg.norm(np.cross(e1, e2)) / max(np.linalg.norm(e1), 1e-12) ** 3
            points.append(c)
            kappa.append(np.maximum(k, np.r_[k[1:], k_end]))
        points.append(P[-1:])
        last = kappa[-1][-1:] if kappa else np.zeros(1)
        kappa.append(last)
        return np.concatenate(points), np.concatenate(kappa)

    # ------------------------------------------------------------ evaluation at parameters u

    def _span_terms(self, i: np.ndarray, s: np.ndarray, order: int):
        """C^(order)(s) of spans i at local s, with respect to the global parameter u (mm)."""
        P, t, m = self.vertices, self.knots, self.tangents
        d = (t[i + 1] - t[i])[:, None]
        p0, p1, m0, m1 = P[i], P[i + 1], m[i] * d, m[i + 1] * d
        s = s[:, None]
        if order == 0:
            h = (2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2)
        elif order == 1:
            h = (6 * s**2 - 6 * s, 3 * s**2 - 4 * s + 1, -6 * s**2 + 6 * s, 3 * s**2 - 2 * s)
        else:
            h = (12 * s - 6, 6 * s - 4, -12 * s + 6, 6 * s - 2)
        return (h[0] * p0 + h[1] * m0 + h[2] * p1 + h[3] * m1) / d**order

    def _locate(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = self.knots
        u = np.clip(np.asarray(u, dtype=float), t[0], t[-1])
        i = np.clip(np.searchsorted(t, u, side="right") - 1, 0, len(t) - 2)
        return i, (u - t[i]) / (t[i + 1] - t[i])

    def derivatives(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(C, dC/du, d²C/du²) at parameters u (ndarray(S), mm, clipped to [0, t_{n-1}]): three ndarray(S,3)."""
        i, s = self._locate(np.atleast_1d(u))
        return tuple(self._span_terms(i, s, k) for k in range(3))

    def point(self, u: np.ndarray) -> np.ndarray:
        """ndarray(S,3): points C(u)."""
        i, s = self._locate(np.atleast_1d(u))
        return self._span_terms(i, s, 0)

    def curvature(self, u: np.ndarray) -> np.ndarray:
        """ndarray(S): |C'×C''|/|C'|³ at u (mm^-1); at an interior knot the larger one-sided value."""
        u = np.atleast_1d(np.asarray(u, dtype=float))
        _, d1, d2 = self.derivatives(u)
        k = _kappa(d1, d2)
        t = self.knots
        at_knot = np.isin(u, t[1:-1])
        if at_knot.any():  # the span ending at the knot: local s = 1 of span i-1
            i = np.searchsorted(t, u[at_knot]) - 1
            one = np.ones(len(i))
            k_left = _kappa(self._span_terms(i, one, 1), self._span_terms(i, one, 2))
            k[at_knot] = np.maximum(k[at_knot], k_left)
        return k

    def length(self, samples_per_span: int = 64) -> float:
        """Arc length (mm): polyline through ``samples_per_span`` points per span."""
        u = np.concatenate([np.linspace(a, b, samples_per_span, endpoint=False)
                            for a, b in zip(self.knots[:-1], self.knots[1:])] + [self.knots[-1:]])
        return float(np.sum(segment_lengths(self.point(u))))

    def arc_length_parameters(self, spacing_mm: float, oversample: int = 8) -> np.ndarray:
        """Parameters u with consecutive points about ``spacing_mm`` apart along the curve.

        The cumulative chord length on a dense u grid (``oversample`` points per spacing,
        at least 16 per span) is inverted by linear interpolation; u[0] = 0, u[-1] = t_{n-1};
        ceil(length / spacing) intervals.
        """
        t = self.knots
        per = [max(16, int(np.ceil((b - a) / spacing_mm * oversample))) for a, b in zip(t[:-1], t[1:])]
        dense = np.concatenate([np.linspace(a, b, k, endpoint=False) for a, b, k in zip(t[:-1], t[1:], per)]
                               + [t[-1:]])
        cum = np.concatenate([[0.0], np.cumsum(segment_lengths(self.point(dense)))])
        count = max(1, int(np.ceil(cum[-1] / spacing_mm)))
        u = np.interp(np.linspace(0.0, cum[-1], count + 1), cum, dense)
        u[0], u[-1] = t[0], t[-1]
        return u


    def to_dict(self) -> dict:
        """The plan.json ``curve`` object (CONTRACTS §3): this spline as an exact cubic NURBS.

        Each Hermite span is the Bézier segment P_i, P_i + Δ_i m_i / 3, P_{i+1} − Δ_i m_{i+1} / 3,
        P_{i+1}; joined, they are a degree-3 B-spline with weights 1 whose interior knots
        u_i = t_i / t_{n−1} have multiplicity 3 (the curve is only C¹ there).
        """
        P, t, m = self.vertices, self.knots, self.tangents
        d = np.diff(t)[:, None]
        inner = np.stack([P[:-1] + d * m[:-1] / 3.0, P[1:] - d * m[1:] / 3.0], axis=1)  # (n-1, 2, 3)
        ctrl = np.concatenate([np.concatenate([P[:-1, None], inner], axis=1).reshape(-1, 3), P[-1:]])
        u = t / t[-1]
        knots = np.concatenate([[0.0] * 4, np.repeat(u[1:-1], 3), [1.0] * 4])
        return {"type": "nurbs", "degree": 3, "control_points": ctrl.tolist(), "weights": [1.0] * len(ctrl),
                "knots": knots.tolist()}

    def to_nurbs(self) -> NurbsCurve:
        """The same curve as a :class:`~needlenav.geometry.nurbs.NurbsCurve` (u = t / t_{n−1} ∈ [0, 1])."""
        return NurbsCurve.from_dict(self.to_dict())


def _kappa(d1: np.ndarray, d2: np.ndarray) -> np.ndarray:
    speed = np.linalg.norm(d1, axis=-1)
    return np.linalg.norm(np.cross(d1, d2), axis=-1) / np.maximum(speed, 1e-12) ** 3
