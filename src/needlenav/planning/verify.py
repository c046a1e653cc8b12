"""The hard constraints, checked on every path before it is output (CONTRACTS §2).

A path passes when
- its ``points`` are finite, ndarray(N,3) with N >= 2, entry first and target last
  (within 1e-6 mm) and no two consecutive points more than 0.5 mm apart (plan.json);
- the polyline through its points, sampled every 0.1 mm (:func:`~needlenav.geometry.polyline.densify`),
  has *exact* surface clearance >= 0 — the distance to the nearest obstacle voxel centre
  minus the needle radius (``Scene.surface_clearance``, a KD-tree over the boundary
  obstacle voxels, :mod:`needlenav.scene.clearance`), not the interpolated field of the
  searches, which may overestimate it by up to ~0.26 mm between voxel centres — and lies
  inside the workspace (brain mask, or the volume) everywhere;
- its curvature never exceeds k_max: for a curve (NURBS) the true curvature at parameters
  0.1 mm apart along it; for bare points the discrete (Menger) curvature of every three
  consecutive points, 4 area / (product of the sides), which is exact on circular arcs
  (:mod:`needlenav.geometry.polyline`).
  Planners that are not curvature-bounded (A*) are checked without it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.polyline import densify, menger_curvature, segment_lengths
from .problem import PlanningProblem

VERIFY_STEP_MM = 0.1
MAX_POINT_SPACING_MM = 0.5
END_TOLERANCE_MM = 1e-6
CURVATURE_TOLERANCE = 1e-9  # relative, for rounding only


@dataclass(frozen=True)
class Verification:
    ok: bool
    reason: str = ""

    def __iter__(self):  # ok, reason = verify_path(...)
        return iter((self.ok, self.reason))


def path_curvature(points: np.ndarray, curve=None, step_mm: float = VERIFY_STEP_MM) -> np.ndarray:
    """Curvature along a path: the curve's true curvature every ``step_mm``, else Menger on the points."""
    if curve is not None:
        if hasattr(curve, "curvature_along"):
            return curve.curvature_along(step_mm)
        return curve.curvature(curve.arc_length_parameters(step_mm))
    points = np.asarray(points, dtype=float)
    if len(points) < 3:
        return np.zeros(1)
    return menger_curvature(points)


def _fmt(p) -> str:
    return "(" + ", ".join(f"{v:.2f}" for v in p) + ")"


def verify_path(problem: PlanningProblem, points: np.ndarray, curve=None, check_curvature: bool = True) -> Verification:
    """Check one path against CONTRACTS §2; ``Verification(ok, reason)`` (unpacks as a pair)."""
    pts = np.asarray(points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 2:
        return Verification(False, f"path points must be an (N,3) array with N >= 2, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        return Verification(False, "path has non-finite points")
    if np.linalg.norm(pts[0] - problem.entry) > END_TOLERANCE_MM:
        return Verification(False, f"path does not start at the entry point {_fmt(problem.entry)}")
    if np.linalg.norm(pts[-1] - problem.target) > END_TOLERANCE_MM:
        return Verification(False, f"path does not end at the target {_fmt(problem.target)}")
    spacing = segment_lengths(pts)
    if spacing.max() > MAX_POINT_SPACING_MM + 1e-9:
        return Verification(False, f"points are {spacing.max():.3f} mm apart (more than {MAX_POINT_SPACING_MM} mm)")
    dense = densify(pts, VERIFY_STEP_MM)
    inside = problem.scene.inside_workspace(dense)
    if not inside.all():
        return Verification(False, f"path leaves the workspace at {_fmt(dense[np.argmin(inside)])}")
    sc = problem.scene.surface_clearance(dense, problem.needle.radius_mm)  # exact (CONTRACTS §2)
    worst = int(np.argmin(sc))
    if sc[worst] < 0:
        return Verification(False, f"surface clearance {sc[worst]:.3f} mm < 0 at {_fmt(dense[worst])}")
    if check_curvature:
        kappa = path_curvature(pts, curve)
        kmax = problem.needle.kmax_per_mm
        if not np.all(np.isfinite(kappa)) or kappa.max() > kmax * (1.0 + CURVATURE_TOLERANCE):
            return Verification(False, f"curvature {np.nanmax(kappa):.5f} mm^-1 exceeds k_max {kmax:g} mm^-1")
    return Verification(True, "")
