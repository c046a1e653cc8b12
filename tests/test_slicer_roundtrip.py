"""3D Slicer round trip: what needlenav writes for Slicer lands at the right place.

Read back with the Markups JSON schema's own keys (plain json, not needlenav's reader) and
with slicerio for the segmentation, and compared in world RAS mm with plan.json and the
label map (CONTRACTS §1: Slicer files are LPS, x and y negated).
"""

from __future__ import annotations

import json

import _report_data as D
import numpy as np
import pytest

from needlenav.cli import main

SCHEMA = ("https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/"
          "Schema/markups-schema-v1.0.3.json#")


@pytest.fixture(scope="module")
def planned(tmp_path_factory):
    """A real ``needlenav plan`` run on the synthetic LPS-ordered scene."""
    folder = tmp_path_factory.mktemp("roundtrip")
    paths = D.make_scene(folder / "scene")
    out = folder / "plan"
    rc = main(["plan", "--obstacles", str(paths["obstacles"]), "--brain", str(paths["brain"]),
               "--labels", str(paths["labels"]), "--entry", "0,0,31", "--target", "0,0,-6",
               "--max-entries", "2", "--out", str(out)])
    assert rc == 0
    return out, paths


def _lps_to_ras(points) -> np.ndarray:
    return np.asarray(points, dtype=float) * np.array([-1.0, -1.0, 1.0])


def _check_markup_file(path) -> list[dict]:
    obj = json.loads(path.read_text())
    assert obj["@schema"] == SCHEMA
    for m in obj["markups"]:
        assert m["coordinateSystem"] == "LPS" and m["coordinateUnits"] == "mm"
        assert all(cp["positionStatus"] == "defined" for cp in m["controlPoints"])
        assert all(len(cp["position"]) == 3 for cp in m["controlPoints"])
    return obj["markups"]


def test_best_path_curve_reads_back_at_the_plan_positions(planned):
    out, _ = planned
    plan = json.loads((out / "plan.json").read_text())
    (curve,) = _check_markup_file(out / "best_path.mrk.json")
    assert curve["type"] == "Curve"
    ras = _lps_to_ras([cp["position"] for cp in curve["controlPoints"]])
    best = np.asarray(plan["candidates"][plan["best"]]["points"])
    np.testing.assert_allclose(ras, best, atol=1e-9)
    # the LPS file really is LPS: x and y flipped, not a copy of the RAS numbers
    assert not np.allclose(np.asarray(curve["controlPoints"][0]["position"]), best[0])


def test_candidate_curves_read_back_in_rank_order(planned):
    out, _ = planned
    plan = json.loads((out / "plan.json").read_text())
    curves = _check_markup_file(out / "candidates.mrk.json")
    assert len(curves) == len(plan["candidates"]) >= 1
    for curve, cand in zip(curves, plan["candidates"]):
        assert curve["type"] == "Curve"
        ras = _lps_to_ras([cp["position"] for cp in curve["controlPoints"]])
        np.testing.assert_allclose(ras, np.asarray(cand["points"]), atol=1e-9)


def test_entry_and_target_fiducials(planned):
    out, _ = planned
    plan = json.loads((out / "plan.json").read_text())
    (fid,) = _check_markup_file(out / "entry_target.mrk.json")
    assert fid["type"] == "Fiducial"
    pos = {cp["label"]: _lps_to_ras(cp["position"]) for cp in fid["controlPoints"]}
    np.testing.assert_allclose(pos["target"], plan["query"]["target"], atol=1e-9)
    np.testing.assert_allclose(pos["entry"], plan["candidates"][plan["best"]]["entry"], atol=1e-9)


def test_the_real_plan_gets_a_report(planned):
    out, _ = planned
    assert main(["report", str(out)]) == 0
    page = (out / "report.html").read_text()
    assert page.count('<tr class="best">') == 1 and "thalamus" in page


def _world_labels_from_seg(seg, world_ras: np.ndarray) -> np.ndarray:
    """Labels of a slicerio segmentation at world RAS points (nearest voxel)."""
    lps = world_ras * np.array([-1.0, -1.0, 1.0])
    inv = np.linalg.inv(np.asarray(seg["ijkToLPS"], dtype=float))
    ijk = np.rint(lps @ inv[:3, :3].T + inv[:3, 3]).astype(int)
    voxels = np.asarray(seg["voxels"])
    inside = np.all((ijk >= 0) & (ijk < voxels.shape[:3]), axis=1)
    out = np.zeros(len(world_ras), dtype=int)
    out[inside] = voxels[ijk[inside, 0], ijk[inside, 1], ijk[inside, 2]]
    return out


def test_segmentation_of_an_lps_grid_reads_back_at_the_same_world_places(tmp_path):
    import slicerio

    from needlenav.scene.loading import load_scene
    from needlenav.scene.segmentation import write_segmentation

    paths = D.make_scene(tmp_path / "scene")
    scene = load_scene(obstacles=paths["obstacles"], labels=paths["labels"])
    write_segmentation(tmp_path / "o.seg.nrrd", scene.obstacles, scene.labels, {"1": (0.2, 0.4, 1.0)})
    seg = slicerio.read_segmentation(str(tmp_path / "o.seg.nrrd"))
    names = {s["labelValue"]: s["name"] for s in seg["segments"]}
    assert names == {1: "lateral ventricles", 2: "thalamus"}
    centre, _ = D.VENTRICLE
    lo, hi = D.THALAMUS_BOX
    probes = np.array([centre, -centre * np.array([1, 1, -1]), 0.5 * (lo + hi), [0.0, 0.0, 0.0]])
    np.testing.assert_array_equal(_world_labels_from_seg(seg, probes), [1, 0, 2, 0])
    # and voxel for voxel against the label map, through both affines
    world = scene.obstacles.world_coordinates()
    np.testing.assert_array_equal(_world_labels_from_seg(seg, world), np.asarray(scene.obstacles.data).reshape(-1))


def test_mni_scene_seg_nrrd_has_named_coloured_segments_matching_the_label_map(tmp_path):
    import nibabel as nib
    import slicerio

    assert main(["scene", "mni", "--out", str(tmp_path / "mni"), "--format", "seg.nrrd"]) == 0
    seg = slicerio.read_segmentation(str(tmp_path / "mni" / "obstacles.seg.nrrd"))
    labels = json.loads((tmp_path / "mni" / "labels.json").read_text())
    by_value = {s["labelValue"]: s for s in seg["segments"]}
    assert {str(v): s["name"] for v, s in by_value.items()} == labels
    assert all(len(s.get("color", [])) == 3 for s in seg["segments"])
    img = nib.load(tmp_path / "mni" / "obstacles_label.nii.gz")
    data = np.asarray(img.dataobj)
    rng = np.random.default_rng(0)
    ijk = np.concatenate([np.argwhere(data != 0)[rng.choice(int((data != 0).sum()), 3000, replace=False)],
                          rng.integers(0, data.shape, size=(3000, 3))])
    world = ijk @ img.affine[:3, :3].T + img.affine[:3, 3]
    np.testing.assert_array_equal(_world_labels_from_seg(seg, world), data[ijk[:, 0], ijk[:, 1], ijk[:, 2]])
