"""Entry areas on the brain surface (thesis §3.3.1, CONTRACTS §2).

The surgeon gives an entry point EP0 on the cortex and a radius; the planner gets a pool
of entry points EP_{i,a}, i = 1..N_a:

1. **Surface.** The surface is the set of boundary voxel centres of the workspace mask
   (mask voxels with a 6-neighbour outside the mask or on the grid's edge); without a
   mask, the boundary voxels of the whole volume. Voxel centres rather than a marching
   cubes mesh so that every entry point lies *inside* the workspace (a mesh vertex sits
   exactly on the boundary, half a voxel from the nearest inside voxel centre).
2. **Snap.** EP0 moves to the nearest surface point (a KD-tree); farther than 10 mm is
   bad input, as is an EP0 outside the volume or with a NaN coordinate.
3. **Area.** The surface points within ``radius_mm`` (Euclidean) of the snapped EP0. The
   thesis's area is a patch on the cortex; for a 10 mm radius on a closed brain envelope
   the chord and the geodesic distance differ by < 1 %, so the ball is used.
4. **Free points.** Only points with surface clearance >= 0 (clearance − needle radius,
   CONTRACTS §2) are kept: this drops the sulci (the thesis excludes them "due to the
   presence of blood vessels", De Momi et al. 2014).
5. **Decimation.** At most ``max_entries`` well-spread points by farthest-point sampling
   (the thesis uses a mesh decimation; both give an even spread, FPS gives an exact
   count): the first point is the free point nearest the snapped EP0 (so the surgeon's
   choice is in the pool), each next one the point farthest from those chosen.
   Candidates are shuffled once with ``rng`` before sampling, so equal distances (common
   on a voxel grid) are broken reproducibly for a seed; the same seed gives the same pool.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from ..errors import BadInputError

MAX_SNAP_DISTANCE_MM = 10.0


@dataclass(frozen=True, eq=False)
class BrainSurface:
    """Surface points (ndarray(M,3), world RAS mm) of a scene's workspace and their KD-tree."""

    points: np.ndarray
    tree: cKDTree

    @classmethod
    def from_scene(cls, scene) -> "BrainSurface":
        mask = scene.workspace_mask
        # border_value=0 makes voxels on the grid's faces boundary voxels too
        interior = ndimage.binary_erosion(mask, structure=ndimage.generate_binary_structure(3, 1), border_value=0)
        boundary = mask & ~interior
        points = scene.obstacles.world_coordinates(boundary)
        if len(points) == 0:
            raise BadInputError("the workspace mask has no surface voxel")
        return cls(points=points, tree=cKDTree(points))


def brain_surface_points(scene) -> np.ndarray:
    """ndarray(M,3): world RAS mm of the workspace surface voxel centres (see module doc)."""
    return scene.surface.points


def _as_point(point, what: str) -> np.ndarray:
    try:
        p = np.asarray(point, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise BadInputError(f"{what} must be three numbers X,Y,Z, got {point!r}") from None
    if p.shape != (3,):
        raise BadInputError(f"{what} must be three numbers X,Y,Z, got {p.size} values")
    if not np.all(np.isfinite(p)):
        raise BadInputError(f"{what} has a NaN or infinite coordinate: {p.tolist()}")
    return p


def _fmt(p: np.ndarray) -> str:
    return ",".join(f"{v:g}" for v in np.round(p, 2))


def snap_to_surface(scene, point) -> tuple[np.ndarray, float]:
    """Nearest surface point to ``point`` (world RAS mm) and the distance to it in mm.

    Raises BadInputError for NaN coordinates, a point outside the volume, or a point
    farther than 10 mm from the surface.
    """
    p = _as_point(point, "the entry point")
    if not bool(scene.obstacles.contains(p)):
        raise BadInputError(f"the entry point {_fmt(p)} lies outside the image volume")
    distance, index = scene.surface.tree.query(p)
    if distance > MAX_SNAP_DISTANCE_MM:
        where = "brain mask" if scene.brain is not None else "volume"
        raise BadInputError(
            f"the entry point {_fmt(p)} is {distance:.1f} mm from the {where} surface "
            f"(at most {MAX_SNAP_DISTANCE_MM:g} mm allowed)"
        )
    return scene.surface.points[index].copy(), float(distance)


def farthest_point_sampling(points: np.ndarray, count: int, first: int = 0) -> np.ndarray:
    """Indices of ``count`` points of ndarray(N,3) chosen greedily farthest from the chosen."""
    count = min(int(count), len(points))
    chosen = np.empty(count, dtype=np.int64)
    chosen[0] = first
    nearest = np.linalg.norm(points - points[first], axis=1)
    for n in range(1, count):
        chosen[n] = int(np.argmax(nearest))
        nearest = np.minimum(nearest, np.linalg.norm(points - points[chosen[n]], axis=1))
    return chosen


def entry_points(scene, ep0, radius_mm: float, max_entries: int, needle_radius_mm: float, rng=0) -> np.ndarray:
    """The pool of entry points of an entry area: ndarray(N,3) world RAS mm, N <= max_entries.

    ``ep0`` (3,) is snapped to the surface; ``radius_mm`` >= 0 (0 gives the snapped point
    alone); ``needle_radius_mm`` >= 0 decides which points are free (surface clearance
    >= 0). The first row is the free point nearest the snapped EP0. Raises BadInputError
    for a bad EP0 (NaN, outside the volume, > 10 mm from the surface), a bad radius or
    count, and an area without a single free point.
    """
    radius = float(radius_mm)
    if not np.isfinite(radius) or radius < 0:
        raise BadInputError(f"the entry radius must be a finite number >= 0 mm, got {radius_mm!r}")
    if isinstance(max_entries, bool) or int(max_entries) != max_entries or int(max_entries) < 1:
        raise BadInputError(f"the maximum number of entry points must be an integer >= 1, got {max_entries!r}")
    needle_radius = float(needle_radius_mm)
    if not np.isfinite(needle_radius) or needle_radius < 0:
        raise BadInputError(f"the needle radius must be a finite number >= 0 mm, got {needle_radius_mm!r}")
    generator = np.random.default_rng(rng)
    snapped, _ = snap_to_surface(scene, ep0)
    surface = scene.surface
    if radius == 0:
        candidates = snapped[None, :]
    else:
        candidates = surface.points[surface.tree.query_ball_point(snapped, radius)]
    free = candidates[scene.surface_clearance(candidates, needle_radius) >= 0]  # exact (CONTRACTS §2)
    if len(free) == 0:
        raise BadInputError(
            f"the entry area around {_fmt(snapped)} (radius {radius:g} mm) has no free surface point: "
            f"every point is within {needle_radius:g} mm (the needle radius) of an obstacle"
        )
    free = free[generator.permutation(len(free))]
    first = int(np.argmin(np.linalg.norm(free - snapped, axis=1)))
    return free[farthest_point_sampling(free, int(max_entries), first)]
