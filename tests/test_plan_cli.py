"""`needlenav plan` (CONTRACTS §3): outputs, exit codes, nothing written on bad input."""

import json

import nibabel as nib
import numpy as np
import pytest

from needlenav.cli import main
from needlenav.errors import BadInputError
from needlenav.io.markups import read_markup_points
from needlenav.io.plan_json import read_plan_json
from needlenav.planning.problem import NeedleSpec

ENTRY, TARGET = "0,20,13", "36,21,15"


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("scene")
    n = 40
    ijk = np.indices((n, n, n)).transpose(1, 2, 3, 0)
    labels = (np.linalg.norm(ijk - 20, axis=-1) <= 4).astype(np.uint8)
    nib.save(nib.Nifti1Image(labels, np.eye(4)), str(d / "obstacles.nii.gz"))
    shell_d = np.linalg.norm(ijk - 15, axis=-1)
    shell = ((shell_d >= 5) & (shell_d <= 8)).astype(np.uint8)
    nib.save(nib.Nifti1Image(shell, np.eye(4)), str(d / "shell.nii.gz"))
    (d / "names.json").write_text(json.dumps({"1": "ball"}))
    return d


def run(files, out, *extra):
    return main(["plan", "--obstacles", str(files / "obstacles.nii.gz"), "--labels", str(files / "names.json"),
                 "--out", str(out), *extra])


def test_plan_writes_the_contract_files_and_exits_0(files, tmp_path, capsys):
    out = tmp_path / "plan"
    assert run(files, out, "--entry", ENTRY, "--target", TARGET, "--entry-radius", "3", "--max-entries", "2") == 0
    obj = json.loads((out / "plan.json").read_text())
    assert set(["version", "query", "needle", "scene", "candidates", "failures", "best", "timing_s"]) <= set(obj)
    assert obj["query"] == {"entry": [0.0, 20.0, 13.0], "entry_radius_mm": 3.0, "target": [36.0, 21.0, 15.0],
                            "planner": "ksv", "seed": 0}
    assert obj["needle"] == {"kmax_per_mm": 0.014, "diameter_mm": 2.5}
    assert obj["scene"]["labels"] == {"1": "ball"} and obj["scene"]["voxel_size_mm"] == [1.0, 1.0, 1.0]
    assert obj["best"] == 0
    cand = obj["candidates"][0]
    assert set(cand["metrics"]) == {"length_mm", "normalized_length_pct", "d_min_mm", "d_mean_mm",
                                    "k_max_per_mm", "cost"}
    curve = cand["curve"]  # the free chord here: a degree-1 NURBS (a KSV path would be cubic)
    assert curve["type"] == "nurbs" and curve["degree"] in (1, 3)
    assert cand["points"][-1] == [36.0, 21.0, 15.0]
    assert len(curve["knots"]) == len(curve["weights"]) + curve["degree"] + 1
    plan = read_plan_json(out / "plan.json")
    assert np.allclose(plan.candidates[0].points, cand["points"])
    # Slicer markups in LPS
    mk = json.loads((out / "best_path.mrk.json").read_text())
    assert mk["@schema"].endswith("markups-schema-v1.0.3.json#")
    m = mk["markups"][0]
    assert m["type"] == "Curve" and m["coordinateSystem"] == "LPS" and m["coordinateUnits"] == "mm"
    assert all(cp["positionStatus"] == "defined" for cp in m["controlPoints"])
    assert m["controlPoints"][-1]["position"] == [-36.0, -21.0, 15.0]
    assert np.allclose(read_markup_points(out / "best_path.mrk.json")[0], cand["points"])
    fid = json.loads((out / "entry_target.mrk.json").read_text())["markups"][0]
    assert fid["type"] == "Fiducial" and [cp["label"] for cp in fid["controlPoints"]] == ["entry", "target"]
    table = capsys.readouterr().out
    assert "rank" in table and "F_cost" in table


def test_no_feasible_path_exits_3_and_writes_the_reasons(files, tmp_path):
    out = tmp_path / "none"
    rc = main(["plan", "--obstacles", str(files / "shell.nii.gz"), "--entry", "0,15,15", "--target", "15,15,15",
               "--entry-radius", "0", "--out", str(out)])
    assert rc == 3
    obj = json.loads((out / "plan.json").read_text())
    assert obj["candidates"] == [] and obj["best"] is None
    assert obj["failures"] and obj["failures"][0]["reason"]


@pytest.mark.parametrize("extra,message", [
    (["--kmax", "0"], "--kmax"),
    (["--kmax", "1.5"], "--kmax"),
    (["--diameter", "0"], "--diameter"),
    (["--diameter", "25"], "--diameter"),
    (["--entry", "nan,20,13"], "--entry"),
    (["--entry", "0,20"], "--entry"),
    (["--target", "36,21"], "--target"),
    (["--target", "500,21,15"], "outside the image volume"),
    (["--entry", "500,20,13"], "outside the image volume"),
    (["--entry", "15,15,15"], "from the volume surface"),
    (["--entry", TARGET], "same point"),
    (["--target", "20,20,20"], "surface clearance"),
    (["--entry-radius", "-1"], "--entry-radius"),
    (["--max-entries", "0"], "--max-entries"),
    (["--planner", "nope"], "unknown planner"),
])
def test_bad_input_exits_2_with_one_line_and_writes_nothing(files, tmp_path, capsys, extra, message):
    out = tmp_path / "bad"
    args = {"--entry": ENTRY, "--target": TARGET, "--entry-radius": "0"}
    for k, v in zip(extra[::2], extra[1::2]):
        args[k] = v
    argv = [x for kv in args.items() for x in kv]
    assert run(files, out, *argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err
    assert not out.exists()
    assert not any(p.name.startswith(".bad") for p in tmp_path.iterdir())


def test_needle_errors_name_the_parameter_in_python_and_the_flag_on_the_command_line(files, tmp_path, capsys):
    with pytest.raises(BadInputError, match=r"^kmax_per_mm must lie in \(0, 1\] mm\^-1, got 1.5$"):
        NeedleSpec(kmax_per_mm=1.5)
    with pytest.raises(BadInputError, match=r"^diameter_mm must lie in \(0, 20\] mm, got 0$"):
        NeedleSpec(diameter_mm=0)
    assert run(files, tmp_path / "a", "--entry", ENTRY, "--target", TARGET, "--kmax", "1.5") == 2
    err = capsys.readouterr().err
    assert "--kmax must lie in (0, 1] mm^-1, got 1.5" in err and "kmax_per_mm" not in err
    assert run(files, tmp_path / "b", "--entry", ENTRY, "--target", TARGET, "--diameter", "25") == 2
    err = capsys.readouterr().err
    assert "--diameter must lie in (0, 20] mm, got 25.0" in err and "diameter_mm" not in err


def test_help_shows_an_example(capsys):
    with pytest.raises(SystemExit):
        main(["plan", "--help"])
    out = capsys.readouterr().out
    assert "needlenav plan --scene mni" in out and "--entry-radius" in out
