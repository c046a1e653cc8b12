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
        """Clearance minus needle radius at world points (mm)."""
        return self.clearance.surface_clearance(points, needle_radius_mm)

    def is_free(self, points: np.ndarray, needle_radius_mm: float, required_mm=0.0) -> np.ndarray:
        """bool ndarray(...): inside the workspace with surface clearance >= ``required_mm``.

        With ``required_mm`` = 0 this is the hard constraint of CONTRACTS §2 at each point;
        ``required_mm`` may be an array (a safety margin per point, planning.validity).
        """
        return self.inside_workspace(points) & (self.surface_clearance(points, needle_radius_mm) >= required_mm)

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
