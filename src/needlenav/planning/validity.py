"""Is this point free? The one validity test of the searches, and the safety margin d_safe.

Definition: a point q is free for a needle of radius r with margin m(q) when it lies in
the workspace (inside the grid, and in a brain-mask voxel, nearest voxel), its
*interpolated* surface clearance s_i(q) (trilinear clearance - r, CONTRACTS §2's field for
search) is >= m(q), and its *exact* surface clearance s_x(q) (distance to the nearest
obstacle voxel centre - r) is >= 0::

    free(q) = inside(q)  and  s_i(q) >= m(q)  and  (s_i(q) >= E  or  s_x(q) >= 0)

E is the field's overestimate bound (:func:`needlenav.scene.clearance.interpolation_overestimate`,
0.262 mm for 1 mm voxels): s_x >= s_i - E everywhere, so s_i >= E proves s_x >= 0 and the
exact distance is needed only in the band s_i < E. (The band is set by the hard constraint
s_x >= 0, not by m: with m >= E no point needs the exact check.) So the searches never
accept a point that the exact verification rejects; where the field underestimates
(ridges between obstacles) they may reject one it accepts — the price of keeping the
margin semantics of d_safe on the interpolated field. :meth:`Scene.is_free
<needlenav.scene.scene.Scene.is_free>` is that definition in NumPy/SciPy; verification
uses the exact Scene.surface_clearance, the searches use this module.

The safety margin (our reading of the thesis's d_safe, which "linearly increases as the
insertion proceeds")::

    d_safe(q) = min(margin_mm, slope * min(|q - EP|, |q - TP|))     (0 when margin_mm <= 0)

grows linearly with depth from the entry and shrinks again into the target, because the
target itself need only have surface clearance >= 0. :func:`safety_margin` computes it in
NumPy; margin_mm = 0 gives the plain test.

The searches (RRT* edges, EOP samples, OMPL states) call the test millions of times, so
it runs compiled (numba): :func:`lookup_point` is ``scipy.ndimage.map_coordinates(order=1,
mode="nearest")`` re-written for one world point — the voxel coordinate is clamped to
[0, n-1] per axis and the 8 neighbours are blended — with the Volume's inside test (voxel
coordinate within [-0.5, n-0.5]) and the brain mask's nearest voxel, through one
world->voxel transform (the obstacle grid's). :func:`obstacle_within` is the exact local
check of the band: it scans the obstacle voxels v with |u_i - v_i| <= r |row_i(A^-1)|
(u = A^-1 q; Cauchy-Schwarz: every centre within r of q is in that index box, for any
affine) and stops at the first centre with |A (u - v)| < r; :func:`certified_free` joins
the two, :func:`point_free_margin` adds d_safe and :func:`edge_free_margin` walks a straight
edge with it (the RRT*'s compiled tree, :mod:`needlenav.planning.rrt_star`). Arrays of points go through
:meth:`FieldLookup.free_points` / ``free_points_margin``, OMPL's one state at a time
through :meth:`FieldLookup.point_free`. The NumPy reference
(:meth:`FreeSpace.points_free_reference`, i.e. ``Scene.is_free``) is tested against the
kernel (tests/test_rrt_star.py, tests/test_exact_clearance.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numba
import numpy as np

from .problem import PlanningProblem


def safety_margin(points: np.ndarray, entry: np.ndarray, target: np.ndarray, margin_mm: float,
                  slope: float) -> np.ndarray:
    """d_safe (mm) at world points ndarray(...,3): ndarray(...); zeros when ``margin_mm`` <= 0."""
    if margin_mm <= 0:
        return np.zeros(np.shape(points)[:-1])
    depth = np.minimum(np.linalg.norm(points - entry, axis=-1), np.linalg.norm(points - target, axis=-1))
    return np.minimum(margin_mm, slope * depth)


@numba.njit(cache=True, inline="always")
def lookup_point(x0, y0, z0, grid, inv, has_mask, mask):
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


@numba.njit(cache=True, inline="always")
def obstacle_within(x0, y0, z0, occ, inv, fwd, reach, radius):
    """True when some obstacle voxel centre lies closer than ``radius`` (mm) to the world point.

    ``occ``: bool obstacle grid; ``inv``: world->voxel ndarray(4,4); ``fwd``: the voxel->world
    linear part ndarray(3,3) (so |q - c_v| = |fwd (u - v)|); ``reach``: ndarray(3), the index
    half-widths radius * |row_i(inv)| (slightly widened), beyond which no centre can be within
    ``radius``."""
    ni, nj, nk = occ.shape
    u0 = inv[0, 0] * x0 + inv[0, 1] * y0 + inv[0, 2] * z0 + inv[0, 3]
    u1 = inv[1, 0] * x0 + inv[1, 1] * y0 + inv[1, 2] * z0 + inv[1, 3]
    u2 = inv[2, 0] * x0 + inv[2, 1] * y0 + inv[2, 2] * z0 + inv[2, 3]
    i_lo, i_hi = max(int(np.ceil(u0 - reach[0])), 0), min(int(np.floor(u0 + reach[0])), ni - 1)
    j_lo, j_hi = max(int(np.ceil(u1 - reach[1])), 0), min(int(np.floor(u1 + reach[1])), nj - 1)
    k_lo, k_hi = max(int(np.ceil(u2 - reach[2])), 0), min(int(np.floor(u2 + reach[2])), nk - 1)
    r2 = radius * radius
    for i in range(i_lo, i_hi + 1):
        di = u0 - i
        for j in range(j_lo, j_hi + 1):
            dj = u1 - j
            ax = fwd[0, 0] * di + fwd[0, 1] * dj
            ay = fwd[1, 0] * di + fwd[1, 1] * dj
            az = fwd[2, 0] * di + fwd[2, 1] * dj
            for k in range(k_lo, k_hi + 1):
                if occ[i, j, k]:
                    dk = u2 - k
                    dx = ax + fwd[0, 2] * dk
                    dy = ay + fwd[1, 2] * dk
                    dz = az + fwd[2, 2] * dk
                    if dx * dx + dy * dy + dz * dz < r2:
                        return True
    return False


@numba.njit(cache=True, inline="always")
def certified_free(x, y, z, ins, sc, required, band, occ, inv, fwd, reach, radius):
    """The free test of one point from its lookup (``ins``, interpolated surface clearance
    ``sc``): inside, sc >= required, and — in the band sc < ``band`` (= E) — no obstacle
    centre closer than ``radius``. For compiled callers that read :func:`lookup_point`
    themselves (the EOP kernel)."""
    if not ins or sc < required:
        return False
    if sc < band:
        return not obstacle_within(x, y, z, occ, inv, fwd, reach, radius)
    return True


@numba.njit(cache=True, inline="always")
def point_free_margin(x, y, z, entry, target, margin, slope, grid, inv, has_mask, mask, radius, occ, fwd, reach,
                      band):
    """One world point free with the d_safe of :func:`safety_margin` (its compiled twin); the
    arguments after ``slope`` are :meth:`FieldLookup.kernel_args`."""
    de = np.sqrt((x - entry[0]) ** 2 + (y - entry[1]) ** 2 + (z - entry[2]) ** 2)
    dt = np.sqrt((x - target[0]) ** 2 + (y - target[1]) ** 2 + (z - target[2]) ** 2)
    req = min(margin, slope * min(de, dt)) if margin > 0 else 0.0
    ins, v = lookup_point(x, y, z, grid, inv, has_mask, mask)
    return certified_free(x, y, z, ins, v - radius, req, band, occ, inv, fwd, reach, radius)


@numba.njit(cache=True)
def _free_points(pts, required, grid, inv, has_mask, mask, radius, occ, fwd, reach, band, out):
    """out[i] = point i free (module docstring) with margin required[i]."""
    for i in range(pts.shape[0]):
        x, y, z = pts[i, 0], pts[i, 1], pts[i, 2]
        ins, v = lookup_point(x, y, z, grid, inv, has_mask, mask)
        out[i] = certified_free(x, y, z, ins, v - radius, required[i], band, occ, inv, fwd, reach, radius)


@numba.njit(cache=True)
def _free_points_margin(pts, entry, target, margin, slope, grid, inv, has_mask, mask, radius, occ, fwd, reach,
                        band, out):
    """As _free_points with required = d_safe (computed in the kernel)."""
    for i in range(pts.shape[0]):
        out[i] = point_free_margin(pts[i, 0], pts[i, 1], pts[i, 2], entry, target, margin, slope, grid, inv,
                                   has_mask, mask, radius, occ, fwd, reach, band)


@numba.njit(cache=True)
def _rows_free_margin(pts, entry, target, margin, slope, grid, inv, has_mask, mask, radius, occ, fwd, reach, band,
                      out):
    """out[r] = every point of row r free (d_safe in the kernel); a row stops at its first blocked point."""
    for r in range(pts.shape[0]):
        ok = True
        for i in range(pts.shape[1]):
            if not point_free_margin(pts[r, i, 0], pts[r, i, 1], pts[r, i, 2], entry, target, margin, slope, grid,
                                     inv, has_mask, mask, radius, occ, fwd, reach, band):
                ok = False
                break
        out[r] = ok


@numba.njit(cache=True, inline="always")
def edge_free_margin(ax, ay, az, bx, by, bz, step, entry, target, margin, slope, grid, inv, has_mask, mask, radius,
                     occ, fwd, reach, band):
    """The straight edge a -> b free: its points at max(2, ceil(|b - a| / step) + 1) even
    parameters (ends included, so no two checked points are more than ``step`` apart) all
    pass :func:`point_free_margin`; stops at the first blocked point."""
    dx, dy, dz = bx - ax, by - ay, bz - az
    count = max(2, int(np.ceil(np.sqrt(dx * dx + dy * dy + dz * dz) / step)) + 1)
    for i in range(count):
        t = i / (count - 1)
        if not point_free_margin(ax + t * dx, ay + t * dy, az + t * dz, entry, target, margin, slope, grid, inv,
                                 has_mask, mask, radius, occ, fwd, reach, band):
            return False
    return True


_NO_POINT = np.zeros(3)


class FieldLookup:
    """The scene's clearance grid, world->voxel matrix and mask, ready for the compiled test.

    ``transform`` (ndarray(4,4), optional): points are given in a local frame with
    world = transform @ local (the OMPL Vana planner plans in the entry->target frame).
    The EOP's compiled curve evaluation (:mod:`needlenav.planning.kernels`) reads the same
    arrays: ``grid`` (clearance, float32), ``inv`` (world->voxel 4x4, with the transform),
    ``has_mask``/``mask``, ``radius``, and for the exact certificate ``occ`` (bool obstacle
    grid), ``fwd`` (voxel->world linear part 3x3), ``reach`` (index half-widths, ndarray(3))
    and ``band`` (E, mm).
    """

    def __init__(self, scene, radius_mm: float, transform: np.ndarray | None = None):
        inv = np.linalg.inv(scene.obstacles.affine)
        if transform is not None:
            inv = inv @ transform
        self.grid = np.ascontiguousarray(scene.clearance.clearance_grid)
        self.inv = np.ascontiguousarray(inv)
        self.has_mask = scene.brain is not None
        self.mask = (np.ascontiguousarray(np.asarray(scene.brain.data, dtype=np.bool_)) if self.has_mask
                     else np.zeros((1, 1, 1), dtype=np.bool_))
        self.radius = float(radius_mm)
        self.occ = np.ascontiguousarray(scene.clearance.occupied, dtype=np.bool_)
        # |q - c_v| = |A (u - v)| in world mm: the transform is rigid, so A is the affine's own
        self.fwd = np.ascontiguousarray(scene.obstacles.affine[:3, :3], dtype=np.float64)
        # a centre within r of q has |u_i - v_i| <= r |row_i(inv)|; widened against rounding
        self.reach = np.ascontiguousarray(self.radius * np.linalg.norm(inv[:3, :3], axis=1) * (1 + 1e-9) + 1e-9)
        self.band = float(scene.clearance.overestimate_mm)

    def _exact_arrays(self):
        return self.occ, self.fwd, self.reach, self.band

    def kernel_args(self) -> tuple:
        """The arrays a compiled caller passes after (entry, target, margin, slope) to
        :func:`point_free_margin` / :func:`edge_free_margin`."""
        return (self.grid, self.inv, self.has_mask, self.mask, self.radius) + self._exact_arrays()

    def free_points(self, points: np.ndarray, required: np.ndarray) -> np.ndarray:
        """bool ndarray(...): inside the workspace and surface clearance >= required."""
        pts = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        req = np.ascontiguousarray(np.broadcast_to(np.asarray(required, dtype=np.float64),
                                                   np.shape(points)[:-1]).reshape(-1))
        out = np.empty(len(pts), dtype=np.bool_)
        _free_points(pts, req, self.grid, self.inv, self.has_mask, self.mask, self.radius, *self._exact_arrays(), out)
        return out.reshape(np.shape(points)[:-1])

    def free_points_margin(self, points: np.ndarray, entry, target, margin: float, slope: float) -> np.ndarray:
        """bool ndarray(...): free with the d_safe ramp computed in the kernel."""
        pts = np.ascontiguousarray(np.asarray(points, dtype=np.float64).reshape(-1, 3))
        out = np.empty(len(pts), dtype=np.bool_)
        _free_points_margin(pts, np.asarray(entry, dtype=np.float64), np.asarray(target, dtype=np.float64),
                            float(margin), float(slope), self.grid, self.inv, self.has_mask, self.mask,
                            self.radius, *self._exact_arrays(), out)
        return out.reshape(np.shape(points)[:-1])

    def point_free(self, x: float, y: float, z: float, entry=None, target=None, margin: float = 0.0,
                   slope: float = 0.0) -> bool:
        """One point (a Python bool, for OMPL's validity callback); d_safe as in free_points_margin."""
        e = _NO_POINT if entry is None else np.asarray(entry, dtype=np.float64)
        t = _NO_POINT if target is None else np.asarray(target, dtype=np.float64)
        return bool(point_free_margin(float(x), float(y), float(z), e, t, float(margin), float(slope),
                                      *self.kernel_args()))


@dataclass(frozen=True, eq=False)
class FreeSpace:
    """Which points and straight edges the needle may occupy in one problem.

    A point q is free when it lies in the workspace, its interpolated surface clearance is at
    least d_safe(q) (:func:`safety_margin` with ``margin_mm`` and ``slope``, from the problem's
    entry and target) and — certified exactly where the field may lie, the module docstring —
    its exact surface clearance is >= 0. margin_mm = 0 gives the plain test.
    """

    problem: PlanningProblem
    margin_mm: float = 0.0
    slope: float = 0.2

    def required(self, points: np.ndarray) -> np.ndarray:
        """d_safe ndarray(...) at world points ndarray(...,3)."""
        p = self.problem
        return safety_margin(points, p.entry, p.target, self.margin_mm, self.slope)

    @cached_property
    def lookup(self) -> FieldLookup:
        """The compiled field lookup of the problem's scene and needle."""
        return FieldLookup(self.problem.scene, self.problem.needle.radius_mm)

    def points_free(self, points: np.ndarray, required: np.ndarray | None = None) -> np.ndarray:
        """bool ndarray(...) for world points ndarray(...,3) (``required``: precomputed d_safe)."""
        if required is None:
            p = self.problem
            return self.lookup.free_points_margin(points, p.entry, p.target, self.margin_mm, self.slope)
        return self.lookup.free_points(points, required)

    def points_free_reference(self, points: np.ndarray, required: np.ndarray | None = None) -> np.ndarray:
        """The same test in NumPy/SciPy (``Scene.is_free``): the reference of the compiled one."""
        need = self.required(points) if required is None else required
        return self.problem.scene.is_free(points, self.problem.needle.radius_mm, need)

    def kernel_args(self) -> tuple:
        """(entry, target, margin, slope, *FieldLookup.kernel_args()): what a compiled caller
        passes to :func:`point_free_margin` / :func:`edge_free_margin` for this test."""
        p = self.problem
        return (np.asarray(p.entry, dtype=np.float64), np.asarray(p.target, dtype=np.float64), float(self.margin_mm),
                float(self.slope)) + self.lookup.kernel_args()

    def rows_free(self, points: np.ndarray) -> np.ndarray:
        """bool ndarray(R): all points of each row of ndarray(R, S, 3) free — ``points_free(points).all(-1)``,
        but each row stops at its first blocked point (candidate curves, straight edges)."""
        pts = np.ascontiguousarray(np.asarray(points, dtype=np.float64))
        out = np.empty(pts.shape[0], dtype=np.bool_)
        if pts.shape[0] and pts.shape[1]:
            _rows_free_margin(pts, *self.kernel_args(), out)
        else:
            out[:] = True
        return out

    def point_free(self, x: float, y: float, z: float) -> bool:
        """One point, as a Python bool (OMPL's state validity callback)."""
        p = self.problem
        return self.lookup.point_free(x, y, z, p.entry, p.target, self.margin_mm, self.slope)

    def edges_free(self, starts: np.ndarray, ends: np.ndarray, step_mm: float) -> np.ndarray:
        """bool ndarray(E): is each straight edge starts[e] -> ends[e] free (sampled <= step apart)."""
        starts = np.atleast_2d(starts)
        ends = np.atleast_2d(ends)
        if len(starts) == 0:
            return np.zeros(0, dtype=bool)
        longest = float(np.max(np.linalg.norm(ends - starts, axis=1)))
        count = max(2, int(np.ceil(longest / step_mm)) + 1)
        t = np.linspace(0.0, 1.0, count)
        pts = starts[:, None, :] + t[None, :, None] * (ends - starts)[:, None, :]
        return self.rows_free(pts)
