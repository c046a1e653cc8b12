"""A planning scene: obstacle labels, workspace mask and the clearance field on one grid."""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

from ..errors import BadInputError
from .clearance import ClearanceField
from .entry import BrainSurface
from .volume import Volume


@dataclass(frozen=True, eq=False)
class Scene:
    """Everything the planner needs to know of the anatomy.

    ``obstacles``: integer label map (0 free, anything else an obstacle).
    ``brain``: boolean workspace mask on the same grid, or None for the whole volume.
    ``labels``: label value (as a string) -> structure name.
    ``source``: where it came from ("mni" or a path), for plan.json.
    """

    obstacles: Volume
    clearance: ClearanceField
    brain: Volume | None = None
    labels: dict = field(default_factory=dict)
    source: str = "<memory>"
    brain_source: str | None = None

    @classmethod
    def from_volumes(
        cls,
        obstacles: Volume,
        brain: Volume | None = None,
        labels: dict | None = None,
        source: str = "<memory>",
        brain_source: str | None = None,
    ) -> "Scene":
        """Check the grids agree and compute the clearance field."""
        if brain is not None:
            if brain.shape != obstacles.shape or not np.allclose(brain.affine, obstacles.affine, atol=1e-4):
                raise BadInputError(
                    f"the brain mask grid {brain.shape} does not match the obstacle grid {obstacles.shape} "
                    "(shape and affine must be equal)"
                )
            brain = brain.with_data(np.asarray(brain.data) != 0)
            if not brain.data.any():
                raise BadInputError("the brain mask is empty")
        clearance = ClearanceField.from_obstacles(obstacles)
        return cls(
            obstacles=obstacles,
            clearance=clearance,
            brain=brain,
            labels=dict(labels or {}),
            source=source,
            brain_source=brain_source,
        )

    @property
    def workspace_mask(self) -> np.ndarray:
        """bool ndarray(I,J,K): voxels a path may pass through (brain mask, or everything)."""
        if self.brain is None:
            return np.ones(self.obstacles.shape, dtype=bool)
        return np.asarray(self.brain.data, dtype=bool)

    def inside_workspace(self, points: np.ndarray) -> np.ndarray:
        """bool ndarray(...): inside the grid and, with a mask, in a mask voxel (nearest voxel)."""
        inside = self.obstacles.contains(points)
        if self.brain is not None:
            inside &= self.brain.sample_nearest(points).astype(bool)
        return inside

    def surface_clearance(self, points: np.ndarray, needle_radius_mm: float) -> np.ndarray:
        """ndarray(...): the *exact* surface clearance (CONTRACTS §2) at world points
        ndarray(...,3), mm: distance to the nearest obstacle voxel centre - needle radius
        (:meth:`ClearanceField.exact_surface_clearance`). Verification, metrics, the target
        and entry checks use this."""
        return self.clearance.exact_surface_clearance(points, needle_radius_mm)

    def interpolated_surface_clearance(self, points: np.ndarray, needle_radius_mm: float) -> np.ndarray:
        """ndarray(...): the trilinearly interpolated surface clearance (for search only; it may
        exceed the exact one by up to ``clearance.overestimate_mm`` between voxel centres)."""
        return self.clearance.surface_clearance(points, needle_radius_mm)

    def is_free(self, points: np.ndarray, needle_radius_mm: float, required_mm=0.0) -> np.ndarray:
        """bool ndarray(...): the searches' free test in NumPy (the reference of
        :mod:`needlenav.planning.validity`'s compiled one).

        With s_i the interpolated and s_x the exact surface clearance and E the field's
        overestimate bound, a point is free when

            inside the workspace  and  s_i >= required  and  (s_i >= E  or  s_x >= 0).

        ``required_mm`` (scalar or an array per point: the d_safe margin) is held against the
        interpolated field, as the searches always did. The last term is the exact
        certificate: s_i >= E already proves s_x >= 0 (s_x >= s_i - E), so only points with
        s_i in the band below E need the exact distance. Hence a free point always has exact
        surface clearance >= 0 (the hard constraint of CONTRACTS §2); where the field
        underestimates (between obstacles) the test may reject a point the contract allows.
        """
        points = np.asarray(points, dtype=float)
        flat = points.reshape(-1, 3)
        need = np.broadcast_to(np.asarray(required_mm, dtype=float), points.shape[:-1]).reshape(-1)
        s_i = self.interpolated_surface_clearance(flat, needle_radius_mm)
        free = self.inside_workspace(flat) & (s_i >= need)
        band = free & (s_i < self.clearance.overestimate_mm)
        if band.any():
            free[band] = self.surface_clearance(flat[band], needle_radius_mm) >= 0
        return free.reshape(points.shape[:-1])

    @functools.cached_property
    def workspace_box(self) -> tuple[np.ndarray, np.ndarray]:
        """World-axis bounding box (lo ndarray(3), hi ndarray(3), read-only) of the workspace
        voxel centres; computed on first use."""
        ijk = np.argwhere(self.workspace_mask)
        lo, hi = ijk.min(axis=0), ijk.max(axis=0)
        corners = np.array([[a, b, c] for a in (lo[0], hi[0]) for b in (lo[1], hi[1]) for c in (lo[2], hi[2])],
                           float)
        world = self.obstacles.voxel_to_world(corners)
        box = world.min(axis=0), world.max(axis=0)
        for v in box:
            v.setflags(write=False)
        return box

    @functools.cached_property
    def surface(self):
        """The workspace surface (entry.BrainSurface: points and KD-tree), built on first use."""
        return BrainSurface.from_scene(self)
