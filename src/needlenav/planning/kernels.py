"""Compiled kernel for the EOP's inner loop (numba), with the NumPy path as reference.

The profile of a planning run (benchmarks/bench_planning.py --profile) put ~80 % of the
time in evaluating individuals: the rational curve and its derivatives (NURBS Book
eq. 4.8), the curvature |C'xC''|/|C'|^3 and a trilinear clearance lookup per sample,
each a dozen small NumPy calls on (T, S) arrays. This kernel does the same arithmetic in
one pass, using that only p + 1 basis functions are non-zero at each u (the compact basis
``B[k, s, j] = N^(k)_{first[s]+j, p}(u_s)``).

:func:`evaluate_objective` goes on, in the same pass, to what ``Evaluator.evaluate`` derives
from those samples — the trapezoid segments and length, the SD of curvature, #P_o, #P_c and
F_obj — and to the obstacle and curvature counts within each weight's support (a contiguous
sample range, so a difference of prefix sums): the Python/NumPy work per evaluation had come
to cost as much as the kernel. Its sums follow NumPy's pairwise order (:func:`pairwise_sum`)
and np.std's formula, so F_obj is bit-identical to the NumPy formulas applied to the same
samples, and every comparison of the EOP decides as before. :func:`relax_choice` is the
relaxation's local objective (eop._relax_reference) in the same way.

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


@numba.njit(cache=True, inline="always")
def _curve_sample(W, t, s, P, B, first):
    """Point, speed |C'| and curvature |C'xC''|/|C'|^3 of curve t at sample s."""
    ax = ay = az = bx = by = bz = qx = qy = qz = 0.0
    w0 = w1 = w2 = 0.0
    # A^(k) = sum N^(k) w P and w^(k) = sum N^(k) w over the p+1 non-zero functions
    for j in range(B.shape[2]):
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
    kap = np.sqrt(cx * cx + cy * cy + cz * cz) / (sp * sp * sp) if sp > 1e-12 else np.inf
    return cx0, cy0, cz0, sp, kap


@numba.njit(cache=True)
def _kernel(W, P, B, first, grid, inv, has_mask, mask, radius, required, band, occ, fwd, reach, pts, kappa, speed,
            free):
    T = W.shape[0]
    S = B.shape[1]
    for t in range(T):
        for s in range(S):
            cx0, cy0, cz0, sp, kap = _curve_sample(W, t, s, P, B, first)
            speed[t, s] = sp
            kappa[t, s] = kap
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


@numba.njit(cache=True, inline="always")
def _pairwise_block(a, lo, n):
    """NumPy's pairwise_sum for n <= 128: sequential below 8, else 8 interleaved partial sums."""
    if n < 8:
        res = 0.0
        for i in range(lo, lo + n):
            res += a[i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    while i < n - (n % 8):
        j = lo + i
        r0 += a[j]
        r1 += a[j + 1]
        r2 += a[j + 2]
        r3 += a[j + 3]
        r4 += a[j + 4]
        r5 += a[j + 5]
        r6 += a[j + 6]
        r7 += a[j + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@numba.njit(cache=True)
def pairwise_sum(a, lo, n):
    """sum(a[lo:lo+n]) in NumPy's order (pairwise_sum of numpy/_core/src/umath/loops_utils.h.src:
    blocks of <= 128, longer ranges split at n/2 rounded down to a multiple of 8), so that ``np.sum``
    of a contiguous array and this kernel agree to the last bit. The recursion is unrolled onto a
    stack (numba's cache mis-loads recursive functions)."""
    if n <= 128:
        return _pairwise_block(a, lo, n)
    t_lo = np.empty(130, dtype=np.int64)
    t_n = np.empty(130, dtype=np.int64)
    t_done = np.empty(130, dtype=np.bool_)
    vals = np.empty(130)
    sp, vp = 0, 0
    t_lo[0], t_n[0], t_done[0] = lo, n, False
    while sp >= 0:
        m = t_n[sp]
        if m <= 128:
            vals[vp] = _pairwise_block(a, t_lo[sp], m)
            vp += 1
            sp -= 1
        elif not t_done[sp]:
            t_done[sp] = True
            n2 = m // 2
            n2 -= n2 % 8
            l0 = t_lo[sp]
            t_lo[sp + 1], t_n[sp + 1], t_done[sp + 1] = l0 + n2, m - n2, False  # right half, summed second
            t_lo[sp + 2], t_n[sp + 2], t_done[sp + 2] = l0, n2, False  # left half, summed first
            sp += 2
        else:
            vals[vp - 2] = vals[vp - 2] + vals[vp - 1]  # left + right
            vp -= 1
            sp -= 1
    return vals[0]


@numba.njit(cache=True)
def _objective_kernel(W, P, B, first, grid, inv, has_mask, mask, radius, required, band, occ, fwd, reach, du, lo,
                      hi, k_lim, alpha, beta, gamma, delta):
    T, n = W.shape
    S = B.shape[1]
    kappa = np.empty((T, S))
    seg = np.empty((T, max(S - 1, 0)))
    obst = np.empty((T, S), dtype=np.bool_)
    curv = np.empty((T, S), dtype=np.bool_)
    length = np.empty(T)
    sd = np.empty(T)
    F = np.empty(T)
    cnt_obst = np.empty((T, n), dtype=np.int64)
    cnt_curv = np.empty((T, n), dtype=np.int64)
    n_obst = np.empty(T, dtype=np.int64)
    n_curv = np.empty(T, dtype=np.int64)
    speed = np.empty(S)
    dev = np.empty(S)
    cum_o = np.empty(S + 1, dtype=np.int64)
    cum_c = np.empty(S + 1, dtype=np.int64)
    for t in range(T):
        cum_o[0] = 0
        cum_c[0] = 0
        for s in range(S):
            cx0, cy0, cz0, sp, kap = _curve_sample(W, t, s, P, B, first)
            speed[s] = sp
            kappa[t, s] = kap
            ins, v = lookup_point(cx0, cy0, cz0, grid, inv, has_mask, mask)
            bad = not certified_free(cx0, cy0, cz0, ins, v - radius, required[s], band, occ, inv, fwd, reach, radius)
            over = kap > k_lim
            obst[t, s] = bad
            curv[t, s] = over
            cum_o[s + 1] = cum_o[s] + (1 if bad else 0)
            cum_c[s + 1] = cum_c[s] + (1 if over else 0)
        for s in range(S - 1):
            seg[t, s] = 0.5 * (speed[s + 1] + speed[s]) * du[s]
        # the same operations, in the same order, as Evaluator.evaluate's NumPy formulas
        # (np.sum's pairwise order, np.std = sqrt(mean((x - mean(x))^2))): F is bit-identical
        ln = pairwise_sum(seg[t], 0, S - 1)
        length[t] = ln if np.isfinite(ln) else 1e9
        mean = pairwise_sum(kappa[t], 0, S) / S
        for s in range(S):
            x = kappa[t, s] - mean
            dev[s] = x * x
        v = np.sqrt(pairwise_sum(dev, 0, S) / S)
        sd[t] = v if np.isfinite(v) else 1e6
        n_obst[t] = cum_o[S]
        n_curv[t] = cum_c[S]
        F[t] = alpha * length[t] + beta * float(cum_o[S]) + gamma * float(cum_c[S]) + delta * sd[t]
        # flags within each weight's support: a contiguous sample range [lo, hi)
        for k in range(n):
            cnt_obst[t, k] = cum_o[hi[k]] - cum_o[lo[k]]
            cnt_curv[t, k] = cum_c[hi[k]] - cum_c[lo[k]]
    return kappa, seg, obst, curv, length, sd, F, cnt_obst, cnt_curv, n_obst, n_curv


def evaluate_objective(field: FieldLookup, W, P, first, B, required, du, lo, hi, k_lim, alpha, beta, gamma, delta):
    """Evaluator.evaluate in one pass: (kappa, seg, obst, curv, length, sd, F, per-support obstacle and
    curvature counts (T,n), their totals (T,)) of weights W (T,n); ``du`` = diff(u), ``[lo[k], hi[k])``
    the samples in the support of weight k."""
    W = np.ascontiguousarray(W, dtype=np.float64)
    return _objective_kernel(W, P, B, first, field.grid, field.inv, field.has_mask, field.mask, field.radius,
                             required, field.band, field.occ, field.fwd, field.reach, du, lo, hi, k_lim, alpha,
                             beta, gamma, delta)


@numba.njit(cache=True)
def ladder(w, ks, factors, w_min, w_max):
    """Rows w with w[ks] * factors[j] clipped to [w_min, w_max] (ndarray(J, n)), as np.clip does it."""
    J, n = factors.shape[0], w.shape[0]
    W = np.empty((J, n))
    for j in range(J):
        for i in range(n):
            W[j, i] = w[i]
        for k in ks:
            W[j, k] = min(max(w[k] * factors[j], w_min), w_max)
    return W


@numba.njit(cache=True)
def repair_choice(allowed, c_own, own):
    """Per column of the ladder: the first allowed step with no flag left, else the allowed step with
    the fewest flags below ``own`` (the first of equals), else -1."""
    J, K = c_own.shape
    out = np.full(K, -1, dtype=np.int64)
    for col in range(K):
        for j in range(J):
            if allowed[j, col] and c_own[j, col] == 0:
                out[col] = j
                break
        if out[col] >= 0:
            continue
        best = own[col]
        for j in range(J):
            if allowed[j, col] and c_own[j, col] < best:
                best = c_own[j, col]
                out[col] = j
    return out


@numba.njit(cache=True)
def relax_choice(seg, kappa, cnt_obst, cnt_curv, k0, seg0, sd0, ks, lo, hi, alpha, delta):
    """eop._relax_reference's choice per weight ks[col] of the ladder rows (seg, kappa (J,.), per-support
    counts (J,n); a row with a flag in the support of ks[col] is infeasible for it): the row with the lowest local objective if it is < 0, else -1 (a NaN anywhere: -1, as
    np.argmin). Same operations in the same order as the NumPy code: the support's masked gathers are
    F-ordered for J > 1, so NumPy sums them sequentially; other sums are pairwise."""
    J = seg.shape[0]
    S = k0.shape[0]
    sq0 = k0 * k0
    s1 = pairwise_sum(k0, 0, S)
    s2 = pairwise_sum(sq0, 0, S)
    out = np.full(ks.shape[0], -1, dtype=np.int64)
    row_d = np.empty(S)
    row_k = np.empty(S)
    row_q = np.empty(S)
    for col in range(ks.shape[0]):
        k = ks[col]
        a, b = lo[k], hi[k]
        ia, ib = (max(a - 1, 0), min(b, S - 1)) if a < b else (0, 0)  # segments touching the support
        c1 = pairwise_sum(k0, a, b - a)
        c2 = pairwise_sum(sq0, a, b - a)
        best, best_j, has_nan = np.inf, 0, False
        for j in range(J):
            if J > 1:
                dl = 0.0
                for i in range(ia, ib):
                    dl += seg[j, i] - seg0[i]
                r1 = 0.0
                r2 = 0.0
                for s in range(a, b):
                    x = kappa[j, s]
                    r1 += x
                    r2 += x * x
            else:
                for i in range(ia, ib):
                    row_d[i - ia] = seg[j, i] - seg0[i]
                for s in range(a, b):
                    row_k[s - a] = kappa[j, s]
                    row_q[s - a] = kappa[j, s] * kappa[j, s]
                dl = pairwise_sum(row_d, 0, ib - ia)
                r1 = pairwise_sum(row_k, 0, b - a)
                r2 = pairwise_sum(row_q, 0, b - a)
            t1 = s1 - c1 + r1
            t2 = s2 - c2 + r2
            m = t1 / S
            var = t2 / S - m * m
            if var < 0.0:  # np.maximum(var, 0): a NaN stays NaN
                var = 0.0
            local = alpha * dl + delta * (np.sqrt(var) - sd0)
            if cnt_obst[j, k] > 0 or cnt_curv[j, k] > 0:
                local = np.inf
            if np.isnan(local):
                has_nan = True
                break
            if local < best or j == 0:
                best, best_j = local, j
        if not has_nan and best < 0:
            out[col] = best_j
    return out
