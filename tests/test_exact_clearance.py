"""Exact surface clearance (CONTRACTS §2): KD-tree against brute force, the interpolated
field's overestimate bound E, the searches' compiled test never accepting what the exact
test rejects, and verification / metrics on the exact measure."""

import pickle

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from needlenav.geometry.polyline import densify
from needlenav.planning.metrics import path_metrics
from needlenav.planning.problem import NeedleSpec, PlanningProblem
from needlenav.planning.validity import FieldLookup, FreeSpace
from needlenav.planning.verify import verify_path
from needlenav.scene import ClearanceField, Scene, Volume
from needlenav.scene.clearance import interpolation_overestimate


def random_volume(rng, shear: bool = False) -> Volume:
    """A small random label map with an oblique, flipped, anisotropic (optionally sheared) affine."""
    shape = tuple(int(n) for n in rng.integers(6, 13, size=3))
    data = (rng.random(shape) < rng.uniform(0.02, 0.25)).astype(np.int16)
    data[tuple(int(rng.integers(n)) for n in shape)] = 3  # never empty
    sizes = rng.uniform(0.6, 2.2, size=3) * rng.choice([-1.0, 1.0], size=3)
    linear = Rotation.random(random_state=rng).as_matrix() @ np.diag(sizes)
    if shear:
        linear = linear @ np.array([[1.0, 0.3, 0.0], [0.0, 1.0, -0.2], [0.0, 0.0, 1.0]])
    affine = np.eye(4)
    affine[:3, :3] = linear
    affine[:3, 3] = rng.uniform(-20, 20, size=3)
    return Volume(data, affine)


def brute_clearance(volume: Volume, points: np.ndarray) -> np.ndarray:
    centres = volume.world_coordinates(np.asarray(volume.data) != 0)
    return np.linalg.norm(points[:, None, :] - centres[None], axis=-1).min(axis=1)


def probe_points(rng, volume: Volume, n: int) -> np.ndarray:
    """Points in voxel coordinates from 2 cells outside the grid to 2 beyond, plus the centres
    of obstacle voxels nudged inside their own cell."""
    shape = np.asarray(volume.shape)
    ijk = rng.uniform(-2.0, shape + 1.0, size=(n, 3))
    occ = np.argwhere(np.asarray(volume.data) != 0)
    own = occ[rng.integers(len(occ), size=n // 4)] + rng.uniform(-0.49, 0.49, size=(n // 4, 3))
    return volume.voxel_to_world(np.vstack([ijk, own]))


@pytest.mark.parametrize("seed", range(12))
def test_exact_clearance_is_the_distance_to_the_nearest_obstacle_centre(seed):
    rng = np.random.default_rng([7, seed])
    volume = random_volume(rng)
    field = ClearanceField.from_obstacles(volume)
    pts = probe_points(rng, volume, 800)
    exact = field.exact_clearance(pts)
    assert np.allclose(exact, brute_clearance(volume, pts), rtol=0, atol=1e-9)
    assert np.allclose(field.exact_surface_clearance(pts, 0.8), exact - 0.8)
    assert field.exact_clearance(pts[:12].reshape(3, 4, 3)).shape == (3, 4)
    assert np.ndim(field.exact_clearance(pts[0])) == 0


@pytest.mark.parametrize("seed", range(4))
def test_exact_clearance_is_exact_for_a_sheared_affine_too(seed):
    rng = np.random.default_rng([8, seed])
    volume = random_volume(rng, shear=True)
    field = ClearanceField.from_obstacles(volume)
    pts = probe_points(rng, volume, 600)
    assert np.allclose(field.exact_clearance(pts), brute_clearance(volume, pts), rtol=0, atol=1e-9)
    assert field.overestimate_mm == np.inf


def test_the_kd_tree_survives_pickling():
    rng = np.random.default_rng(9)
    volume = random_volume(rng)
    field = ClearanceField.from_obstacles(volume)
    pts = probe_points(rng, volume, 200)
    before = field.exact_clearance(pts)  # builds the tree
    again = pickle.loads(pickle.dumps(field))
    assert np.array_equal(again.exact_clearance(pts), before)


def test_overestimate_bound_for_1mm_voxels_is_the_corner_cone_at_the_cell_centre_or_a_little_more():
    centre_case = (0 + 3 + 3 * np.sqrt(2) + np.sqrt(3)) / 8 - np.sqrt(3) / 2  # 0.2558 mm
    e = interpolation_overestimate(np.eye(3))
    assert centre_case < e < 0.27
    # flips and rotations do not change it; voxel size scales it
    assert interpolation_overestimate(Rotation.from_euler("xyz", [20, -40, 75], degrees=True).as_matrix()
                                      @ np.diag([-1.0, 1.0, -1.0])) == pytest.approx(e, abs=1e-9)
    assert interpolation_overestimate(2.0 * np.eye(3)) == pytest.approx(2 * e, abs=2e-3)


@pytest.mark.parametrize("seed", range(10))
def test_interpolated_clearance_exceeds_the_exact_one_by_at_most_the_bound(seed):
    rng = np.random.default_rng([10, seed])
    volume = random_volume(rng)
    field = ClearanceField.from_obstacles(volume)
    ijk = rng.uniform(-0.5, np.asarray(volume.shape) - 0.5, size=(4000, 3))
    pts = volume.voxel_to_world(ijk)
    over = field.clearance(pts) - field.exact_clearance(pts)
    assert over.max() <= field.overestimate_mm
    assert over.max() > 0.3 * field.overestimate_mm  # the bound is not vacuous here


def random_scene(rng, masked: bool) -> Scene:
    volume = random_volume(rng)
    brain = None
    if masked:
        brain = Volume((rng.random(volume.shape) < 0.9).astype(np.uint8), volume.affine)
    return Scene.from_volumes(volume, brain)


@pytest.mark.parametrize("seed", range(10))
def test_compiled_free_test_never_accepts_a_point_the_exact_test_rejects(seed):
    rng = np.random.default_rng([11, seed])
    scene = random_scene(rng, masked=bool(seed % 2))
    radius = float(rng.uniform(0.3, 1.5))
    lookup = FieldLookup(scene, radius)
    pts = probe_points(rng, scene.obstacles, 20000)
    free = lookup.free_points(pts, np.zeros(len(pts)))
    exact = scene.surface_clearance(pts, radius)
    assert free.any()
    assert np.all(exact[free] >= 0)
    # the plain interpolated test alone would have accepted some of these (what the certificate is for)
    interp_only = scene.inside_workspace(pts) & (scene.interpolated_surface_clearance(pts, radius) >= 0)
    if seed == 0:
        assert np.any(interp_only & (exact < 0))
    assert np.array_equal(free, scene.is_free(pts, radius))


@pytest.mark.parametrize("seed", range(6))
def test_compiled_and_numpy_free_tests_agree_with_a_margin_and_in_a_local_frame(seed):
    rng = np.random.default_rng([12, seed])
    scene = random_scene(rng, masked=True)
    shape = np.asarray(scene.obstacles.shape)
    entry, target = scene.obstacles.voxel_to_world(np.zeros(3)), scene.obstacles.voxel_to_world(shape - 1.0)
    pb = PlanningProblem(scene, entry, target, NeedleSpec(diameter_mm=float(rng.uniform(0.6, 1.6))))
    f = FreeSpace(pb, margin_mm=0.4, slope=0.2)
    pts = probe_points(rng, scene.obstacles, 3000)
    reference = f.points_free_reference(pts)
    assert reference.any() and (~reference).any()
    assert np.array_equal(f.points_free(pts), reference)
    assert np.array_equal(f.points_free(pts, f.required(pts)), reference)
    assert np.array_equal([f.point_free(*p) for p in pts[:500]], reference[:500])
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = rng.uniform(-5, 5, size=3)
    local = (pts - T[:3, 3]) @ T[:3, :3]
    test = FieldLookup(scene, pb.needle.radius_mm, transform=T)
    assert np.array_equal([test.point_free(*p) for p in local[:500]],
                          scene.is_free(pts[:500], pb.needle.radius_mm))


def grazing_case():
    """One obstacle voxel; a straight path passing 0.77 mm from its centre at the spot where
    the trilinear field overestimates most (0.443 of a cell diagonal from it). A 0.9 mm
    needle radius lies between the exact and the interpolated distance there."""
    labels = np.zeros((12, 12, 12), np.int16)
    labels[5, 5, 5] = 1
    affine = np.diag([-1.0, 1.0, 1.0, 1.0])
    affine[:3, 3] = [6.0, -6.0, -6.0]
    scene = Scene.from_volumes(Volume(labels, affine))
    centre = scene.obstacles.voxel_to_world(np.array([5.0, 5.0, 5.0]))
    q = scene.obstacles.voxel_to_world(np.array([5.443, 5.443, 5.443]))
    d = scene.obstacles.voxel_to_world(np.array([1.0, -1.0, 0.0])) - scene.obstacles.voxel_to_world(np.zeros(3))
    d /= np.linalg.norm(d)
    points = q + np.linspace(-4.0, 4.0, 33)[:, None] * d  # 0.25 mm apart
    needle = NeedleSpec(kmax_per_mm=0.014, diameter_mm=1.8)
    return scene, centre, points, needle


def test_verify_rejects_a_path_that_grazes_an_obstacle_between_voxel_centres():
    scene, centre, points, needle = grazing_case()
    dense = densify(points, 0.1)
    assert scene.interpolated_surface_clearance(dense, needle.radius_mm).min() >= 0  # the field says free
    assert scene.surface_clearance(dense, needle.radius_mm).min() < -0.1  # exactly it is not
    pb = PlanningProblem(scene, points[0], points[-1], needle)
    ok, reason = verify_path(pb, points)
    assert not ok and "surface clearance" in reason
    # and the searches' compiled test refuses the path too
    assert not FreeSpace(pb).points_free(dense).all()
    # with a thinner needle the same path passes
    thin = PlanningProblem(scene, points[0], points[-1], NeedleSpec(kmax_per_mm=0.014, diameter_mm=1.4))
    assert verify_path(thin, points).ok


def test_metrics_clearances_are_exact_over_the_polyline_every_tenth_of_a_millimetre():
    scene, centre, points, _ = grazing_case()
    needle = NeedleSpec(kmax_per_mm=0.014, diameter_mm=1.0)
    coarse = points[2::4]  # 1 mm apart, the closest spot (points[16]) half-way between two of them
    pb = PlanningProblem(scene, coarse[0], coarse[-1], needle)
    m = path_metrics(pb, coarse)
    dense = densify(coarse, 0.1)
    brute = np.linalg.norm(dense - centre, axis=1) - needle.radius_mm
    assert m["d_min_mm"] == pytest.approx(brute.min(), abs=1e-9)
    assert m["d_mean_mm"] == pytest.approx(brute.mean(), abs=1e-9)
    assert m["d_min_mm"] < (np.linalg.norm(coarse - centre, axis=1) - needle.radius_mm).min() - 0.05
