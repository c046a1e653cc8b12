"""The clearance field: exact EDT with voxel sizes, trilinear in world space, any affine."""

import nrrd
import numpy as np
import pytest

from needlenav.errors import BadInputError
from needlenav.scene import ClearanceField, Volume
from needlenav.scene.readers import read_label_map

# Two spherical obstacles in world RAS mm
CENTRES = np.array([[-6.0, 4.0, 2.0], [9.0, -5.0, -3.0]])
RADII = np.array([5.0, 3.5])


def _true_clearance(points):
    d = np.linalg.norm(points[:, None, :] - CENTRES[None], axis=-1) - RADII[None]
    return np.clip(d.min(axis=1), 0, None)


def _rasterise(volume_shape, affine):
    grid = Volume(np.zeros(volume_shape, np.uint8), affine)
    centres = grid.world_coordinates().reshape(*volume_shape, 3)
    inside = np.zeros(volume_shape, bool)
    for c, r in zip(CENTRES, RADII):
        inside |= np.linalg.norm(centres - c, axis=-1) <= r
    return inside.astype(np.uint8)


def _ras_grid():
    shape = (45, 40, 36)
    affine = np.eye(4)
    affine[:3, 3] = [-22.0, -20.0, -18.0]
    return shape, affine


def _lps_anisotropic_grid():
    # LPS-ordered axes (i runs to the left, j posterior), 1.2 x 1.2 x 1.5 mm voxels
    shape = (38, 34, 25)
    affine = np.diag([-1.2, -1.2, 1.5, 1.0])
    affine[:3, 3] = [22.0, 20.0, -18.0]
    return shape, affine


def _free_points(rng, n=400):
    pts = rng.uniform([-15, -14, -12], [15, 14, 12], size=(n, 3))
    return pts[_true_clearance(pts) > 0.5]


def test_clearance_at_voxel_centres_is_the_exact_distance_to_obstacle_centres():
    rng = np.random.default_rng(1)
    data = (rng.random((9, 8, 7)) > 0.93).astype(np.uint8)
    affine = np.diag([0.7, 1.3, 2.1, 1.0])
    field = ClearanceField.from_obstacles(Volume(data, affine))
    vol = Volume(data, affine)
    obstacle_centres = vol.world_coordinates(data != 0)
    all_centres = vol.world_coordinates()
    brute = np.linalg.norm(all_centres[:, None] - obstacle_centres[None], axis=-1).min(axis=1)
    assert np.allclose(field.clearance(all_centres), brute, atol=1e-4)


def test_lps_anisotropic_label_map_gives_the_same_clearance_at_the_same_world_points(tmp_path):
    shape_a, affine_a = _ras_grid()
    shape_b, affine_b = _lps_anisotropic_grid()
    a = ClearanceField.from_obstacles(Volume(_rasterise(shape_a, affine_a), affine_a))
    # the LPS grid goes through a real NRRD file in LPS space, as a user would give it
    lps = np.diag([-1, -1, 1, 1.0]) @ affine_b
    nrrd.write(str(tmp_path / "lps.nrrd"), _rasterise(shape_b, affine_b),
               {"space": "left-posterior-superior", "space directions": lps[:3, :3].T, "space origin": lps[:3, 3]})
    volume_b, _ = read_label_map(tmp_path / "lps.nrrd")
    assert np.allclose(volume_b.affine, affine_b)
    b = ClearanceField.from_obstacles(volume_b)

    pts = _free_points(np.random.default_rng(2))
    ca, cb = a.clearance(pts), b.clearance(pts)
    # each rasterisation moves the obstacle surface by at most half a voxel diagonal
    tol = 0.5 * np.linalg.norm([1, 1, 1]) + 0.5 * np.linalg.norm([1.2, 1.2, 1.5])
    assert np.max(np.abs(ca - cb)) <= tol
    assert np.median(np.abs(ca - cb)) < 0.6
    assert np.max(np.abs(cb - _true_clearance(pts))) <= 0.5 * np.linalg.norm([1.2, 1.2, 1.5]) + 0.3


def test_a_million_queries_are_vectorised_and_match_single_queries():
    shape, affine = _ras_grid()
    field = ClearanceField.from_obstacles(Volume(_rasterise(shape, affine), affine))
    pts = np.random.default_rng(3).uniform([-20, -18, -16], [20, 18, 16], size=(1_000_000, 3))
    values = field.clearance(pts)
    assert values.shape == (1_000_000,) and np.all(np.isfinite(values)) and np.all(values >= 0)
    for i in (0, 12345, 999_999):
        assert values[i] == pytest.approx(float(field.clearance(pts[i])), abs=1e-5)
    grid_shaped = field.clearance(pts[:600].reshape(20, 30, 3))
    assert grid_shaped.shape == (20, 30)


def test_signed_distance_is_negative_inside_and_points_out_of_the_collision():
    shape, affine = _ras_grid()
    field = ClearanceField.from_obstacles(Volume(_rasterise(shape, affine), affine))
    centre = CENTRES[0]
    assert field.signed_distance(centre) < -3.0
    assert field.clearance(centre) == 0.0
    probe = centre + np.array([2.0, 0.0, 0.0])
    h = 0.5
    grad = np.array([(field.signed_distance(probe + h * e) - field.signed_distance(probe - h * e)) / (2 * h)
                     for e in np.eye(3)])
    assert grad[0] > 0.5 and abs(grad[1]) < 0.5 and abs(grad[2]) < 0.5


def test_surface_clearance_subtracts_the_needle_radius():
    shape, affine = _ras_grid()
    field = ClearanceField.from_obstacles(Volume(_rasterise(shape, affine), affine))
    pts = _free_points(np.random.default_rng(4), 50)
    assert np.allclose(field.surface_clearance(pts, 1.25), field.clearance(pts) - 1.25)


def test_empty_obstacle_volume_is_refused():
    with pytest.raises(BadInputError, match="obstacle set is empty"):
        ClearanceField.from_obstacles(Volume(np.zeros((4, 4, 4), np.uint8), np.eye(4)))


def _masked_scene():
    from needlenav.scene import Scene

    shape, affine = _lps_anisotropic_grid()
    obstacles = Volume(_rasterise(shape, affine), affine)
    grid = Volume(np.zeros(shape, np.uint8), affine)
    centres = grid.world_coordinates().reshape(*shape, 3)
    brain = Volume((np.linalg.norm(centres - [1.0, 0.0, 0.0], axis=-1) <= 14.0).astype(np.uint8), affine)
    return Scene.from_volumes(obstacles, brain)


def test_is_free_is_inside_the_workspace_with_interpolated_margin_and_exact_clearance():
    scene = _masked_scene()
    pts = np.random.default_rng(3).uniform(-25, 25, (2000, 3))
    exact = scene.surface_clearance(pts, 1.25)
    interp = scene.interpolated_surface_clearance(pts, 1.25)
    inside = scene.inside_workspace(pts)
    band = scene.clearance.overestimate_mm
    for need in (0.0, np.linspace(0.0, 2.0, len(pts))):
        expected = inside & (interp >= need) & ((interp >= band) | (exact >= 0))
        got = scene.is_free(pts, 1.25, need)
        assert np.array_equal(got, expected)
        assert np.all(exact[got] >= 0)  # never accepts what the exact test rejects
    assert scene.is_free(pts, 1.25).any() and not scene.is_free(pts, 1.25).all()


def test_scene_surface_clearance_is_the_exact_one_and_the_field_keeps_the_interpolated_one():
    scene = _masked_scene()
    pts = _free_points(np.random.default_rng(5), 300)
    centres = scene.obstacles.world_coordinates(np.asarray(scene.obstacles.data) != 0)
    brute = np.linalg.norm(pts[:, None] - centres[None], axis=-1).min(axis=1) - 1.25
    assert np.allclose(scene.surface_clearance(pts, 1.25), brute, atol=1e-9)
    assert np.allclose(scene.interpolated_surface_clearance(pts, 1.25), scene.clearance.clearance(pts) - 1.25)
    assert np.max(np.abs(scene.interpolated_surface_clearance(pts, 1.25) - brute)) > 1e-3  # they differ


def test_workspace_box_holds_exactly_the_mask_voxel_centres():
    scene = _masked_scene()
    lo, hi = scene.workspace_box
    centres = scene.obstacles.world_coordinates(scene.workspace_mask)
    assert np.allclose(lo, centres.min(axis=0)) and np.allclose(hi, centres.max(axis=0))
    assert scene.workspace_box is scene.workspace_box  # computed once
    with pytest.raises(ValueError):
        lo[0] = 0.0  # read-only
