"""``needlenav scene mni`` output, and bad scene input through the command line (exit 2)."""

import json

import nibabel as nib
import numpy as np
import pytest

from needlenav.cli import main
from needlenav.scene import mni
from needlenav.scene.readers import read_label_map


@pytest.fixture(autouse=True)
def _session_cache(tmp_path_factory, monkeypatch):
    # the same folder as tests/test_scene_mni.py uses, so the brain is built once per session
    monkeypatch.setenv("NEEDLENAV_CACHE_DIR", str(tmp_path_factory.getbasetemp() / "needlenav-cache"))


def test_scene_mni_writes_exactly_the_contract_files(tmp_path, capsys):
    out = tmp_path / "scene"
    assert main(["scene", "mni", "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(
        ["t1.nii.gz", "obstacles_label.nii.gz", "brain_mask.nii.gz", "labels.json", "queries.json"])
    label_img = nib.load(str(out / "obstacles_label.nii.gz"))
    assert np.issubdtype(label_img.get_data_dtype(), np.integer)
    labels = np.asarray(label_img.dataobj)
    assert set(np.unique(labels).tolist()) == {0, 1, 2, 3, 4}
    t1 = nib.load(str(out / "t1.nii.gz"))
    mask = nib.load(str(out / "brain_mask.nii.gz"))
    assert np.allclose(t1.affine, label_img.affine) and np.allclose(mask.affine, label_img.affine)
    assert t1.shape == labels.shape == mask.shape == (197, 233, 189)
    assert set(np.unique(np.asarray(mask.dataobj)).tolist()) == {0, 1}
    assert json.loads((out / "labels.json").read_text()) == mni.LABELS
    queries = json.loads((out / "queries.json").read_text())
    assert queries == mni.mni_queries()
    assert all(set(q) == {"name", "entry", "entry_radius_mm", "target"} for q in queries)
    # what was written is a scene needlenav reads back as the same obstacles
    volume, _ = read_label_map(out / "obstacles_label.nii.gz")
    assert np.array_equal(volume.data, labels)


def test_scene_mni_seg_nrrd_has_named_coloured_segments(tmp_path):
    import slicerio

    out = tmp_path / "scene"
    assert main(["scene", "mni", "--out", str(out), "--format", "seg.nrrd"]) == 0
    seg = slicerio.read_segmentation(str(out / "obstacles.seg.nrrd"))
    names = [s["name"] for s in seg["segments"]]
    assert names == ["ventricles", "thalamus", "globus pallidus", "sulcal CSF (vessel proxy)"]
    assert all(len(s["color"]) == 3 for s in seg["segments"])
    volume, seg_names = read_label_map(out / "obstacles.seg.nrrd")
    nifti, _ = read_label_map(out / "obstacles_label.nii.gz")
    assert np.allclose(volume.affine, nifti.affine)
    assert np.array_equal(volume.data, nifti.data)
    assert seg_names == mni.LABELS


def test_scene_help_has_an_example(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["scene", "--help"])
    assert exc.value.code == 0
    assert "needlenav scene mni --out" in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv, message",
    [
        (["scene", "brain42"], "unknown built-in scene 'brain42'"),
        (["scene", "mni", "--format", "png"], "--format must be one of nifti, seg.nrrd"),
    ],
)
def test_scene_bad_arguments_exit_2_and_write_nothing(tmp_path, capsys, argv, message):
    out = tmp_path / "scene"
    assert main(argv + ["--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []  # not even a staging folder is left


def test_scene_out_that_is_a_file_exits_2(tmp_path, capsys):
    target = tmp_path / "file"
    target.write_text("x")
    assert main(["scene", "mni", "--out", str(target)]) == 2
    assert "is not a folder" in capsys.readouterr().err
    assert target.read_text() == "x"


# --- bad obstacle files through the planner's command line (when it exists) ------------


def _bad_files(tmp_path):
    eye = np.eye(4)
    good = np.zeros((20, 20, 20), np.uint8)
    good[8:12, 8:12, 8:12] = 1
    cases = {}
    cases["missing"] = (tmp_path / "missing.nii.gz", "file not found")
    (tmp_path / "text.nii.gz").write_text("not an image")
    cases["not-an-image"] = (tmp_path / "text.nii.gz", "not a readable NIfTI")
    nib.save(nib.Nifti1Image(np.random.default_rng(0).integers(0, 3, (40, 40, 40)).astype(np.uint8), eye),
             str(tmp_path / "full.nii.gz"))
    blob = (tmp_path / "full.nii.gz").read_bytes()
    (tmp_path / "cut.nii.gz").write_bytes(blob[: len(blob) // 2])
    cases["truncated"] = (tmp_path / "cut.nii.gz", "cut.nii.gz")
    nib.save(nib.Nifti1Image(np.ones((20, 20), np.uint8), eye), str(tmp_path / "flat.nii.gz"))
    cases["2d"] = (tmp_path / "flat.nii.gz", "got 2D")
    nib.save(nib.Nifti1Image(np.ones((20, 20, 20, 2), np.uint8), eye), str(tmp_path / "t.nii.gz"))
    cases["4d"] = (tmp_path / "t.nii.gz", "got 4D")
    nib.save(nib.Nifti1Image(good.astype(np.float32) * 0.5, eye), str(tmp_path / "float.nii.gz"))
    cases["float"] = (tmp_path / "float.nii.gz", "non-integer (float) label values")
    nib.save(nib.Nifti1Image(good, np.diag([20.0, 1, 1, 1])), str(tmp_path / "vox.nii.gz"))
    cases["voxel-size"] = (tmp_path / "vox.nii.gz", "outside the accepted 0.05-10 mm")
    nib.save(nib.Nifti1Image(np.zeros_like(good), eye), str(tmp_path / "empty.nii.gz"))
    cases["empty"] = (tmp_path / "empty.nii.gz", "the obstacle set is empty")
    return cases


CASES = ["missing", "not-an-image", "truncated", "2d", "4d", "float", "voxel-size", "empty"]


@pytest.mark.parametrize("case", CASES)
def test_bad_obstacles_through_plan_exit_2_and_write_nothing(tmp_path, capsys, case):
    inputs = tmp_path / "inputs"
    inputs.mkdir()
    path, message = _bad_files(inputs)[case]
    out = tmp_path / "plan"
    code = main(["plan", "--obstacles", str(path), "--entry", "10,10,19", "--target", "10,10,4",
                 "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2
    assert message in err and err.count("\n") == 1
    assert not out.exists()


@pytest.mark.parametrize(
    "entry, message",
    [
        ("10,10,95", "lies outside the image volume"),
        ("19,19,26", "mm from the brain mask surface (at most 10 mm"),
        ("nan,10,19", "must be finite"),
    ],
)
def test_bad_entry_through_plan_exits_2_and_writes_nothing(tmp_path, capsys, entry, message):
    shape = (40, 40, 40)
    ijk = np.indices(shape).transpose(1, 2, 3, 0)
    r = np.linalg.norm(ijk - 19.5, axis=-1)
    brain = (r <= 18).astype(np.uint8)
    obstacles = np.zeros(shape, np.uint8)
    obstacles[r <= 3] = 1
    nib.save(nib.Nifti1Image(obstacles, np.eye(4)), str(tmp_path / "o.nii.gz"))
    nib.save(nib.Nifti1Image(brain, np.eye(4)), str(tmp_path / "b.nii.gz"))
    out = tmp_path / "plan"
    code = main(["plan", "--obstacles", str(tmp_path / "o.nii.gz"), "--brain", str(tmp_path / "b.nii.gz"),
                 "--entry", entry, "--target", "19,19,8", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2
    assert message in err and err.count("\n") == 1
    assert not out.exists()
