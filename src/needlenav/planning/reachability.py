"""What a needle can reach from a pose: the search region of a constrained start (Fig. 3.2 generalised).

Thesis §3.3.2 builds the kinematic search volume for a needle that leaves EP *along the
EP->TP axis* and never turns more than 90 degrees from that heading
(theta in [-pi/2, pi/2]). During an insertion the needle is at a tip p, heading along a
unit vector h that is not the axis to the target. This module is the same construction
about h.

Coordinates. For a point q let d = q - p, x = d.h (axial) and rho = |d - x h| (radial),
r = 1/k_max. In the half-plane (x, rho) the k_max circles tangent to h at p are the
circle of centre (0, r); revolved about h they sweep a *horn torus* (no hole: it touches
itself at p). Its open interior is

    T = {q : rho^2 - 2 r rho + x^2 < 0} = {q : 2 |d_perp| > k_max |d|^2},

which is also the union over unit n perpendicular to h of the open balls B(p + r n, r)
(|d - r n|^2 < r^2 <=> |d|^2 < 2 r d.n, and max_n d.n = rho).

The single arc tangent to h at p through q lies in the plane of h and d and has

    k_arc(q) = 2 |d_perp| / |d|^2,   turning angle 2 psi with psi = angle(h, d),

(the chord d subtends the angle 2 psi at the centre; |d| = 2 R sin psi and
|d_perp| = |d| sin psi). T is exactly the set where this arc is too tight: k_arc > k_max.

Theorem (what the certificate relies on). Let gamma be a C^1 unit-speed curve with
Lipschitz tangent t (curvature |t'| <= k_max almost everywhere), gamma(0) = p, t(0) = h,
and t.h >= 0 everywhere (the thesis's 90-degree assumption). Then every point of gamma
satisfies x >= 0 and lies in

    R = {x >= r}  u  {0 <= x < r,  rho <= r - sqrt(r^2 - x^2)}.

Proof sketch (a Schur-type comparison with the boundary circle). x' = t.h >= 0, so x
never decreases (x >= 0). Write beta(s) for the angle between t(s) and h, in [0, pi/2].
The angle between two unit vectors is 1-Lipschitz in the geodesic distance on the sphere,
so |beta'| <= |t'| <= 1/r. While x < r: if beta reached pi/2 at some s, then, since
d(sin beta)/dx = beta'(s) cos beta / (dx/ds) = beta' <= 1/r wherever cos beta > 0,
sin beta <= x/r < 1 there — a contradiction by continuity; so cos beta > 0, x is strictly
increasing and can be used as the parameter. From sin beta(x) <= x / r = sin beta_c(x)
(beta_c the tangent angle of the boundary circle at the same x) we get
beta <= beta_c and, since |d rho / ds| <= |t_perp| = sin beta,

    d rho / dx <= tan beta <= tan beta_c = x / sqrt(r^2 - x^2),

so rho(x) <= integral_0^x tan beta_c = r - sqrt(r^2 - x^2): the curve stays on the inner
("trumpet") side of the torus while x < r. QED.

Conversely every point of R is reached by a path that satisfies the assumption: for
0 <= x < r inside the trumpet the single arc tangent to h (k_arc <= k_max, psi <= 45
degrees, so it turns <= 90 degrees); for x >= r an arc of curvature <= k_max in the plane
of h and d followed by a straight segment (the arc turning up to 90 degrees, the line
sweeping x >= r). So, under the assumption, R is exactly the reachable set, and its
complement splits into three *certified* dead zones, which :meth:`PoseReach.classify`
names:

- BEHIND: x < 0 — the target lies more than 90 degrees from the heading;
- TORUS: strictly inside the horn torus — k_arc > k_max: even the tightest single arc is
  too tight. (It is also believed unreachable for any turning < 180 degrees by a Dubins
  comparison with the balls B(p + r n, r); we do not prove that here, and the certificate
  rests only on the theorem above, i.e. on the thesis's 90-degree assumption.)
- BEYOND: 0 <= x < r and rho > r + sqrt(r^2 - x^2) — outside the torus beside the tip:
  a single arc reaches it, but turning more than 90 degrees (psi > 45 degrees).

A target in a dead zone is refused with that reason, a certificate and not a search
that times out. Points on the boundary need curvature exactly k_max; the planners keep a
margin (k <= 0.98 k_max), so near the boundary "not found" is possible without a proof.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..geometry.frames import chord_frame

REACHABLE, BEHIND, TORUS, BEYOND = 0, 1, 2, 3
ZONE_NAMES = {REACHABLE: "reachable", BEHIND: "behind the tip", TORUS: "dead zone (horn torus)",
              BEYOND: "beside the tip beyond the turning circles"}


def unit_heading(heading) -> np.ndarray:
    """ndarray(3): ``heading`` normalised. ValueError for a non-finite, zero or non-3 vector."""
    h = np.asarray(heading, dtype=float)
    if h.shape != (3,) or not np.all(np.isfinite(h)):
        raise ValueError(f"a heading must be three finite numbers, got {heading!r}")
    n = float(np.linalg.norm(h))
    if not n > 1e-12:
        raise ValueError("a heading must be a non-zero vector")
    return h / n


def single_arc_curvature(tip, heading, points) -> np.ndarray:
    """ndarray(...): curvature 2|d_perp|/|d|^2 of the arc tangent to ``heading`` (unit) at
    ``tip`` through each point ndarray(...,3) (0 on the heading ray; inf at the tip)."""
    d = np.asarray(points, dtype=float) - np.asarray(tip, dtype=float)
    x = d @ np.asarray(heading, dtype=float)
    perp = np.linalg.norm(d - x[..., None] * heading, axis=-1)
    dd = np.einsum("...i,...i->...", d, d)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(dd > 0, 2.0 * perp / dd, np.inf)


@dataclass(frozen=True, eq=False)
class PoseReach:
    """The reachable set R from a tip pose (see the module docstring); world mm."""

    tip: np.ndarray  # ndarray(3)
    heading: np.ndarray  # ndarray(3), unit
    kmax_per_mm: float

    @classmethod
    def build(cls, tip, heading, kmax_per_mm: float) -> "PoseReach":
        return cls(np.asarray(tip, dtype=float), unit_heading(heading), float(kmax_per_mm))

    @property
    def radius_mm(self) -> float:
        return 1.0 / self.kmax_per_mm

    def axial_radial(self, points) -> tuple[np.ndarray, np.ndarray]:
        """(x, rho): axial and radial coordinates of world points ndarray(...,3) about the heading."""
        d = np.asarray(points, dtype=float) - self.tip
        x = d @ self.heading
        rho = np.linalg.norm(d - x[..., None] * self.heading, axis=-1)
        return x, rho

    def classify(self, points, tol_mm: float = 1e-9) -> np.ndarray:
        """int ndarray(...): REACHABLE, BEHIND, TORUS or BEYOND per point (boundaries reachable)."""
        x, rho = self.axial_radial(points)
        r = self.radius_mm
        zone = np.full(np.shape(x), REACHABLE, dtype=np.int64)
        zone[x < -tol_mm] = BEHIND
        torus = (x >= -tol_mm) & (rho * rho - 2.0 * r * rho + x * x < -tol_mm * r)
        zone[torus] = TORUS
        root = np.sqrt(np.maximum(r * r - x * x, 0.0))
        beyond = (x >= -tol_mm) & (x < r) & (rho > r + root + tol_mm) & ~torus
        zone[beyond] = BEYOND
        return zone

    def contains(self, points) -> np.ndarray:
        """bool ndarray(...): in R (reachable under curvature <= k_max and t.h >= 0)."""
        return self.classify(points) == REACHABLE

    def certificate(self, target) -> str | None:
        """Why ``target`` cannot be reached from this pose (one sentence), or None when it can."""
        target = np.asarray(target, dtype=float)
        zone = int(self.classify(target[None])[0])
        if zone == REACHABLE:
            return None
        d = target - self.tip
        angle = math.degrees(math.acos(float(np.clip(d @ self.heading / np.linalg.norm(d), -1.0, 1.0))))
        if zone == BEHIND:
            return (f"unreachable from this pose: the target lies {angle:.1f} deg from the heading, behind the "
                    "tip (reaching it needs turning more than 90 deg, the thesis's limit, Fig. 3.2)")
        k = float(single_arc_curvature(self.tip, self.heading, target[None])[0])
        if zone == TORUS:
            return (f"unreachable from this pose: the target lies in the dead zone beside the heading "
                    f"({angle:.1f} deg off it), where any path needs curvature >= {k:.4g} mm^-1 > k_max "
                    f"{self.kmax_per_mm:g} mm^-1")
        return (f"unreachable from this pose: the target lies {angle:.1f} deg off the heading beyond the k_max "
                "turning circles; reaching it needs turning more than 90 deg (the thesis's limit, Fig. 3.2)")

    def dead_zone_surface(self, n_around: int = 48, n_circle: int = 48) -> np.ndarray:
        """ndarray(n_around, n_circle, 3): the horn torus's surface (for display), world mm."""
        r = self.radius_mm
        helper = np.eye(3)[int(np.argmin(np.abs(self.heading)))]
        a = np.cross(self.heading, helper)
        a /= np.linalg.norm(a)
        b = np.cross(self.heading, a)
        phi = np.linspace(0.0, 2 * np.pi, n_around)[:, None]
        th = np.linspace(0.0, 2 * np.pi, n_circle)[None, :]
        n = np.cos(phi)[..., None] * a + np.sin(phi)[..., None] * b  # (n_around, 1, 3)
        x = r * np.sin(th)[..., None] * self.heading
        rho = (r - r * np.cos(th))[..., None]
        return self.tip + x + rho * n


@dataclass(frozen=True, eq=False)
class PoseRegion:
    """R intersected with a prolate spheroid (foci tip and target): the tree's search region.

    ``contains`` and ``bounds`` as the rrt_star GridSampler expects; the spheroid (minor
    semi-axis ``semi_minor_mm``) only bounds R, which is unbounded ahead of the tip.
    """

    reach: PoseReach
    target: np.ndarray
    semi_minor_mm: float = 25.0
    name: str = "pose region"

    def _ellipsoid(self):
        from .search_volume import EllipsoidRegion

        return EllipsoidRegion(self.reach.tip, np.asarray(self.target, float), self.semi_minor_mm)

    def contains(self, points) -> np.ndarray:
        points = np.asarray(points, dtype=float)
        inside = self._ellipsoid().contains(points)  # the cheap test first: R only where it holds
        inside[inside] = self.reach.contains(points[inside])
        return inside

    def bounds(self):
        return self._ellipsoid().bounds()

    def describe(self) -> str:
        return (f"reachable set of the pose (r = {self.reach.radius_mm:.1f} mm) within an ellipsoid "
                f"(minor semi-axis {self.semi_minor_mm:g} mm)")


def reachable_cone_half_angle(entry, target, kmax: float) -> float:
    """alpha (rad): the largest angle between a heading at EP and EP->TP for which TP is not in
    the pose's TORUS dead zone, i.e. the single arc to TP has k_arc = 2 sin(psi) / D <= k_max:
    sin alpha = min(1, k_max |TP - EP| / 2). The cone of tilted insertions (Fig. 3.2's theta)
    worth trying from an entry point."""
    D = float(np.linalg.norm(np.asarray(target, float) - np.asarray(entry, float)))
    return float(np.arcsin(min(1.0, kmax * D / 2.0)))


def sample_cone_heading(entry, target, kmax: float, rng) -> np.ndarray:
    """Unit ndarray(3): a heading uniform by solid angle in the cone of half-angle
    :func:`reachable_cone_half_angle` about EP->TP (cos theta uniform in [cos alpha, 1],
    azimuth uniform); one draw of ``rng``'s random() for each."""
    rng = np.random.default_rng(rng)
    u, a, b, _ = chord_frame(np.asarray(entry, float), np.asarray(target, float), "z")
    alpha = reachable_cone_half_angle(entry, target, kmax)
    cos_t = 1.0 - rng.random() * (1.0 - np.cos(alpha))
    sin_t = np.sqrt(max(0.0, 1.0 - cos_t * cos_t))
    az = 2.0 * np.pi * rng.random()
    h = cos_t * u + sin_t * (np.cos(az) * a + np.sin(az) * b)
    return h / np.linalg.norm(h)
