"""Compiled kernel for the EOP's inner loop (numba), with the NumPy path as reference.

The profile of a planning run (benchmarks/bench_planning.py --profile) put ~80 % of the
time in evaluating individuals: the rational curve and its derivatives (NURBS Book
eq. 4.8), the curvature |C'xC''|/|C'|^3 and a trilinear clearance lookup per sample,
each a dozen small NumPy calls on (T, S) arrays. This kernel does the same arithmetic in
one pass, using that only p + 1 basis functions are non-zero at each u (the compact basis
``B[k, s, j] = N^(k)_{first[s]+j, p}(u_s)``).

The free test per sample is the validity test's compiled one
(:mod:`needlenav.planning.validity`: :func:`lookup_point`, then :func:`certified_free`,
which checks the exact distance wherever the interpolated field may overestimate it), so
the EOP accepts no sample that the exact verification rejects. Verification never uses
this kernel — it uses the Scene — so a rounding difference here can only cost a rejected
candidate. ``tests/test_eop.py`` checks that this kernel and the NumPy path
(``EOPParams(use_numba=False)``) agree.
"""

from __future__ import annotations

import numba
import numpy as np

from .validity import FieldLookup, certified_free, lookup_point


def compact_basis(basis: np.ndarray, degree: int) -> tuple[np.ndarray, np.ndarray]:
    """Dense basis ndarray(3, S, n) -> (first ndarray(S) int64, compact ndarray(3, S, p+1))."""
    nonzero = basis[0] > 0
    n = basis.shape[2]
    first = np.argmax(nonzero, axis=1)
    first = np.clip(first, 0, n - degree - 1).astype(np.int64)
    idx = first[:, None] + np.arange(degree + 1)[None, :]
    compact = np.take_along_axis(basis, np.broadcast_to(idx[None], (3,) + idx.shape), axis=2)
    return first, np.ascontiguousarray(compact)


@numba.njit(cache=True)
def _kernel(W, P, B, first, grid, inv, has_mask, mask, radius, required, band, occ, fwd, reach, pts, kappa, speed,
            free):
    T, n = W.shape
    S = B.shape[1]
    m = B.shape[2]
    for t in range(T):
        for s in range(S):
            # A^(k) = sum N^(k) w P and w^(k) = sum N^(k) w over the p+1 non-zero functions
            ax = ay = az = bx = by = bz = qx = qy = qz = 0.0
            w0 = w1 = w2 = 0.0
            for j in range(m):
                i = first[s] + j
                wi = W[t, i]
                b0 = B[0, s, j] * wi
                b1 = B[1, s, j] * wi
                b2 = B[2, s, j] * wi
                w0 += b0
                w1 += b1
                w2 += b2
                px, py, pz = P[i, 0], P[i, 1], P[i, 2]
                ax += b0 * px
                ay += b0 * py
                az += b0 * pz
                bx += b1 * px
                by += b1 * py
                bz += b1 * pz
                qx += b2 * px
                qy += b2 * py
                qz += b2 * pz
            # NURBS Book eq. 4.8: C = A/w, C' = (A' - w'C)/w, C'' = (A'' - 2w'C' - w''C)/w
            cx0, cy0, cz0 = ax / w0, ay / w0, az / w0
            dx, dy, dz = (bx - w1 * cx0) / w0, (by - w1 * cy0) / w0, (bz - w1 * cz0) / w0
            ex = (qx - 2.0 * w1 * dx - w2 * cx0) / w0
            ey = (qy - 2.0 * w1 * dy - w2 * cy0) / w0
            ez = (qz - 2.0 * w1 * dz - w2 * cz0) / w0
            cx = dy * ez - dz * ey
            cy = dz * ex - dx * ez
            cz = dx * ey - dy * ex
            sp = np.sqrt(dx * dx + dy * dy + dz * dz)
            speed[t, s] = sp
            kappa[t, s] = np.sqrt(cx * cx + cy * cy + cz * cz) / (sp * sp * sp) if sp > 1e-12 else np.inf
            pts[t, s, 0] = cx0
            pts[t, s, 1] = cy0
            pts[t, s, 2] = cz0
            ins, v = lookup_point(cx0, cy0, cz0, grid, inv, has_mask, mask)
            free[t, s] = certified_free(cx0, cy0, cz0, ins, v - radius, required[s], band, occ, inv, fwd, reach,
                                        radius)


def evaluate(field: FieldLookup, W, P, first, B, required):
    """Curves of weights W (T,n) at the samples of the compact basis (first, B) over the
    control points P (n,3), with d_safe ``required`` (S,) per sample: (points (T,S,3),
    kappa (T,S), speed (T,S), free (T,S) bool), the field read through ``field``."""
    W = np.ascontiguousarray(np.atleast_2d(W), dtype=np.float64)
    T, S = W.shape[0], B.shape[1]
    pts = np.empty((T, S, 3))
    kappa = np.empty((T, S))
    speed = np.empty((T, S))
    free = np.empty((T, S), dtype=np.bool_)
    _kernel(W, P, B, first, field.grid, field.inv, field.has_mask, field.mask, field.radius,
            np.ascontiguousarray(required, dtype=np.float64), field.band, field.occ, field.fwd, field.reach,
            pts, kappa, speed, free)
    return pts, kappa, speed, free
