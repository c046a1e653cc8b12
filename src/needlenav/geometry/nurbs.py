"""Vectorised clamped NURBS curves: evaluation, derivatives, curvature, arc length.

A p-th degree NURBS curve (The NURBS Book, Piegl & Tiller 1997, eq. 4.1; thesis §3.3.3)

    C(u) = sum_k N_{k,p}(u) w_k P_k / sum_k N_{k,p}(u) w_k,      u in [0, 1]

with a clamped (open) knot vector, so C(0) = P_0 and C(1) = P_n whatever the weights.

Everything here is vectorised over *many weight vectors at once* (an EOP population,
shape (T, n)) and *many parameter values* (shape (S,)): the B-spline basis and its first
two derivatives depend only on the knots and u, so they are computed once
(:func:`basis_functions`) and the rational curve of every individual follows by a few
array products (:func:`rational_derivatives`).

Algorithms:
- knots: averaging technique, NURBS Book eq. 9.8, on chord-length parameters (eq. 9.5)
  of the control points — the control polygon of a raw path has very uneven edges, and
  uniform knots would put the curve's speed out of step with them;
- basis functions: Cox-de Boor recursion (eq. 2.5), all functions at all u at once;
- basis derivatives: eq. 2.9, N^(k)_{i,p} = p [N^(k-1)_{i,p-1}/(u_{i+p}-u_i)
  - N^(k-1)_{i+1,p-1}/(u_{i+p+1}-u_{i+1})] (the recursion behind A2.3);
- rational derivatives: eq. 4.8 / A4.2 with A(u) = sum N w P, w(u) = sum N w:
  C = A/w,  C' = (A' - w'C)/w,  C'' = (A'' - 2w'C' - w''C)/w;
- curvature: the true curvature kappa = |C' x C''| / |C'|^3 (not |C''|, which the
  thesis's text calls curvature but which is not invariant to the parametrisation);
- arc length: l = integral |C'(u)| du (thesis §3.3.3), by the trapezoidal rule on a
  dense u grid; arc-length resampling inverts the cumulative length by interpolation.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numba
import numpy as np

from .polyline import cumulative_length, length, segment_lengths


def knot_vector(control_points: np.ndarray, degree: int) -> np.ndarray:
    """Clamped knot vector ndarray(n+p+2) for control points ndarray(n+1,3).

    NURBS Book eq. 9.8 (averaging) on chord-length parameters of the control polygon:
    u_0..u_p = 0, u_{m-p}..u_m = 1, u_{j+p} = (1/p) sum_{i=j}^{j+p-1} ubar_i.
    """
    pts = np.asarray(control_points, dtype=float)
    n_ctrl = len(pts)
    if n_ctrl < degree + 1:
        raise ValueError(f"a degree-{degree} NURBS needs at least {degree + 1} control points, got {n_ctrl}")
    chords = segment_lengths(pts)
    total = chords.sum()
    if total <= 0:
        ubar = np.linspace(0.0, 1.0, n_ctrl)
    else:
        ubar = np.concatenate([[0.0], np.cumsum(chords) / total])
    n = n_ctrl - 1
    interior = [ubar[j:j + degree].mean() for j in range(1, n - degree + 1)]
    return np.concatenate([np.zeros(degree + 1), interior, np.ones(degree + 1)])


def basis_functions(knots: np.ndarray, degree: int, u: np.ndarray, nderiv: int = 2) -> np.ndarray:
    """B-spline basis functions and derivatives: ndarray(nderiv+1, S, n+1).

    ``out[k, s, i]`` = d^k N_{i,p}/du^k at ``u[s]`` (Cox-de Boor, eq. 2.5; derivatives
    eq. 2.9). u = 1 belongs to the last non-empty knot span, so C(1) = P_n.
    """
    U = np.asarray(knots, dtype=float)
    u = np.atleast_1d(np.asarray(u, dtype=float))
    m = len(U) - 1
    n = m - degree - 1
    span = np.searchsorted(U, u, side="right") - 1
    span = np.clip(span, degree, n)
    # levels[q]: ndarray(S, m-q), the degree-q functions N_{i,q}
    level = np.zeros((len(u), m))
    level[np.arange(len(u)), span] = 1.0
    levels = [level]
    with np.errstate(divide="ignore", invalid="ignore"):
        for q in range(1, degree + 1):
            prev = levels[-1]
            count = m - q
            i = np.arange(count)
            d_left = U[i + q] - U[i]
            d_right = U[i + q + 1] - U[i + 1]
            left = np.where(d_left > 0, (u[:, None] - U[i]) / d_left, 0.0) * prev[:, :count]
            right = np.where(d_right > 0, (U[i + q + 1] - u[:, None]) / d_right, 0.0) * prev[:, 1:count + 1]
            levels.append(left + right)

        def derivative(k: int, q: int) -> np.ndarray:
            """d^k N_{i,q}/du^k, ndarray(S, m-q)."""
            if k == 0:
                return levels[q]
            lower = derivative(k - 1, q - 1)
            count = m - q
            i = np.arange(count)
            a = np.where(U[i + q] - U[i] > 0, q / (U[i + q] - U[i]), 0.0)
            b = np.where(U[i + q + 1] - U[i + 1] > 0, q / (U[i + q + 1] - U[i + 1]), 0.0)
            return a * lower[:, :count] - b * lower[:, 1:count + 1]

        out = np.stack([derivative(k, degree) if k <= degree else np.zeros((len(u), n + 1))
                        for k in range(nderiv + 1)])
    return out


def rational_derivatives(basis: np.ndarray, weights: np.ndarray, control_points: np.ndarray) -> np.ndarray:
    """Points and derivatives of NURBS curves: ndarray(3, T, S, 3) = (C, C', C'').

    ``basis``: ndarray(3, S, n) from :func:`basis_functions` (nderiv=2);
    ``weights``: ndarray(T, n) (or ndarray(n) for one curve, then T = 1);
    ``control_points``: ndarray(n, 3). NURBS Book eq. 4.8 / A4.2.
    """
    W = np.atleast_2d(np.asarray(weights, dtype=float))
    P = np.asarray(control_points, dtype=float)
    # A^(k) = sum_i N^(k)_i w_i P_i and w^(k) = sum_i N^(k)_i w_i, for k = 0, 1, 2
    NW = basis[:, None, :, :] * W[None, :, None, :]  # (3, T, S, n)
    wsum = NW.sum(-1)  # (3, T, S)
    A = NW @ P  # (3, T, S, 3)
    w0, w1, w2 = (wsum[k][..., None] for k in range(3))
    C = A[0] / w0
    C1 = (A[1] - w1 * C) / w0
    C2 = (A[2] - 2.0 * w1 * C1 - w2 * C) / w0
    return np.stack([C, C1, C2])


@numba.njit(cache=True)
def _curve_derivatives(U, p, P, W, u, out):
    """out[k, s] = C^(k)(u[s]), k = 0, 1, 2, of one NURBS: the p + 1 non-zero basis functions and
    their derivatives at each u (NURBS Book A2.3, DersBasisFuns), then eq. 4.8. The span is
    :func:`basis_functions`'s (searchsorted right, clipped to [p, n]), so u = 1 is in the last one."""
    m = U.shape[0] - 1
    n = m - p - 1
    nd = min(2, p)
    ndu = np.empty((p + 1, p + 1))
    left = np.empty(p + 1)
    right = np.empty(p + 1)
    a = np.empty((2, p + 1))
    ders = np.zeros((3, p + 1))
    for s in range(u.shape[0]):
        x = u[s]
        i = min(max(np.searchsorted(U, x, side="right") - 1, p), n)
        ndu[0, 0] = 1.0
        for j in range(1, p + 1):
            left[j] = x - U[i + 1 - j]
            right[j] = U[i + j] - x
            saved = 0.0
            for r in range(j):
                ndu[j, r] = right[r + 1] + left[j - r]
                temp = ndu[r, j - 1] / ndu[j, r]
                ndu[r, j] = saved + right[r + 1] * temp
                saved = left[j - r] * temp
            ndu[j, j] = saved
        ders[:, :] = 0.0
        for j in range(p + 1):
            ders[0, j] = ndu[j, p]
        for r in range(p + 1):
            s1, s2 = 0, 1
            a[0, 0] = 1.0
            for k in range(1, nd + 1):
                d = 0.0
                rk, pk = r - k, p - k
                if r >= k:
                    a[s2, 0] = a[s1, 0] / ndu[pk + 1, rk]
                    d = a[s2, 0] * ndu[rk, pk]
                j1 = 1 if rk >= -1 else -rk
                j2 = k - 1 if r - 1 <= pk else p - r
                for j in range(j1, j2 + 1):
                    a[s2, j] = (a[s1, j] - a[s1, j - 1]) / ndu[pk + 1, rk + j]
                    d += a[s2, j] * ndu[rk + j, pk]
                if r <= pk:
                    a[s2, k] = -a[s1, k - 1] / ndu[pk + 1, r]
                    d += a[s2, k] * ndu[r, pk]
                ders[k, r] = d
                s1, s2 = s2, s1
        f = float(p)
        for k in range(1, nd + 1):
            for j in range(p + 1):
                ders[k, j] *= f
            f *= p - k
        # A^(k) = sum N^(k) w P, w^(k) = sum N^(k) w; C = A/w, C' = (A' - w'C)/w, C'' = (A'' - 2w'C' - w''C)/w
        for c in range(3):
            a0 = a1 = a2 = 0.0
            w0 = w1 = w2 = 0.0
            for j in range(p + 1):
                wj = W[i - p + j]
                pc = P[i - p + j, c]
                a0 += ders[0, j] * wj * pc
                a1 += ders[1, j] * wj * pc
                a2 += ders[2, j] * wj * pc
                w0 += ders[0, j] * wj
                w1 += ders[1, j] * wj
                w2 += ders[2, j] * wj
            c0 = a0 / w0
            c1 = (a1 - w1 * c0) / w0
            out[0, s, c] = c0
            out[1, s, c] = c1
            out[2, s, c] = (a2 - 2.0 * w1 * c1 - w2 * c0) / w0


def curvature(d1: np.ndarray, d2: np.ndarray) -> np.ndarray:
    """True curvature |C' x C''| / |C'|^3 (mm^-1) from first and second derivatives (...,3)."""
    cross = np.linalg.norm(np.cross(d1, d2), axis=-1)
    speed = np.linalg.norm(d1, axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        k = cross / speed**3
    return np.where(speed > 1e-12, k, np.inf)


def trapezoid_length(speed: np.ndarray, u: np.ndarray) -> np.ndarray:
    """l = integral |C'(u)| du by the trapezoidal rule; ``speed`` ndarray(..., S)."""
    du = np.diff(u)
    return np.sum(0.5 * (speed[..., 1:] + speed[..., :-1]) * du, axis=-1)


@dataclass(frozen=True, eq=False)
class NurbsCurve:
    """One clamped NURBS curve (world mm): ``control_points`` ndarray(n,3), ``weights`` ndarray(n)."""

    degree: int
    control_points: np.ndarray
    weights: np.ndarray
    knots: np.ndarray
    # curvature_along's results per spacing: a curve is not changed once made (verification
    # and the metrics of one path both ask for its curvature every 0.1 mm)
    _memo: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    @classmethod
    def clamped(cls, control_points, weights=None, degree: int = 3) -> "NurbsCurve":
        """A curve with averaged chord-length knots (eq. 9.8) and the given (or unit) weights."""
        P = np.asarray(control_points, dtype=float)
        w = np.ones(len(P)) if weights is None else np.asarray(weights, dtype=float)
        return cls(degree=degree, control_points=P, weights=w, knots=knot_vector(P, degree))

    def derivatives(self, u: np.ndarray) -> np.ndarray:
        """ndarray(3, S, 3): C(u), C'(u), C''(u) (compiled, only the p + 1 non-zero basis functions
        per u; :func:`basis_functions` + :func:`rational_derivatives` is the vectorised reference)."""
        u = np.ascontiguousarray(np.atleast_1d(np.asarray(u, dtype=np.float64)))
        out = np.empty((3, len(u), 3))
        _curve_derivatives(np.ascontiguousarray(self.knots, dtype=np.float64), int(self.degree),
                           np.ascontiguousarray(self.control_points, dtype=np.float64),
                           np.ascontiguousarray(self.weights, dtype=np.float64), u, out)
        return out

    def evaluate(self, u: np.ndarray) -> np.ndarray:
        """ndarray(S,3): points C(u)."""
        return self.derivatives(u)[0]

    def curvature(self, u: np.ndarray) -> np.ndarray:
        """ndarray(S): true curvature at u (mm^-1)."""
        d = self.derivatives(u)
        return curvature(d[1], d[2])

    def curvature_along(self, spacing_mm: float) -> np.ndarray:
        """ndarray(S): true curvature at the parameters ``spacing_mm`` apart along the curve
        (:meth:`arc_length_parameters`); computed once per spacing (read-only)."""
        key = ("curvature", float(spacing_mm))
        if key not in self._memo:
            kappa = self.curvature(self.arc_length_parameters(spacing_mm))
            kappa.setflags(write=False)
            self._memo[key] = kappa
        return self._memo[key]

    def length(self, samples: int = 2001) -> float:
        """Arc length (mm), trapezoidal rule over ``samples`` uniform u."""
        u = np.linspace(0.0, 1.0, samples)
        d = self.derivatives(u)
        return float(trapezoid_length(np.linalg.norm(d[1], axis=-1), u))

    def arc_length_parameters(self, spacing_mm: float, oversample: int = 8) -> np.ndarray:
        """Parameters u with consecutive points about ``spacing_mm`` apart along the curve.

        The cumulative chord length on a dense u grid (``oversample`` points per target
        spacing) is inverted by linear interpolation; u[0] = 0 and u[-1] = 1. The number
        of intervals is ceil(length / spacing), so no gap exceeds the spacing by more than
        the dense grid's chord error.
        """
        rough = max(float(length(self.control_points)), 1e-9)
        dense_u = np.linspace(0.0, 1.0, max(64, int(np.ceil(rough / spacing_mm * oversample)) + 1))
        cum = cumulative_length(self.evaluate(dense_u))
        count = max(1, int(np.ceil(cum[-1] / spacing_mm)))
        targets = np.linspace(0.0, cum[-1], count + 1)
        u = np.interp(targets, cum, dense_u)
        u[0], u[-1] = 0.0, 1.0
        return u

    def resample(self, spacing_mm: float) -> np.ndarray:
        """ndarray(N,3): points along the curve about ``spacing_mm`` apart, ends included."""
        return self.evaluate(self.arc_length_parameters(spacing_mm))

    def to_dict(self) -> dict:
        """The plan.json ``curve`` object (CONTRACTS §3)."""
        return {
            "type": "nurbs",
            "degree": int(self.degree),
            "control_points": np.asarray(self.control_points, dtype=float).tolist(),
            "weights": np.asarray(self.weights, dtype=float).tolist(),
            "knots": np.asarray(self.knots, dtype=float).tolist(),
        }

    @classmethod
    def from_dict(cls, obj: dict) -> "NurbsCurve":
        return cls(degree=int(obj["degree"]), control_points=np.asarray(obj["control_points"], dtype=float),
                   weights=np.asarray(obj["weights"], dtype=float), knots=np.asarray(obj["knots"], dtype=float))
