"""`needlenav bench replan`: poses on a pre-operative path, both planners, the three output files."""

import csv
import json

import numpy as np

from needlenav.bench.replan import ReplanConfig, poses_on_path, run_replan_bench
from needlenav.cli import main
from needlenav.planning.from_pose import tip_problem
from needlenav.planning.problem import NeedleSpec
from needlenav.scene import Scene
from needlenav.scene.volume import Volume


def small_scene():
    n = 48
    ijk = np.indices((n, n, n)).transpose(1, 2, 3, 0)
    data = (np.linalg.norm(ijk - (24, 34, 24), axis=-1) <= 4).astype(np.uint8)
    return Scene.from_volumes(Volume(data, np.eye(4)), labels={"1": "ball"})


def test_poses_are_displaced_and_turned_within_the_ranges_and_free():
    scene = small_scene()
    path = np.linspace([5.0, 24, 24], [43.0, 24, 24], 200)
    cfg = ReplanConfig(per_depth=4)
    poses = poses_on_path(scene, "q", path, [43.0, 24, 24], cfg, np.random.default_rng(1), NeedleSpec())
    assert len(poses) == 8
    for p in poses:
        base = np.array([5.0 + p.depth_pct / 100 * 38, 24, 24])
        assert 0.5 <= np.linalg.norm(p.tip - base) <= 2.0 + 1e-9
        assert 2.0 - 1e-9 <= np.degrees(np.arccos(p.heading @ [1.0, 0, 0])) <= 8.0 + 1e-9
        assert tip_problem(scene, p.tip, NeedleSpec()) is None


def test_bench_replan_writes_results_summary_and_report(tmp_path):
    scene = small_scene()
    queries = [{"name": "q", "entry": [5.0, 24.0, 24.0], "entry_radius_mm": 10.0, "target": [43.0, 26.0, 24.0]}]
    summary = run_replan_bench(tmp_path / "b", scene=scene, queries=queries, per_depth=1, vana_budget_s=0.5)
    rows = list(csv.DictReader(open(tmp_path / "b" / "results.csv")))
    assert {r["method"] for r in rows} <= {"ksv", "ompl-vana"} and len([r for r in rows if r["method"] == "ksv"]) == 2
    ksv = [r for r in rows if r["method"] == "ksv"]
    # every pose is solved, or its target is certified unreachable from it (seed 0: one of each)
    assert all(r["success"] == "True" or r["failure_kind"] == "unreachable" for r in ksv)
    assert summary["ksv"]["success_rate"] == sum(r["success"] == "True" for r in ksv) / 2 > 0
    assert summary["ksv"]["failures"]["unreachable"] == sum(r["success"] != "True" for r in ksv)
    assert json.loads((tmp_path / "b" / "summary.json").read_text())["ksv"]["poses"] == 2
    assert "| ksv | 2 |" in (tmp_path / "b" / "report.md").read_text()


def test_bench_replan_refuses_a_file_as_out(tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["bench", "replan", "--out", str(f)]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
