"""`needlenav loop` (CONTRACTS §6) on a small synthetic scene: outputs, reproduction, bad input."""

from __future__ import annotations

import json

import nibabel as nib
import numpy as np
import pytest

from needlenav.cli import main
from needlenav.io.insertion_log import read_insertion_log
from needlenav.io.params import read_params
from needlenav.io.plan_json import read_plan_json
from needlenav.loop.navigator import replay
from needlenav.loop.outputs import FILES, read_numeric_csv
from needlenav.loop.strategies import get_strategy
from needlenav.scene.loading import load_scene

N = 90


@pytest.fixture(scope="module")
def scene_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("loopscene")
    ijk = np.indices((N, N, N)).transpose(1, 2, 3, 0).astype(float)
    labels = np.zeros((N, N, N), np.int16)
    labels[np.linalg.norm(ijk - np.array([45, 60, 45]), axis=-1) <= 6] = 1
    nib.save(nib.Nifti1Image(labels, np.eye(4)), str(d / "labels.nii.gz"))
    return d


@pytest.fixture(scope="module")
def plan_dir(scene_files):
    out = scene_files / "plan"
    # a curved path: from a pose whose heading is 15 deg off the chord
    code = main(["plan", "--obstacles", str(scene_files / "labels.nii.gz"), "--tip", "10,45,45",
                 "--heading", "0.966,-0.259,0", "--target", "70,45,45", "--out", str(out)])
    assert code == 0
    return out


@pytest.fixture(scope="module")
def loop_dir(scene_files, plan_dir):
    out = scene_files / "loop"
    code = main(["loop", "--plan", str(plan_dir), "--obstacles", str(scene_files / "labels.nii.gz"),
                 "--strategy", "replan", "--mismatch", "nominal", "--seed", "1", "--out", str(out)])
    assert code == 0
    return out


def test_writes_every_file_of_the_contract(loop_dir):
    for name in FILES:
        assert (loop_dir / name).is_file(), name
    s = json.loads((loop_dir / "summary.json").read_text())
    for key in ("strategy", "mismatch", "seed", "target_error_mm", "max_deviation_mm",
                "min_true_surface_clearance_mm", "collided", "replans", "replan_ms", "estimate"):
        assert key in s
    assert set(s["replan_ms"]) == {"median", "p95", "max"}
    assert set(s["estimate"]) == {"e_t_median_mm", "roll_p95_deg"}
    assert s["strategy"] == "replan" and s["mismatch"] == "nominal" and s["seed"] == 1
    assert s["collided"] == (s["min_true_surface_clearance_mm"] < 0)
    assert s["stop_reason"] == "target reached"
    p = read_params(loop_dir / "params.toml")
    assert p.model == "pbn4" and p.k == pytest.approx(9.25e-4) and p.radius_mm == 1.25
    assert p.simulation["mismatch_preset"] == "nominal" and "steering" in p.simulation["mismatch"]
    truth = read_numeric_csv(loop_dir / "truth.csv")
    for col in ("t", "depth_mm", "tip_x", "tip_y", "tip_z", "true_1_x", "true_4_roll_deg"):
        assert col in truth
    cmd = read_numeric_csv(loop_dir / "commands.csv")
    assert [c for c in cmd][:8] == ["t", "l1", "l2", "l3", "l4", "kappa_x", "kappa_y", "kappa_z"]
    assert len(cmd["t"]) == len(truth["t"])
    for line in (loop_dir / "replans.jsonl").read_text().splitlines():
        rec = json.loads(line)
        assert {"t", "tip", "heading", "ok", "ms", "length_mm"} <= set(rec)


def test_the_final_true_tip_is_near_the_target(loop_dir):
    s = json.loads((loop_dir / "summary.json").read_text())
    assert s["target_error_mm"] < 5.0


def test_estimate_on_the_log_reproduces_est_csv(loop_dir, tmp_path):
    out = tmp_path / "est.csv"
    assert main(["estimate", "--params", str(loop_dir / "params.toml"), "--log", str(loop_dir / "log.csv"),
                 "--out", str(out)]) == 0
    assert out.read_text() == (loop_dir / "est.csv").read_text()


def test_commands_are_a_function_of_the_log_and_the_plan(loop_dir, plan_dir, scene_files):
    """Recompute commands.csv from log.csv, params.toml (what a session records) and the plan:
    the controller, the stopping rule and the replanner never saw the truth."""
    log = read_insertion_log(loop_dir / "log.csv", 4)
    params = read_params(loop_dir / "params.toml")
    plan = read_plan_json(plan_dir / "plan.json")
    scene = load_scene(obstacles=scene_files / "labels.nii.gz")
    cmds = replay(log, plan, params, get_strategy("replan"), 10.0, 1, scene)
    rec = read_numeric_csv(loop_dir / "commands.csv")
    assert len(cmds) == len(rec["t"])
    L = np.array([c.lengths for c in cmds])
    K = np.array([c.kappa for c in cmds])
    for i in range(4):
        assert np.allclose(L[:, i], rec[f"l{i + 1}"], rtol=0, atol=1e-8)
    for i, a in enumerate("xyz"):
        # commands.csv keeps 10 significant digits
        assert np.allclose(K[:, i], rec[f"kappa_{a}"], rtol=1e-9, atol=1e-15, equal_nan=True)


def test_same_seed_same_outputs(loop_dir, plan_dir, scene_files, tmp_path):
    out = tmp_path / "again"
    assert main(["loop", "--plan", str(plan_dir), "--obstacles", str(scene_files / "labels.nii.gz"),
                 "--strategy", "replan", "--mismatch", "nominal", "--seed", "1", "--out", str(out)]) == 0
    for name in ("log.csv", "est.csv", "truth.csv", "commands.csv"):
        assert (out / name).read_text() == (loop_dir / name).read_text(), name
    a, b = (json.loads((d / "summary.json").read_text()) for d in (out, loop_dir))
    a.pop("replan_ms"), b.pop("replan_ms")
    assert a == b


@pytest.mark.parametrize("extra,needle", [
    (["--strategy", "wiggle"], "unknown strategy"),
    (["--mismatch", "mild"], "unknown preset"),
    (["--rate", "0.5"], "--rate"),
    (["--rate", "201"], "--rate"),
    (["--sigma", "2.5"], "--sigma"),
    (["--sigma", "-0.1"], "--sigma"),
    (["--sigma", "abc"], "--sigma"),
])
def test_bad_input_is_one_line_exit_2_nothing_written(extra, needle, plan_dir, scene_files, tmp_path, capsys):
    out = tmp_path / "bad"
    code = main(["loop", "--plan", str(plan_dir), "--obstacles", str(scene_files / "labels.nii.gz"),
                 "--out", str(out)] + extra)
    err = capsys.readouterr().err
    assert code == 2 and needle in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def _plan_variant(plan_dir, tmp_path, **needle):
    obj = json.loads((plan_dir / "plan.json").read_text())
    obj["needle"].update(needle)
    d = tmp_path / "variant"
    d.mkdir()
    (d / "plan.json").write_text(json.dumps(obj))
    return d


@pytest.mark.parametrize("needle,msg", [({"diameter_mm": 2.0}, "diameter"), ({"kmax_per_mm": 0.02}, "kmax_per_mm")])
def test_a_plan_for_another_needle_is_bad_input(needle, msg, plan_dir, scene_files, tmp_path, capsys):
    d = _plan_variant(plan_dir, tmp_path, **needle)
    out = tmp_path / "o"
    code = main(["loop", "--plan", str(d), "--obstacles", str(scene_files / "labels.nii.gz"), "--out", str(out)])
    assert code == 2 and msg in capsys.readouterr().err and not out.exists()


def test_no_plan_json_is_bad_input(scene_files, tmp_path, capsys):
    out = tmp_path / "o"
    code = main(["loop", "--plan", str(tmp_path), "--obstacles", str(scene_files / "labels.nii.gz"), "--out", str(out)])
    assert code == 2 and "no plan.json" in capsys.readouterr().err and not out.exists()


def test_a_plan_without_candidates_exits_3(plan_dir, scene_files, tmp_path):
    obj = json.loads((plan_dir / "plan.json").read_text())
    obj["candidates"], obj["best"] = [], None
    obj["failures"] = [{"entry": obj["query"]["entry"], "reason": "none"}]
    d = tmp_path / "empty"
    d.mkdir()
    (d / "plan.json").write_text(json.dumps(obj))
    out = tmp_path / "o"
    assert main(["loop", "--plan", str(d), "--obstacles", str(scene_files / "labels.nii.gz"), "--out", str(out)]) == 3
    assert not out.exists()


def test_report_on_a_loop_folder(loop_dir):
    assert main(["report", str(loop_dir)]) == 0
    html = (loop_dir / "report.html").read_text()
    assert "closed-loop" in html and "replan" in html
    (loop_dir / "report.html").unlink()


@pytest.mark.parametrize("strategy", ["open", "feedback-no-roll", "feedback-geometric"])
def test_every_strategy_replays_from_its_log_and_reproduces_its_estimate(strategy, plan_dir, scene_files, tmp_path):
    out = tmp_path / strategy
    assert main(["loop", "--plan", str(plan_dir), "--obstacles", str(scene_files / "labels.nii.gz"),
                 "--strategy", strategy, "--mismatch", "severe", "--seed", "2", "--rate", "20", "--out", str(out)]) == 0
    log = read_insertion_log(out / "log.csv", 4)
    params = read_params(out / "params.toml")
    cmds = replay(log, read_plan_json(plan_dir / "plan.json"), params, get_strategy(strategy), 20.0, 2)
    rec = read_numeric_csv(out / "commands.csv")
    assert np.allclose(np.array([c.lengths for c in cmds]), np.stack([rec[f"l{i}"] for i in range(1, 5)], axis=1),
                       rtol=0, atol=1e-8)
    est = tmp_path / "est.csv"
    assert main(["estimate", "--params", str(out / "params.toml"), "--log", str(out / "log.csv"),
                 "--out", str(est)]) == 0
    assert est.read_text() == (out / "est.csv").read_text()
    assert np.allclose(np.diff(log.t), 0.05)


def test_no_scene_is_bad_input(plan_dir, tmp_path, capsys):
    out = tmp_path / "o"
    assert main(["loop", "--plan", str(plan_dir), "--out", str(out)]) == 2
    assert "--scene" in capsys.readouterr().err and not out.exists()


def test_em_faults_in_the_loop_are_in_the_log_and_still_reproduce(plan_dir, scene_files, tmp_path):
    out = tmp_path / "faults"
    assert main(["loop", "--plan", str(plan_dir), "--obstacles", str(scene_files / "labels.nii.gz"),
                 "--strategy", "feedback", "--seed", "3", "--dropouts", "0.1", "--outliers", "0.05",
                 "--out", str(out)]) == 0
    log = read_insertion_log(out / "log.csv", 4)
    assert log.valid[0].all() and 0.03 < 1 - log.valid.mean() < 0.2  # dropouts recorded as empty cells
    params = read_params(out / "params.toml")
    assert params.simulation["faults"]["dropout_fraction"] == 0.1
    est = tmp_path / "est.csv"
    assert main(["estimate", "--params", str(out / "params.toml"), "--log", str(out / "log.csv"),
                 "--out", str(est)]) == 0
    assert est.read_text() == (out / "est.csv").read_text()
    cmds = replay(log, read_plan_json(plan_dir / "plan.json"), params, get_strategy("feedback"), 10.0, 3)
    rec = read_numeric_csv(out / "commands.csv")
    assert np.allclose(np.array([c.lengths for c in cmds]), np.stack([rec[f"l{i}"] for i in range(1, 5)], axis=1),
                       rtol=0, atol=1e-8)


@pytest.mark.parametrize("extra", [["--dropouts", "1.0"], ["--outliers", "-0.1"], ["--dropouts", "x"]])
def test_bad_fault_fractions_are_bad_input(extra, plan_dir, scene_files, tmp_path, capsys):
    out = tmp_path / "bad"
    code = main(["loop", "--plan", str(plan_dir), "--obstacles", str(scene_files / "labels.nii.gz"),
                 "--out", str(out)] + extra)
    err = capsys.readouterr().err
    assert code == 2 and ("--dropouts" in err or "--outliers" in err) and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_fault_stream_rates_and_first_row():
    from needlenav.estimation.faults import FaultStream

    rng = np.random.default_rng(0)
    fs = FaultStream(dropout_fraction=0.2, outlier_fraction=0.1, dropout_span=5, outlier_mm=5.0)
    clean = np.zeros((4, 3))
    rows = np.array([fs.apply(clean, rng) for _ in range(20000)])
    assert np.isfinite(rows[0]).all()
    missing = np.isnan(rows).any(axis=2)
    assert abs(missing.mean() - 0.2) < 0.02
    moved = ~missing & (np.linalg.norm(np.nan_to_num(rows), axis=2) > 0)
    assert abs(moved.sum() / (~missing).sum() - 0.1) < 0.01
    assert np.allclose(np.linalg.norm(rows[moved], axis=1), 5.0)
    quiet = FaultStream()
    assert not quiet.active and np.array_equal(quiet.apply(np.ones((4, 3)), rng), np.ones((4, 3)))
