"""Compiled kernel for the EOP's inner loop (numba), with the NumPy path as reference.

The profile of a planning run (benchmarks/bench_planning.py --profile) put ~80 % of the
time in evaluating individuals: the rational curve and its derivatives (NURBS Book
eq. 4.8), the curvature |C'xC''|/|C'|^3 and a trilinear clearance lookup per sample,
each a dozen small NumPy calls on (T, S) arrays. This kernel does the same arithmetic in
one pass, using that only p + 1 basis functions are non-zero at each u (the compact basis
``B[k, s, j] = N^(k)_{first[s]+j, p}(u_s)``).

The clearance lookup is ``scipy.ndimage.map_coordinates(order=1, mode="nearest")``
re-written: the voxel coordinate is clamped to [0, n-1] per axis and the 8 neighbours
are blended. The inside test is the Volume's (voxel coordinate within [-0.5, n-0.5]) and
the brain mask's nearest voxel. Verification never uses this kernel — it uses the
Scene's own field — so a rounding difference here can only cost a rejected candidate.
``tests/test_eop.py`` checks both paths agree.
"""

from __future__ import annotations

import numpy as np

try:  # numba is an optional extra ("speed"); the NumPy path is always there
    import numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    HAVE_NUMBA = False


def compact_basis(basis: np.ndarray, degree: int) -> tuple[np.ndarray, np.ndarray]:
    """Dense basis ndarray(3, S, n) -> (first ndarray(S) int64, compact ndarray(3, S, p+1))."""
    nonzero = basis[0] > 0
    n = basis.shape[2]
    first = np.argmax(nonzero, axis=1)
    first = np.clip(first, 0, n - degree - 1).astype(np.int64)
    idx = first[:, None] + np.arange(degree + 1)[None, :]
    compact = np.take_along_axis(basis, np.broadcast_to(idx[None], (3,) + idx.shape), axis=2)
    return first, np.ascontiguousarray(compact)


def _kernel_py(W, P, B, first, grid, inv, has_mask, mask, radius, pts, kappa, speed, sc, inside):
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
            ins, v = _lookup(cx0, cy0, cz0, grid, inv, has_mask, mask)
            inside[t, s] = ins
            sc[t, s] = v - radius


def _lookup_py(x0, y0, z0, grid, inv, has_mask, mask):
    """(inside workspace, clearance) at one world point: Volume.contains + nearest mask voxel,
    and map_coordinates(order=1, mode="nearest") on the clearance grid."""
    ni, nj, nk = grid.shape
    x = inv[0, 0] * x0 + inv[0, 1] * y0 + inv[0, 2] * z0 + inv[0, 3]
    y = inv[1, 0] * x0 + inv[1, 1] * y0 + inv[1, 2] * z0 + inv[1, 3]
    z = inv[2, 0] * x0 + inv[2, 1] * y0 + inv[2, 2] * z0 + inv[2, 3]
    ins = (x >= -0.5) and (x <= ni - 0.5) and (y >= -0.5) and (y <= nj - 0.5) and (z >= -0.5) and (z <= nk - 0.5)
    if ins and has_mask:
        ii = min(max(int(np.floor(x + 0.5)), 0), ni - 1)
        jj = min(max(int(np.floor(y + 0.5)), 0), nj - 1)
        kk = min(max(int(np.floor(z + 0.5)), 0), nk - 1)
        ins = mask[ii, jj, kk]
    # trilinear, mode "nearest": clamp the coordinate to the grid
    x = min(max(x, 0.0), ni - 1.0)
    y = min(max(y, 0.0), nj - 1.0)
    z = min(max(z, 0.0), nk - 1.0)
    i0 = min(int(np.floor(x)), max(ni - 2, 0))
    j0 = min(int(np.floor(y)), max(nj - 2, 0))
    k0 = min(int(np.floor(z)), max(nk - 2, 0))
    fx, fy, fz = x - i0, y - j0, z - k0
    i1, j1, k1 = min(i0 + 1, ni - 1), min(j0 + 1, nj - 1), min(k0 + 1, nk - 1)
    v = (grid[i0, j0, k0] * (1 - fx) * (1 - fy) * (1 - fz) + grid[i1, j0, k0] * fx * (1 - fy) * (1 - fz)
         + grid[i0, j1, k0] * (1 - fx) * fy * (1 - fz) + grid[i0, j0, k1] * (1 - fx) * (1 - fy) * fz
         + grid[i1, j1, k0] * fx * fy * (1 - fz) + grid[i1, j0, k1] * fx * (1 - fy) * fz
         + grid[i0, j1, k1] * (1 - fx) * fy * fz + grid[i1, j1, k1] * fx * fy * fz)
    return ins, v


def _free_points_py(pts, required, grid, inv, has_mask, mask, radius, out):
    """out[i] = point i inside the workspace with surface clearance >= required[i]."""
    for i in range(pts.shape[0]):
        ins, v = _lookup(pts[i, 0], pts[i, 1], pts[i, 2], grid, inv, has_mask, mask)
        out[i] = ins and (v - radius >= required[i])


def _free_points_margin_py(pts, entry, target, margin, slope, grid, inv, has_mask, mask, radius, out):
    """As _free_points with required = min(margin, slope * min(|p - entry|, |p - target|))."""
    for i in range(pts.shape[0]):
        x, y, z = pts[i, 0], pts[i, 1], pts[i, 2]
        de = np.sqrt((x - entry[0]) ** 2 + (y - entry[1]) ** 2 + (z - entry[2]) ** 2)
        dt = np.sqrt((x - target[0]) ** 2 + (y - target[1]) ** 2 + (z - target[2]) ** 2)
        req = min(margin, slope * min(de, dt)) if margin > 0 else 0.0
        ins, v = _lookup(x, y, z, grid, inv, has_mask, mask)
        out[i] = ins and (v - radius >= req)


if HAVE_NUMBA:
    _lookup = numba.njit(cache=True, inline="always")(_lookup_py)
    _kernel = numba.njit(cache=True)(_kernel_py)
    _free_points = numba.njit(cache=True)(_free_points_py)
    _free_points_margin = numba.njit(cache=True)(_free_points_margin_py)
else:  # pragma: no cover
    _lookup = _lookup_py
    _kernel = _free_points = _free_points_margin = None


class FieldLookup:
    """The scene's clearance grid, world->voxel matrix and mask, ready for the kernels."""

    def __init__(self, scene, radius_mm: float):
        self.grid = np.ascontiguousarray(scene.clearance.clearance_grid)
        self.inv = np.ascontiguousarray(np.linalg.inv(scene.obstacles.affine))
        self.has_mask = scene.brain is not None
        self.mask = (np.ascontiguousarray(np.asarray(scene.brain.data, dtype=np.bool_)) if self.has_mask
                     else np.zeros((1, 1, 1), dtype=np.bool_))
        self.radius = float(radius_mm)

    def free_points(self, points: np.ndarray, required: np.ndarray) -> np.ndarray:
        """bool ndarray(...): inside the workspace and surface clearance >= required."""
        pts = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        req = np.ascontiguousarray(np.broadcast_to(np.asarray(required, dtype=np.float64),
                                                   np.shape(points)[:-1]).reshape(-1))
        out = np.empty(len(pts), dtype=np.bool_)
        _free_points(pts, req, self.grid, self.inv, self.has_mask, self.mask, self.radius, out)
        return out.reshape(np.shape(points)[:-1])

    def free_points_margin(self, points: np.ndarray, entry, target, margin: float, slope: float) -> np.ndarray:
        """bool ndarray(...): free with the d_safe ramp of FreeSpace computed in the kernel."""
        pts = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        out = np.empty(len(pts), dtype=np.bool_)
        _free_points_margin(pts, np.asarray(entry, dtype=np.float64), np.asarray(target, dtype=np.float64),
                            float(margin), float(slope), self.grid, self.inv, self.has_mask, self.mask,
                            self.radius, out)
        return out.reshape(np.shape(points)[:-1])

    def evaluate(self, W, P, first, B):
        """(points (T,S,3), kappa (T,S), speed (T,S), surface clearance (T,S), inside (T,S))."""
        W = np.ascontiguousarray(np.atleast_2d(W), dtype=np.float64)
        T, S = W.shape[0], B.shape[1]
        pts = np.empty((T, S, 3))
        kappa = np.empty((T, S))
        speed = np.empty((T, S))
        sc = np.empty((T, S))
        inside = np.empty((T, S), dtype=np.bool_)
        _kernel(W, P, B, first, self.grid, self.inv, self.has_mask, self.mask, self.radius,
                pts, kappa, speed, sc, inside)
        return pts, kappa, speed, sc, inside


def evaluate_samples(W, P, first, B, scene, radius):
    """(points, kappa, speed, surface clearance, inside) of weights W (T,n) via the kernel."""
    return FieldLookup(scene, radius).evaluate(W, np.ascontiguousarray(P, dtype=np.float64), first, B)
