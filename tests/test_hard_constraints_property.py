"""Property: every path a planner returns keeps the hard constraints (CONTRACTS §2).

Random small synthetic scenes (``numpy.random.default_rng([SEED, index])``: scene ``index``
is reproducible on its own, whatever else changes in this file) — a grid
of 18-26 voxels a side with anisotropic voxels of 1.6-2.4 mm, axes flipped at random
(so the affine is not the identity), an ellipsoidal brain mask and one to four
spherical or box obstacles — and a random query in each: a target with clearance
inside the mask, an entry point on the mask's surface. Each planner's own output
(``planner.plan``, before the pipeline's verification could filter anything) is checked
by a verifier written here, independent of ``needlenav.planning.verify``:

- the polyline through ``points``, sampled every 0.1 mm, has *exact* surface clearance >= 0 —
  the distance to the nearest obstacle voxel centre recomputed from the label map by a
  ``scipy.spatial.cKDTree`` over the world centres of *every* obstacle voxel (not the
  package's boundary-voxel tree, and not the trilinear field, which overestimates between
  centres);
- every sample lies inside the grid and its nearest voxel is in the brain mask;
- the path starts at the entry point and ends at the target;
- curvature-bounded planners (ksv, ellipsoidal, rg-rrt): curvature <= k_max — along the
  NURBS where the planner returns one (its true curvature |C' x C''| / |C'|^3 from a
  central finite difference of C(u) at parameters 0.1 mm apart, not the curve's own
  derivative code), and the discrete (circumscribed-circle) curvature of the points
  where it returns none. A* is held to clearance and mask only.

A planner may fail (NoFeasiblePathError); it may not return a path that breaks a rule.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial import cKDTree

from needlenav.errors import NoFeasiblePathError
from needlenav.planning.problem import NeedleSpec, PlanningProblem
from needlenav.planning.registry import get_planner
from needlenav.scene import Scene, Volume

N_SCENES = 40
SEED = 20261214
CLEARANCE_TOL_MM = 1e-6
CURVATURE_TOL = 1e-3  # relative: finite differences and the curve's parametrisation

PLANNERS = {
    "ksv": {},
    "ellipsoidal": {"max_samples": 500, "max_solutions": 8},
    "rg-rrt": {"max_samples": 600},
    "astar": {},
}


# ---------------------------------------------------------------- random scenes


def random_case(index: int):
    """Scene and query number ``index`` (``None`` when the draw is not a query): seeded, reproducible."""
    rng = np.random.default_rng([SEED, index])
    shape = tuple(int(rng.integers(18, 27)) for _ in range(3))
    sizes = np.array([float(rng.uniform(1.6, 2.4)) for _ in range(3)])
    flips = np.array([float(rng.choice([-1.0, 1.0])) for _ in range(3)])
    affine = np.eye(4)
    affine[:3, :3] = np.diag(sizes * flips)
    affine[:3, 3] = -affine[:3, :3] @ ((np.array(shape) - 1) / 2.0)  # grid centred on the origin
    ijk = np.indices(shape).reshape(3, -1).T
    world = (ijk @ affine[:3, :3].T + affine[:3, 3]).reshape(*shape, 3)
    half = (np.array(shape) - 1) / 2.0 * sizes
    radii = half * np.array([float(rng.uniform(0.75, 0.95)) for _ in range(3)])
    inner = np.sum((world / radii) ** 2, axis=-1)
    brain = inner <= 1.0
    interior = ndimage.binary_erosion(brain, border_value=0)
    surface = world[brain & ~interior]
    deep = world[inner <= 0.3]
    target = deep[rng.integers(len(deep))]
    entry = surface[rng.integers(len(surface))]
    if np.linalg.norm(entry - target) < 8.0:
        return None
    labels = np.zeros(shape, np.int16)
    # obstacles in the way (near the segment entry-target, offset sideways) and anywhere
    n_way, n_any = int(rng.integers(0, 3)), int(rng.integers(0, 3))
    for k in range(n_way + n_any):
        if k < n_way:
            centre = entry + float(rng.uniform(0.3, 0.7)) * (target - entry)
            centre = centre + np.array([float(rng.uniform(-5.0, 5.0)) for _ in range(3)])
        else:
            centre = np.array([float(rng.uniform(-0.7, 0.7)) for _ in range(3)]) * radii
        if rng.random() < 0.5:
            r = float(rng.uniform(1.5, 4.5))
            labels[np.linalg.norm(world - centre, axis=-1) <= r] = k + 1
        else:
            ext = np.array([float(rng.uniform(1.0, 4.0)) for _ in range(3)])
            labels[np.all(np.abs(world - centre) <= ext, axis=-1)] = k + 1
    if not labels.any():
        return None
    scene = Scene.from_volumes(Volume(labels, affine), Volume(brain.astype(np.uint8), affine))
    # a small scene: bends of 5-20 mm radius, so that going around an obstacle is possible
    kmax = float(rng.choice([0.05, 0.1, 0.2]))
    needle = NeedleSpec(kmax_per_mm=kmax, diameter_mm=float(rng.choice([1.0, 2.5])))
    ends = scene.surface_clearance(np.array([entry, target]), needle.radius_mm)
    if ends.min() < 0.5:
        return None  # an obstacle covers the entry or the target: not a query
    seed = int(rng.integers(0, 2**31))
    return scene, labels, brain, affine, needle, entry, target, seed


# ---------------------------------------------------------------- the independent verifier


def densify(points: np.ndarray, step: float = 0.1) -> np.ndarray:
    out = [points[:1]]
    for a, b in zip(points[:-1], points[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        out.append(a + (b - a) * (np.arange(1, n + 1) / n)[:, None])
    return np.concatenate(out)


def clearance_at(labels, affine, world_points) -> np.ndarray:
    """Exact distance (mm) from each world point to the nearest obstacle voxel centre."""
    ijk = np.argwhere(labels != 0)
    centres = ijk @ affine[:3, :3].T + affine[:3, 3]
    return cKDTree(centres).query(world_points)[0]


def inside_mask(brain, affine, world_points) -> np.ndarray:
    inv = np.linalg.inv(affine)
    ijk = world_points @ inv[:3, :3].T + inv[:3, 3]
    within = np.all((ijk >= -0.5) & (ijk <= np.array(brain.shape) - 0.5), axis=1)
    idx = np.clip(np.rint(ijk).astype(int), 0, np.array(brain.shape) - 1)
    return within & brain[idx[:, 0], idx[:, 1], idx[:, 2]]


def discrete_curvature(points: np.ndarray) -> np.ndarray:
    a, b, c = points[:-2], points[1:-1], points[2:]
    ab, bc, ac = np.linalg.norm(b - a, axis=1), np.linalg.norm(c - b, axis=1), np.linalg.norm(c - a, axis=1)
    area2 = np.linalg.norm(np.cross(b - a, c - b), axis=1)
    denom = ab * bc * ac
    return np.where(denom > 1e-12, 2.0 * area2 / np.where(denom > 1e-12, denom, 1.0), 0.0)


def curve_curvature(curve, step_mm: float = 0.1) -> np.ndarray:
    """|C' x C''| / |C'|^3 by central differences of C(u), at parameters ~step_mm apart."""
    u_dense = np.linspace(0.0, 1.0, 4001)
    p = curve.evaluate(u_dense)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    u = np.interp(np.arange(0.0, s[-1], step_mm), s, u_dense)
    u = np.clip(u, 2e-4, 1 - 2e-4)
    h = 1e-4
    c0, cp, cm = curve.evaluate(u), curve.evaluate(u + h), curve.evaluate(u - h)
    d1 = (cp - cm) / (2 * h)
    d2 = (cp - 2 * c0 + cm) / h**2
    return np.linalg.norm(np.cross(d1, d2), axis=1) / np.linalg.norm(d1, axis=1) ** 3


def check_path(name, planner, result, labels, brain, affine, needle, entry, target) -> None:
    pts = np.asarray(result.points, float)
    assert pts.ndim == 2 and pts.shape[1] == 3 and len(pts) >= 2 and np.all(np.isfinite(pts)), name
    assert np.linalg.norm(pts[0] - entry) < 1e-6 and np.linalg.norm(pts[-1] - target) < 1e-6, name
    dense = densify(pts)
    inside = inside_mask(brain, affine, dense)
    assert inside.all(), f"{name}: leaves the brain mask at {dense[np.argmin(inside)]}"
    sc = clearance_at(labels, affine, dense) - needle.radius_mm
    assert sc.min() >= -CLEARANCE_TOL_MM, f"{name}: surface clearance {sc.min():.4f} mm at {dense[np.argmin(sc)]}"
    if planner.curvature_bounded:
        curve = result.curve
        kappa = curve_curvature(curve) if curve is not None else discrete_curvature(pts)
        limit = needle.kmax_per_mm * (1 + CURVATURE_TOL)
        assert kappa.max() <= limit, f"{name}: curvature {kappa.max():.5f} > k_max {needle.kmax_per_mm}"


def cases(count: int):
    """The first ``count`` random cases that are queries (index, case)."""
    index = 0
    while count:
        case = random_case(index)
        if case is not None:
            yield index, case
            count -= 1
        index += 1


# the first N_SCENES queries, and scenes that once exposed a bug (kept as regressions):
# 146 — A*'s string-pulled path left the mask between its 0.25 mm checks;
# 1250, 1748, 1814 — RG-RRT's arcs, checked every 0.25 mm, left the mask / came 0.002 mm too close
# along the 0.5 mm chords it returns (found by a longer run of this generator: indices < 3000)
REGRESSIONS = [146, 1250, 1748, 1814]
INDICES = [index for index, _ in cases(N_SCENES)] + REGRESSIONS


@functools.lru_cache(maxsize=None)
def planned(index: int) -> dict:
    """Each planner's result on random scene ``index`` (None: no path, which is allowed).
    Cached, so the per-scene test and the tally below plan each scene once, in any order."""
    scene, labels, brain, affine, needle, entry, target, seed = random_case(index)
    problem = PlanningProblem(scene, entry, target, needle)
    results = {}
    for name, options in PLANNERS.items():
        planner = get_planner(name, **options)
        try:
            results[name] = planner.plan(problem, np.random.default_rng(seed))
        except NoFeasiblePathError:
            results[name] = None
    return results


@pytest.mark.parametrize("index", INDICES)
def test_every_returned_path_keeps_clearance_mask_and_curvature(index):
    scene, labels, brain, affine, needle, entry, target, seed = random_case(index)
    for name, result in planned(index).items():
        if result is not None:
            check_path(f"scene {index}: {name}", get_planner(name, **PLANNERS[name]), result, labels, brain,
                       affine, needle, entry, target)


def test_most_random_scenes_have_paths_so_the_property_is_exercised():
    paths = {name: sum(planned(i)[name] is not None for i in INDICES) for name in PLANNERS}
    assert sum(paths.values()) >= len(INDICES), paths
    assert paths["ksv"] >= len(INDICES) // 3, paths


def test_the_verifier_here_catches_what_it_must():
    """The independent checks fail on paths that break each rule (a verifier that cannot fail is no test)."""
    shape = (20, 20, 20)
    affine = np.diag([2.0, -2.0, 2.0, 1.0])
    affine[:3, 3] = [-19.0, 19.0, -19.0]
    labels = np.zeros(shape, np.int16)
    labels[10, 10, 10] = 1  # one obstacle voxel at world (1, -1, 1)
    brain = np.ones(shape, bool)
    brain[:, :, :3] = False
    needle = NeedleSpec(kmax_per_mm=0.05, diameter_mm=2.0)

    class Result:
        def __init__(self, points, curve=None):
            self.points, self.curve = points, curve

    class Bounded:
        curvature_bounded = True

    straight = np.linspace([-15.0, -1.0, 1.0], [15.0, -1.0, 1.0], 121)  # through the obstacle
    with pytest.raises(AssertionError, match="surface clearance"):
        check_path("t", Bounded, Result(straight), labels, brain, affine, needle, straight[0], straight[-1])
    low = np.linspace([-15.0, 5.0, -14.0], [15.0, 5.0, -14.0], 121)  # under the mask
    with pytest.raises(AssertionError, match="brain mask"):
        check_path("t", Bounded, Result(low), labels, brain, affine, needle, low[0], low[-1])
    t = np.linspace(0, np.pi / 2, 200)
    arc = np.c_[10 * np.cos(t), 10 * np.sin(t) + 5, np.full_like(t, 10.0)]  # curvature 0.1 > 0.05
    with pytest.raises(AssertionError, match="curvature"):
        check_path("t", Bounded, Result(arc), labels, brain, affine, needle, arc[0], arc[-1])
    # passes 1.25 mm from the obstacle centre (1, -1, 1), inside a 2 mm cell where the trilinear
    # field reads 1.54 mm: with a 1.4 mm needle radius the field says free, the exact distance not
    graze = np.linspace([-15.0, 0.0, 0.0], [15.0, 0.0, 0.0], 121) + [0, -1.0 + 0.885, 1.0 + 0.885]
    thick = NeedleSpec(kmax_per_mm=0.05, diameter_mm=2.8)
    assert (clearance_at(labels, affine, densify(graze)) < thick.radius_mm).any()
    with pytest.raises(AssertionError, match="surface clearance"):
        check_path("t", Bounded, Result(graze), labels, brain, affine, thick, graze[0], graze[-1])
    ok = np.c_[20 * np.cos(t) - 10, 20 * np.sin(t) - 10, np.full_like(t, 10.0)]  # curvature 0.05 = k_max
    check_path("t", Bounded, Result(ok), labels, brain, affine, needle, ok[0], ok[-1])
