"""The hard constraints, checked on every path before it is output (CONTRACTS §2).

A path passes when
- its ``points`` are finite, ndarray(N,3) with N >= 2, entry first and target last
  (within 1e-6 mm) and no two consecutive points more than 0.5 mm apart (plan.json);
- the polyline through its points, sampled every 0.1 mm, has surface clearance >= 0 and
  lies inside the workspace (brain mask, or the volume) everywhere;
- its curvature never exceeds k_max: for a curve (NURBS) the true curvature at parameters
  0.1 mm apart along it; for bare points the discrete (Menger) curvature of every three
  consecutive points, 4 area / (product of the sides), which is exact on circular arcs.
  Planners that are not curvature-bounded (A*) are checked without it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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


def densify(points: np.ndarray, step_mm: float = VERIFY_STEP_MM) -> np.ndarray:
    """ndarray(M,3): the polyline through ``points`` with samples at most ``step_mm`` apart."""
    points = np.asarray(points, dtype=float)
    seg = np.diff(points, axis=0)
    lengths = np.linalg.norm(seg, axis=1)
    counts = np.maximum(1, np.ceil(lengths / step_mm).astype(int))
    starts = np.repeat(points[:-1], counts, axis=0)
    dirs = np.repeat(seg, counts, axis=0)
    t = np.concatenate([np.arange(c) / c for c in counts])
    return np.concatenate([starts + t[:, None] * dirs, points[-1:]])


def menger_curvature(points: np.ndarray) -> np.ndarray:
    """ndarray(N-2): curvature of the circle through each three consecutive points (mm^-1)."""
    a = points[1:-1] - points[:-2]
    b = points[2:] - points[1:-1]
    c = points[2:] - points[:-2]
    area2 = np.linalg.norm(np.cross(a, b), axis=1)  # twice the triangle area
    denom = np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1) * np.linalg.norm(c, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        k = 2.0 * area2 / denom
    return np.where(denom > 0, k, 0.0)


def path_curvature(points: np.ndarray, curve=None, step_mm: float = VERIFY_STEP_MM) -> np.ndarray:
    """Curvature along a path: the curve's true curvature every ``step_mm``, else Menger on the points."""
    if curve is not None:
        u = curve.arc_length_parameters(step_mm)
        return curve.curvature(u)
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
    spacing = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    if spacing.max() > MAX_POINT_SPACING_MM + 1e-9:
        return Verification(False, f"points are {spacing.max():.3f} mm apart (more than {MAX_POINT_SPACING_MM} mm)")
    dense = densify(pts)
    inside = problem.scene.inside_workspace(dense)
    if not inside.all():
        return Verification(False, f"path leaves the workspace at {_fmt(dense[np.argmin(inside)])}")
    sc = problem.scene.surface_clearance(dense, problem.needle.radius_mm)
    worst = int(np.argmin(sc))
    if sc[worst] < 0:
        return Verification(False, f"surface clearance {sc[worst]:.3f} mm < 0 at {_fmt(dense[worst])}")
    if check_curvature:
        kappa = path_curvature(pts, curve)
        kmax = problem.needle.kmax_per_mm
        if not np.all(np.isfinite(kappa)) or kappa.max() > kmax * (1.0 + CURVATURE_TOLERANCE):
            return Verification(False, f"curvature {np.nanmax(kappa):.5f} mm^-1 exceeds k_max {kmax:g} mm^-1")
    return Verification(True, "")
