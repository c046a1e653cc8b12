"""The clearance field: distance in mm from any world point to the nearest obstacle.

Definition (CONTRACTS §2): for a point, the Euclidean distance in mm to the nearest
obstacle voxel centre. Two evaluations of it live here:

- **interpolated** (:meth:`ClearanceField.clearance`, :meth:`~ClearanceField.surface_clearance`),
  for the searches: computed exactly at voxel centres by the Euclidean distance transform
  (``scipy.ndimage.distance_transform_edt`` with the voxel sizes as sampling) and
  trilinearly interpolated between voxel centres;
- **exact** (:meth:`ClearanceField.exact_clearance`, :meth:`~ClearanceField.exact_surface_clearance`),
  for verification, metrics and every check of an output: the true distance
  ``min_c |q - c|`` over all obstacle voxel centres c, at any world point q.

Surface clearance = clearance - needle radius.

Exact distance with a KD-tree over the boundary voxels
------------------------------------------------------
Let A be the affine's linear part with orthogonal columns (any rotation, flip and voxel
sizes s_i = |A e_i|), u = A^-1 (q - t) the continuous voxel coordinate of q, and v an
integer voxel index, so |q - c_v|^2 = sum_i s_i^2 (u_i - v_i)^2 (the axes separate).
Call v's *cell* the box |u_i - v_i| <= 1/2, and a *boundary* obstacle voxel one with a
non-obstacle 6-neighbour or on the grid's edge.

1. q lies in the cell of an obstacle voxel v: then c_v is the nearest voxel centre of all
   (for any integer w and every axis |u_i - w_i| >= |u_i - v_i| because
   |u_i - v_i| <= 1/2), so the exact clearance is |q - c_v|. This case is handled
   explicitly (``rint(u)`` inside the grid and occupied). (With voxels coarser than
   2r/sqrt 3 this literal contract value lets a needle of radius r stand at the corner
   of an obstacle's voxels; the planners' target check refuses a target inside an
   obstacle voxel outright.)
2. Otherwise let c_v be the nearest obstacle centre. q is not in v's cell, so some axis
   has |u_i - v_i| > 1/2; the neighbour w = v + sign(u_i - v_i) e_i has
   |u_i - w_i| = | |u_i - v_i| - 1 | < |u_i - v_i| and the other axes unchanged, so it is
   strictly closer to q. It cannot be an obstacle voxel (v is nearest), hence it is free
   or off the grid: v is a boundary voxel. The nearest boundary centre (the KD-tree's
   answer) is therefore the nearest obstacle centre.

Both cases take the minimum over a subset that contains the true minimiser, so the
result is exact for points anywhere, inside or outside the grid. On the built-in brain
the boundary holds ~56 % of the obstacle voxels. For a *sheared* affine (the readers accept
shear; it does not occur in practice) the axes do not separate and step 2 fails, so the
tree then holds every obstacle voxel centre (still exact, only bigger).

The tree (``scipy.spatial.cKDTree``) is built on first use and cached on the field
(``functools.cached_property`` writes the instance ``__dict__``, which a frozen dataclass
allows); it pickles with the field, so a scene built in the parent process carries it to
its workers.

How far the interpolated field may overestimate: E
--------------------------------------------------
The true clearance is f = min_j f_j with cones f_j(q) = |q - c_j| at the obstacle
centres, and at voxel centres the EDT gives f exactly. The trilinear interpolant at q is
a convex combination sum_k w_k f(x_k) of the 8 corner values of q's cell, so with j* the
cone that is minimal at q::

    Interp(f)(q) = sum_k w_k min_j f_j(x_k) <= sum_k w_k f_j*(x_k) = Interp(f_j*)(q)
    Interp(f)(q) - f(q) <= Interp(f_j*)(q) - f_j*(q) <= E := sup_{a, q} (Interp(cone_a) - cone_a)(q)

over cones with apex a at a grid point and q in a cell. :func:`interpolation_overestimate`
computes E numerically in voxel coordinates with the metric G = A^T A: apexes at every
grid point within world distance D0 of the unit cell (D0 = 2 max(s_i), widened to
sum_i s_i^2 / (8 sup) when the tail term below would exceed the sup found), q on a 9^3 grid in the
cell, the best 8 (apex, q) pairs refined by L-BFGS-B inside the cell. Apexes farther than
D0 are covered by the interpolation error bound for C^2 functions,
sum_i s_i^2 max|d_ii f| / 8 <= sum_i s_i^2 / (8 D0) (the cone's second derivatives are at
most 1/distance); E is the larger of the two, times 1.01, plus 1e-4 mm (the float32 grid).
For 1 mm isotropic voxels the worst case is an apex at a cell corner and q near the cell
centre: at the centre (0 + 3 + 3 sqrt 2 + sqrt 3)/8 - sqrt(3)/2 = 0.2558 mm, the sup
0.2594 mm at q = 0.443 (1, 1, 1) from the apex, so E = 0.2621 mm (1.2 x 1.2 x 1.5 mm:
0.340 mm; 2 mm: 0.524 mm — E scales with the voxel size).
Near the grid's faces the interpolant clamps q to the box of voxel centres (mode
"nearest"): that projection q' is no farther from any obstacle centre, so the bound still
holds there. For a sheared affine the EDT itself is approximate and E is +inf (the
searches then always confirm with the exact test).

The field can also *under*estimate (on concave ridges between obstacles, where the min of
cones bends down between voxel centres), so the interpolated test is no lower bound in
general: a search that trusts it may reject a point the exact test accepts, and must
confirm with the exact test wherever the interpolated surface clearance is below E.

Besides the clearance (0 inside obstacles) the field keeps a *signed* distance: the
clearance outside obstacles and minus the distance to the nearest free voxel centre
inside them (interpolated), so that an optimiser gets a gradient out of a collision.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from scipy import ndimage, optimize
from scipy.spatial import cKDTree

from ..errors import BadInputError
from .volume import Volume

_ORTHOGONAL_TOL = 1e-9  # relative off-diagonal of A^T A below which the affine counts as unsheared


def is_orthogonal(linear: np.ndarray) -> bool:
    """True when the columns of ``linear`` (ndarray(3,3)) are mutually orthogonal (no shear)."""
    gram = linear.T @ linear
    off = gram - np.diag(np.diag(gram))
    return bool(np.max(np.abs(off)) <= _ORTHOGONAL_TOL * np.max(np.diag(gram)))


def _trilinear_weights(f: np.ndarray) -> np.ndarray:
    """ndarray(Q,8): trilinear weights of the unit-cell corners (order of _CORNERS) at ndarray(Q,3)."""
    w = [np.where(_CORNERS[None, :, d] == 1, f[:, None, d], 1.0 - f[:, None, d]) for d in range(3)]
    return w[0] * w[1] * w[2]


_CORNERS = np.array([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)], dtype=float)


def _cone_sup(gram: np.ndarray, sizes: np.ndarray, reach: float) -> tuple[float, tuple]:
    """sup over q in the unit cell of Interp(cone_a) - cone_a, over apexes within ``reach`` mm."""
    n = np.ceil(reach / sizes).astype(int)
    axes = [np.arange(-n[d], n[d] + 2) for d in range(3)]
    apex = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3).astype(float)
    # world distance from each apex to the unit cell [0,1]^3 (box distance, orthogonal axes)
    gap = np.maximum(0.0, np.maximum(-apex, apex - 1.0)) * sizes
    apex = apex[np.linalg.norm(gap, axis=1) < reach]

    def cone(a, x):  # ndarray(..., 3) voxel coordinates -> world distance to apex a
        d = x - a
        return np.sqrt(np.maximum(np.einsum("...i,ij,...j->...", d, gram, d), 0.0))

    corner_values = cone(apex[:, None, :], _CORNERS[None, :, :])  # (A, 8)
    t = np.linspace(0.0, 1.0, 9)
    q = np.stack(np.meshgrid(t, t, t, indexing="ij"), axis=-1).reshape(-1, 3)
    err = corner_values @ _trilinear_weights(q).T - cone(apex[:, None, :], q[None, :, :])  # (A, Q)
    sup, where = float(err.max()), (None, None)
    for flat in np.argsort(err, axis=None)[::-1][:8]:
        ia, iq = np.unravel_index(flat, err.shape)
        a, cv = apex[ia], corner_values[ia]

        def negative(x, a=a, cv=cv):
            return -(float(_trilinear_weights(x[None])[0] @ cv) - float(cone(a, x)))

        res = optimize.minimize(negative, q[iq], method="L-BFGS-B", bounds=[(0.0, 1.0)] * 3)
        if -float(res.fun) >= sup:
            sup, where = -float(res.fun), (tuple(a), tuple(res.x))
    return sup, where


@functools.lru_cache(maxsize=32)
def _overestimate(gram_key: tuple) -> float:
    gram = np.array(gram_key, dtype=float).reshape(3, 3)
    sizes = np.sqrt(np.diag(gram))
    reach = 2.0 * sizes.max()  # D0
    sup, _ = _cone_sup(gram, sizes, reach)
    tail = float(np.sum(sizes**2) / (8.0 * reach))
    if tail > sup:  # widen D0 until the far cones provably do worse than the near ones
        reach = float(np.sum(sizes**2) / (8.0 * sup))
        sup = max(sup, _cone_sup(gram, sizes, reach)[0])
        tail = float(np.sum(sizes**2) / (8.0 * reach))
    return 1.01 * max(sup, tail) + 1e-4


def interpolation_overestimate(linear: np.ndarray) -> float:
    """E (mm): sup over the grid of (trilinear clearance - exact clearance), for the voxel->world
    linear part ``linear`` (ndarray(3,3)); +inf for a sheared affine (see the module docstring)."""
    linear = np.asarray(linear, dtype=float)
    if not is_orthogonal(linear):
        return float("inf")
    gram = np.diag(np.round(np.sum(linear**2, axis=0), 12))  # depends on the voxel sizes only
    return _overestimate(tuple(gram.ravel()))


def distance_transform(mask: np.ndarray, sampling, dtype=np.float64, slab: int = 16) -> np.ndarray:
    """``scipy.ndimage.distance_transform_edt(mask, sampling=sampling)`` cast to ``dtype``, leaner.

    scipy computes the feature transform in C, then the distances in numpy on whole-grid
    temporaries (``np.indices``, a 3 x N float64 array: ~0.4 s and ~300 MB for the
    template's grid). Here the feature transform is scipy's and the distances are made
    per slab of ``slab`` slices along axis 0 with scipy's own float64 operations in its
    order — (ft_d - index_d) as float64, times s_d, squared, summed over d = 0, 1, 2 in
    turn, sqrt — so the values are bit-identical (tests/test_scene_build_speed.py compares
    them, anisotropic sampling included), only the temporaries are slab-sized.
    """
    mask = np.asarray(mask)
    sampling = np.asarray(1.0 if sampling is None else sampling, dtype=np.float64).reshape(-1)
    if sampling.size == 1:
        sampling = np.repeat(sampling, mask.ndim)
    if mask.ndim != 3 or mask.size == 0:
        return ndimage.distance_transform_edt(mask, sampling=sampling).astype(dtype)
    ft = ndimage.distance_transform_edt(mask, sampling=sampling, return_distances=False, return_indices=True)
    out = np.empty(mask.shape, dtype=dtype)
    n0, n1, n2 = mask.shape
    idx1 = np.arange(n1, dtype=np.int32)[None, :, None]
    idx2 = np.arange(n2, dtype=np.int32)[None, None, :]
    for i0 in range(0, n0, slab):
        i1 = min(i0 + slab, n0)
        idx0 = np.arange(i0, i1, dtype=np.int32)[:, None, None]
        total = None
        for d, idx in enumerate((idx0, idx1, idx2)):
            part = (ft[d, i0:i1] - idx).astype(np.float64)
            part *= sampling[d]
            np.multiply(part, part, part)
            total = part if total is None else np.add(total, part, out=total)
        out[i0:i1] = np.sqrt(total, out=total)
    return out


def _inside_box(occupied: np.ndarray) -> tuple[slice, ...]:
    """Slices of the bounding box of the (non-empty) ``occupied`` widened by one voxel, clipped."""
    out = []
    for d in range(occupied.ndim):
        hit = np.flatnonzero(occupied.any(axis=tuple(a for a in range(occupied.ndim) if a != d)))
        out.append(slice(max(int(hit[0]) - 1, 0), min(int(hit[-1]) + 2, occupied.shape[d])))
    return tuple(out)


def _inside_distance(occupied: np.ndarray, box: tuple[slice, ...], sampling) -> np.ndarray:
    """float32 distance from each obstacle voxel of the box :func:`_inside_box` to the nearest
    free voxel centre (0 on free voxels), i.e. ``distance_transform_edt(occupied)`` cropped.

    Computing it on that box instead of the whole grid (the obstacles of a brain fill a
    fraction of it) gives the same values: the box holds every obstacle voxel, and the
    nearest free voxel of an obstacle voxel lies in it too — clamp any nearer-looking free
    voxel outside onto the box: it stays free (the box's outer layer is free where the grid
    does not clip it) and comes no farther. Outside the box the distance is 0 anyway. With
    1 mm voxels the squared distances are exact integers, so the values are bit-identical.
    """
    return distance_transform(occupied[box], sampling, np.float32)


@dataclass(frozen=True, eq=False)
class ClearanceField:
    """Clearance and signed distance on the grid of ``volume`` (float32, mm)."""

    volume: Volume  # the grid; its data is the clearance at voxel centres
    signed: np.ndarray  # ndarray(I,J,K) float32, signed distance at voxel centres

    @classmethod
    def from_obstacles(cls, obstacles: Volume) -> "ClearanceField":
        """Build from a volume whose non-zero voxels are obstacles."""
        occupied = np.asarray(obstacles.data) != 0
        if not occupied.any():
            raise BadInputError("the obstacle set is empty: no voxel has a non-zero label")
        sampling = obstacles.voxel_sizes
        outside = distance_transform(~occupied, sampling, np.float32)
        box = _inside_box(occupied)
        signed = outside.copy()
        signed[box] -= _inside_distance(occupied, box, sampling)
        return cls(volume=obstacles.with_data(outside), signed=signed)

    @property
    def clearance_grid(self) -> np.ndarray:
        """ndarray(I,J,K) float32: clearance at voxel centres."""
        return self.volume.data

    @functools.cached_property
    def occupied(self) -> np.ndarray:
        """bool ndarray(I,J,K), read-only: the obstacle voxels (clearance 0 at their centre; every
        free centre is at least the smallest voxel size from an obstacle centre)."""
        occ = np.ascontiguousarray(np.asarray(self.clearance_grid) == 0)
        occ.setflags(write=False)
        return occ

    @functools.cached_property
    def overestimate_mm(self) -> float:
        """E (mm): the trilinear clearance exceeds the exact one by at most this (module docstring)."""
        return interpolation_overestimate(self.volume.affine[:3, :3])

    @functools.cached_property
    def _tree(self) -> cKDTree:
        """KD-tree over the world centres of the boundary obstacle voxels (all of them if sheared)."""
        occ = self.occupied
        if is_orthogonal(self.volume.affine[:3, :3]):
            # border_value=0: a voxel on the grid's edge has an off-grid neighbour and is boundary
            interior = ndimage.binary_erosion(occ, structure=ndimage.generate_binary_structure(3, 1),
                                              border_value=0)
            keep = occ & ~interior
        else:
            keep = occ
        return cKDTree(self.volume.world_coordinates(keep), balanced_tree=False, compact_nodes=False)

    def _interpolate(self, grid: np.ndarray, points: np.ndarray) -> np.ndarray:
        points = np.asarray(points, dtype=float)
        flat = points.reshape(-1, 3)
        ijk = self.volume.world_to_voxel(flat)
        values = ndimage.map_coordinates(grid, ijk.T, order=1, mode="nearest", prefilter=False)
        return values.reshape(points.shape[:-1])

    def clearance(self, points: np.ndarray) -> np.ndarray:
        """ndarray(...): interpolated clearance in mm at world points ndarray(...,3) (for search)."""
        return self._interpolate(self.clearance_grid, points)

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """ndarray(...): interpolated signed distance in mm (negative inside obstacles)."""
        return self._interpolate(self.signed, points)

    def surface_clearance(self, points: np.ndarray, needle_radius_mm: float) -> np.ndarray:
        """ndarray(...): interpolated clearance minus the needle radius (for search; it may
        overestimate the exact one by up to :attr:`overestimate_mm`)."""
        return self.clearance(points) - needle_radius_mm

    interpolated_surface_clearance = surface_clearance

    def exact_clearance(self, points: np.ndarray) -> np.ndarray:
        """ndarray(...) float64: exact distance in mm from world points ndarray(...,3) to the
        nearest obstacle voxel centre (module docstring: own cell, else the boundary KD-tree)."""
        points = np.asarray(points, dtype=float)
        flat = points.reshape(-1, 3)
        out = np.empty(len(flat))
        ijk = np.rint(self.volume.world_to_voxel(flat)).astype(np.int64)
        shape = np.asarray(self.volume.shape)
        on_grid = np.all((ijk >= 0) & (ijk < shape), axis=1)
        own = np.zeros(len(flat), dtype=bool)
        if is_orthogonal(self.volume.affine[:3, :3]):  # case 1 needs separable axes
            idx = ijk[on_grid]
            own[on_grid] = self.occupied[idx[:, 0], idx[:, 1], idx[:, 2]]
        if own.any():
            out[own] = np.linalg.norm(flat[own] - self.volume.voxel_to_world(ijk[own]), axis=1)
        rest = ~own
        if rest.any():
            out[rest] = self._tree.query(flat[rest])[0]
        return out.reshape(points.shape[:-1])

    def exact_surface_clearance(self, points: np.ndarray, needle_radius_mm: float) -> np.ndarray:
        """ndarray(...): exact clearance minus the needle radius (>= 0 means the needle fits)."""
        return self.exact_clearance(points) - needle_radius_mm
