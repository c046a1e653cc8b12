"""The built-in brain: obstacle definitions, volumes, workspace, cache and demo queries."""

import numpy as np
import pytest

from needlenav.scene import mni
from needlenav.scene.entry import brain_surface_points, entry_points


@pytest.fixture(scope="session")
def mni_cache(tmp_path_factory):
    """One cache folder per test session (shared with the CLI tests): one cold build."""
    return tmp_path_factory.getbasetemp() / "needlenav-cache"


@pytest.fixture(scope="module")
def scene(mni_cache):
    return mni.load_mni_scene(cache_dir=mni_cache)


@pytest.fixture(scope="module")
def aal(scene):
    return mni.resample_nearest(mni._load_nifti(mni._aal3_path()), mni.mni_t1())


def _ml(scene, mask):
    return float(mask.sum() * np.prod(scene.obstacles.voxel_sizes) / 1000.0)


def test_grid_labels_and_names(scene):
    assert scene.obstacles.shape == (197, 233, 189)
    assert np.allclose(scene.obstacles.voxel_sizes, 1.0)
    values = set(np.unique(scene.obstacles.data).tolist())
    assert values == {0, 1, 2, 3, 4}
    assert scene.labels == mni.LABELS
    assert scene.labels["4"] == "sulcal CSF (vessel proxy)"
    assert scene.source == "mni"


def test_atlas_resampling_puts_the_named_regions_where_mni_says(aal):
    names = mni.aal3_names()
    t1 = mni.mni_t1()
    for point, region in [((-13, 14, 9), "Caudate_L"), ((25, 2, 2), "Pallidum_R"), ((-28, -22, -14), "Hippocampus_L")]:
        ijk = t1.nearest_voxel(np.array(point, float))
        assert names[int(aal[tuple(ijk)])] == region
    assert not np.isin(aal, [81, 82]).any()  # AAL3 has no voxel of its old thalamus labels


def test_thalamus_and_pallidum_are_the_aal3_labels(scene, aal):
    labels = np.asarray(scene.obstacles.data)
    assert np.array_equal(labels == 2, np.isin(aal, mni.THALAMUS_AAL3) & np.asarray(scene.brain.data))
    assert np.all(np.isin(aal[labels == 3], mni.PALLIDUM_AAL3))


def test_volumes_are_in_the_range_of_the_literature(scene):
    labels = np.asarray(scene.obstacles.data)
    affine = scene.obstacles.affine
    assert np.allclose(affine[:3, :3], np.diag(np.diag(affine[:3, :3])))  # axis-aligned grid
    x = (affine[0, 0] * np.arange(labels.shape[0]) + affine[0, 3])[:, None, None]
    ventricles = _ml(scene, labels == 1)
    assert 10.0 < ventricles < 40.0  # lateral + third ventricles of young adults
    for side in (x < 0, x > 0):
        assert 6.0 < _ml(scene, (labels == 2) & side) < 11.0  # thalamus ~7-8 mL per side
        assert 1.2 < _ml(scene, (labels == 3) & side) < 3.5  # globus pallidus ~1.5-2.5 mL
    assert 20.0 < _ml(scene, labels == 4) < 200.0


def test_ventricles_are_deep_and_the_fissures_are_vessel_proxy(scene):
    labels = np.asarray(scene.obstacles.data)
    surface = brain_surface_points(scene)
    ventricle_points = scene.obstacles.world_coordinates(labels == 1)
    depth = scene.surface.tree.query(ventricle_points)[0]
    assert depth.min() > 5.0
    centre = ventricle_points.mean(axis=0)  # the system straddles the midline, above the thalami
    assert abs(centre[0]) < 2.0 and -25 < centre[1] < 0 and 5 < centre[2] < 25
    left = (ventricle_points[:, 0] < 0).mean()
    assert 0.4 < left < 0.6
    for fissure in ([0.0, 30.0, 40.0], [0.0, -40.0, 50.0]):  # interhemispheric
        assert labels[tuple(scene.obstacles.nearest_voxel(np.array(fissure)))] == 4
    sylvian = np.mgrid[-3:4, -3:4, -3:4].reshape(3, -1).T + np.array([-41.0, 5.0, -10.0])
    assert np.any(scene.obstacles.sample_nearest(sylvian) == 4)
    # gyral crowns stay free: most of the envelope surface has room for a 2.5 mm needle
    free = scene.surface_clearance(surface, 1.25) >= 0
    assert 0.6 < free.mean() < 0.99


def test_obstacles_lie_in_the_workspace_envelope(scene):
    labels = np.asarray(scene.obstacles.data)
    brain = np.asarray(scene.brain.data)
    assert not np.any((labels != 0) & ~brain)
    assert np.all(brain[mni.mni_t1().data > 0])  # the envelope contains the template brain


def test_cache_reload_gives_the_same_scene(scene, mni_cache):
    again = mni.load_mni_scene(cache_dir=mni_cache)
    assert again is not scene
    assert np.array_equal(again.obstacles.data, scene.obstacles.data)
    assert np.array_equal(again.brain.data, scene.brain.data)
    assert np.array_equal(again.clearance.clearance_grid, scene.clearance.clearance_grid)
    assert np.array_equal(again.clearance.signed, scene.clearance.signed)
    assert (mni_cache / f"mni-{mni.cache_key()}").is_dir()
    assert mni.cache_key() != mni.cache_key(mni.MniParameters(sulcal_depth_mm=4.0))


def test_a_corrupt_or_partial_cache_is_not_used(tmp_path, mni_cache):
    import shutil

    folder = tmp_path / f"mni-{mni.cache_key()}"
    shutil.copytree(mni_cache / folder.name, folder)
    assert mni._read_cache(folder) is not None
    (folder / "labels.npy").write_bytes(b"garbage")
    assert mni._read_cache(folder) is None  # load_mni_scene then rebuilds
    (folder / "labels.npy").unlink()
    assert mni._read_cache(folder) is None


def test_ten_queries_five_per_hemisphere_with_free_targets_and_entries(scene, aal):
    queries = mni.mni_queries()
    assert len(queries) == 10 and len({q["name"] for q in queries}) == 10
    assert sum(q["target"][0] < 0 for q in queries) == 5
    assert all(np.sign(q["entry"][0]) == np.sign(q["target"][0]) for q in queries)
    assert all(q["name"][0] == ("L" if q["target"][0] < 0 else "R") for q in queries)
    names = mni.aal3_names()
    region = {"caudate": "Caudate", "putamen": "Putamen", "hippocampus": "Hippocampus",
              "amygdala": "Amygdala", "accumbens": "N_Acc"}
    for q in queries:
        assert q["entry_radius_mm"] == 10.0
        target = np.array(q["target"])
        assert scene.surface_clearance(target, 1.25) >= 0  # a 2.5 mm needle fits at the target
        assert scene.inside_workspace(target)
        for key, prefix in region.items():
            if key in q["name"]:
                assert names[int(aal[tuple(scene.obstacles.nearest_voxel(target))])].startswith(prefix)
        entries = entry_points(scene, q["entry"], 10.0, 20, 1.25, rng=0)
        assert len(entries) == 20  # every area has a full pool of free entry points


def test_queries_are_reachable_by_a_curvature_bounded_needle(scene):
    access = [mni.query_access(scene, q, needle_radius_mm=1.25, max_entries=20, k_max=0.014)
              for q in mni.mni_queries()]
    for a in access:
        # straight or one arc with k <= 0.014, free on the exact clearance (R3-stn: 14 of 20, its arcs graze
        # sulcal CSF between voxel centres, which the interpolated field used to let through)
        assert a.arc_free >= 0.7 * a.entry_points, a
    assert sum(a.straight_free for a in access) >= 0.5 * sum(a.entry_points for a in access)
    median = float(np.median([a.median_distance_mm for a in access]))
    assert 70.0 <= median <= 86.0  # the thesis's median entry-target distance is 78 mm


def test_arc_points_have_the_asked_curvature_and_ends():
    e, t = np.array([0.0, 0.0, 0.0]), np.array([60.0, 10.0, -20.0])
    pts = mni.arc_points(e, t, 0.014, 1.0)
    assert np.allclose(pts[0], e) and np.allclose(pts[-1], t)
    centre = pts.mean(axis=0)  # not the centre; use three points for the circumradius
    a, b, c = pts[0], pts[len(pts) // 2], pts[-1]
    radius = np.linalg.norm(a - b) * np.linalg.norm(b - c) * np.linalg.norm(c - a) / (
        2 * np.linalg.norm(np.cross(b - a, c - a)))
    assert radius == pytest.approx(1 / 0.014, rel=1e-6)
    assert np.all(np.linalg.norm(np.diff(pts, axis=0), axis=1) <= 0.5 + 1e-9)
    assert mni.arc_points(e, np.array([200.0, 0, 0]), 0.014, 0.0) is None
    assert centre.shape == (3,)
