"""Search regions for the raw-path search: the kinematic search volume (KSV) and an ellipsoid.

Kinematic search volume (thesis §3.3.2, Fig. 3.2). Work in the half-plane of the
entry->target axis: x is the axial coordinate (EP at x = 0, TP at x = D = |TP - EP|),
y >= 0 the radial distance from the axis. r = 1/k_max is the minimum bending radius.

Our reading of Fig. 3.2 (the figure is terse; these choices are pinned by tests):

- Circle A, centre (0, r), radius r, is the tightest turn of a needle that leaves EP
  *heading along the EP->TP axis* and bends away from it. Its interior, the disc C, is
  unreachable (it needs curvature > k_max) and lies outside the KSV.
- B is the intersection of the r-circle about TP with the 2r-circle about A; the r-circle
  about B is therefore tangent to circle A (externally) and passes through TP. Of the two
  intersections we take the one with the lower y (the thesis: "B ... in the negative
  half-plane"; beyond D = 2r both have y > 0 and the lower one is the shorter S-turn).
  P = (A + B)/2 is where the two circles touch.
- The boundary EP -> P along circle A, then P -> TP along circle B, is the extreme
  S-shaped path of curvature k_max that bulges farthest from the axis and still reaches
  TP: everything between it and the axis is the feasible space.
- A = {outside circle A, outside circle B, 0 <= y <= y_P, 0 <= x <= x_B}. The thesis
  writes no x bounds, which would make A unbounded (behind EP and beyond TP); we bound it
  by EP (the needle does not go backwards: heading in [-pi/2, pi/2]) and by B's centre
  (beyond it, "outside circle B" would again extend past TP).
  B = {inside circle B, y >= 0, x >= 0}.
- The 3D KSV is A u B revolved about the EP-TP axis (the inferior half-plane is the
  mirror image, so the volume is symmetric about the axis).

The construction needs |A - TP| < 3r, i.e. D < sqrt(8) r (202 mm for k_max = 0.014).
Beyond that a straight path is still feasible (curvature 0), so the planner falls back
to an :class:`EllipsoidRegion` and reports it (``KinematicSearchVolume.build`` returns
``None`` and the planner records the fallback).

The KSV only narrows the search; correctness (clearance, curvature) comes from the
verification of every returned path.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from ..geometry.frames import chord_axis

SQRT8 = math.sqrt(8.0)


def _axial_radial(points: np.ndarray, entry: np.ndarray, axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rel = np.asarray(points, dtype=float) - entry
    x = rel @ axis
    rho = np.linalg.norm(rel - x[..., None] * axis, axis=-1)
    return x, rho


def _segment_box(entry, target, axis, radius) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned box of a cylinder of ``radius`` about the segment entry-target."""
    spread = radius * np.sqrt(np.clip(1.0 - axis**2, 0.0, 1.0))
    lo = np.minimum(entry, target) - spread
    hi = np.maximum(entry, target) + spread
    return lo, hi


@dataclass(frozen=True, eq=False)
class KinematicSearchVolume:
    """The KSV of one entry point (Fig. 3.2); 2D quantities in the (axial, radial) half-plane."""

    entry: np.ndarray  # ndarray(3), world mm
    target: np.ndarray  # ndarray(3)
    radius_mm: float  # r = 1/k_max
    axis: np.ndarray  # unit vector EP -> TP
    distance_mm: float  # D
    centre_b: tuple[float, float]  # (x_B, y_B)
    point_p: tuple[float, float]  # (x_P, y_P)
    name: str = "ksv"

    @classmethod
    def build(cls, entry, target, kmax_per_mm: float) -> "KinematicSearchVolume | None":
        """The KSV, or None when D >= sqrt(8) r and B does not exist (use a fallback region)."""
        entry = np.asarray(entry, dtype=float)
        target = np.asarray(target, dtype=float)
        axis, D = chord_axis(entry, target)
        r = 1.0 / float(kmax_per_mm)
        b = b_centre(D, r)
        if b is None:
            return None
        xb, yb = b
        return cls(entry=entry, target=target, radius_mm=r, axis=axis, distance_mm=D,
                   centre_b=(xb, yb), point_p=(xb / 2.0, (r + yb) / 2.0))

    def contains_2d(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """bool: (x, y) in A u B (y is the radial distance, so y >= 0)."""
        r = self.radius_mm
        xb, yb = self.centre_b
        yp = self.point_p[1]
        eps = 1e-9 * max(r, 1.0)
        out_a = x**2 + (y - r) ** 2 >= r**2 - eps
        d_b = (x - xb) ** 2 + (y - yb) ** 2
        in_b = d_b <= r**2 + eps
        region_a = out_a & ~in_b & (y >= -eps) & (y <= yp + eps) & (x >= -eps) & (x <= xb + eps)
        region_b = in_b & (y >= -eps) & (x >= -eps)
        return region_a | region_b

    def contains(self, points: np.ndarray) -> np.ndarray:
        """bool ndarray(...): world points ndarray(...,3) inside the 3D KSV."""
        x, rho = _axial_radial(points, self.entry, self.axis)
        return self.contains_2d(x, rho)

    @property
    def max_radial_mm(self) -> float:
        """The largest radial extent of the volume (the top of circle B, or y_P)."""
        xb, yb = self.centre_b
        return max(yb + self.radius_mm, self.point_p[1])

    @property
    def axial_range_mm(self) -> tuple[float, float]:
        """(0, the largest x of A u B): A ends at x_B; B (inside circle B, y >= 0) reaches
        x_B + r when its centre is at y_B >= 0, else only x_B + sqrt(r^2 - y_B^2) — the cap
        above the axis, which ends at TP (circle B passes through it). A tight box keeps
        the grid the sampler scans small (for D = 60 mm: 60 mm long, not 107)."""
        xb, yb = self.centre_b
        r = self.radius_mm
        cap = xb + r if yb >= 0 else xb + math.sqrt(max(r * r - yb * yb, 0.0))
        return 0.0, max(self.distance_mm, xb, cap) + 1e-9 * max(r, 1.0)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """World axis-aligned box (lo, hi) that holds the volume."""
        lo_x, hi_x = self.axial_range_mm
        a = self.entry + lo_x * self.axis
        b = self.entry + hi_x * self.axis
        return _segment_box(a, b, self.axis, self.max_radial_mm)

    def describe(self) -> str:
        return f"kinematic search volume (r = {self.radius_mm:.1f} mm, D = {self.distance_mm:.1f} mm)"


def b_centre(D: float, r: float) -> tuple[float, float] | None:
    """B = lower intersection of circle(TP=(D,0), r) and circle(A=(0,r), 2r), or None if D >= sqrt(8) r."""
    ax, ay = 0.0, r
    dx, dy = D - ax, 0.0 - ay
    d = math.hypot(dx, dy)
    if d >= 3.0 * r or D >= SQRT8 * r:
        return None
    # two-circle intersection: R1 = 2r about A, R2 = r about TP
    a = (4.0 * r * r - r * r + d * d) / (2.0 * d)
    h = math.sqrt(max(4.0 * r * r - a * a, 0.0))
    bx, by = ax + a * dx / d, ay + a * dy / d
    # perpendicular to A->TP
    px, py = -dy / d, dx / d
    cands = [(bx + h * px, by + h * py), (bx - h * px, by - h * py)]
    return min(cands, key=lambda c: c[1])


@numba.njit(cache=True)
def _focal_sum_within(points, e, t, limit, out):
    """out[i] = |p_i - e| + |p_i - t| <= limit (the grid scan of a large ellipsoid, compiled)."""
    for i in range(points.shape[0]):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        de = np.sqrt((x - e[0]) ** 2 + (y - e[1]) ** 2 + (z - e[2]) ** 2)
        dt = np.sqrt((x - t[0]) ** 2 + (y - t[1]) ** 2 + (z - t[2]) ** 2)
        out[i] = de + dt <= limit


@dataclass(frozen=True, eq=False)
class EllipsoidRegion:
    """Prolate spheroid with foci ``entry`` and ``target`` and minor semi-axis ``semi_minor_mm``.

    Membership: |q - EP| + |q - TP| <= 2a with a = sqrt(b^2 + (D/2)^2) (the ellipsoid of
    Favaro 2018b; also the KSV planner's fallback beyond sqrt(8) r and after a KSV
    failure).
    """

    entry: np.ndarray
    target: np.ndarray
    semi_minor_mm: float
    name: str = "ellipsoid"

    @property
    def semi_major_mm(self) -> float:
        D = float(np.linalg.norm(np.asarray(self.target) - np.asarray(self.entry)))
        return math.hypot(self.semi_minor_mm, D / 2.0)

    def contains(self, points: np.ndarray) -> np.ndarray:
        points = np.asarray(points, dtype=float)
        flat = np.ascontiguousarray(points.reshape(-1, 3))
        out = np.empty(len(flat), dtype=np.bool_)
        _focal_sum_within(flat, np.asarray(self.entry, dtype=float), np.asarray(self.target, dtype=float),
                          2.0 * self.semi_major_mm + 1e-9, out)
        return out.reshape(points.shape[:-1])

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        axis, D = chord_axis(self.entry, self.target)
        a = self.semi_major_mm
        centre = (np.asarray(self.entry) + np.asarray(self.target)) / 2.0
        ends_a = centre - a * axis
        ends_b = centre + a * axis
        return _segment_box(ends_a, ends_b, axis, self.semi_minor_mm)

    def grown(self, factor: float) -> "EllipsoidRegion":
        """The same ellipsoid with the minor semi-axis multiplied by ``factor``."""
        return EllipsoidRegion(self.entry, self.target, self.semi_minor_mm * factor, self.name)

    def describe(self) -> str:
        return f"ellipsoid (foci entry and target, minor semi-axis {self.semi_minor_mm:.1f} mm)"


@dataclass(frozen=True, eq=False)
class ArcLensRegion:
    """The points of every circular arc of radius >= r from EP to TP (any insertion heading).

    In the (axial, radial) half-plane: 0 <= x <= D and y <= sqrt(r^2 - (x - D/2)^2) -
    sqrt(r^2 - (D/2)^2), the arc of radius r through EP and TP, revolved about the axis
    (for D >= 2r, the half-disc of diameter D). The thesis's KSV assumes the needle
    leaves EP along the EP->TP axis; a single arc of curvature k_max, which leaves at an
    angle, bulges farther (11.5 mm against the KSV's 7.6 mm at D = 78 mm, k = 0.014).
    No planner samples this region: it measures what the KSV leaves out (docs/planning.md);
    after a KSV failure the KSV planner tries those arcs themselves (``ksv.py``).
    """

    entry: np.ndarray
    target: np.ndarray
    radius_mm: float
    name: str = "arc lens"

    def _geometry(self):
        axis, D = chord_axis(self.entry, self.target)
        r = max(self.radius_mm, D / 2.0)
        return axis, D, r

    def contains(self, points: np.ndarray) -> np.ndarray:
        axis, D, r = self._geometry()
        x, rho = _axial_radial(points, np.asarray(self.entry, float), axis)
        h = np.sqrt(np.maximum(r * r - (x - D / 2.0) ** 2, 0.0)) - math.sqrt(max(r * r - D * D / 4.0, 0.0))
        return (x >= -1e-9) & (x <= D + 1e-9) & (rho <= h + 1e-9)

    @property
    def max_radial_mm(self) -> float:
        _, D, r = self._geometry()
        return r - math.sqrt(max(r * r - D * D / 4.0, 0.0))

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        axis, _, _ = self._geometry()
        return _segment_box(np.asarray(self.entry, float), np.asarray(self.target, float), axis, self.max_radial_mm)

    def describe(self) -> str:
        return f"arc lens (radius {self.radius_mm:.1f} mm arcs through entry and target)"
