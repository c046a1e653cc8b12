"""The planning report: content, geometry in world RAS mm, self-containment, bad input."""

from __future__ import annotations

import json
import re
from pathlib import Path

import _report_data as D
import numpy as np
import pytest

from needlenav.cli import main
from needlenav.geometry import polyline
from needlenav.io.plan_json import read_plan_json
from needlenav.report import figures as F
from needlenav.report.planning_report import (
    best_path_profiles,
    load_plan_scene,
    planning_report_html,
    view3d_figure,
)
from needlenav.scene.loading import load_scene


@pytest.fixture(scope="module")
def scene_paths(tmp_path_factory):
    return D.make_scene(tmp_path_factory.mktemp("scene"))


@pytest.fixture(scope="module")
def scene(scene_paths):
    return load_scene(obstacles=scene_paths["obstacles"], brain=scene_paths["brain"])


@pytest.fixture()
def plan_dir(tmp_path, scene_paths, scene):
    D.make_plan(tmp_path / "plan", scene_paths,
                clearance=lambda p: scene.clearance.exact_clearance(polyline.densify(p, 0.1)))  # as CONTRACTS §3
    return tmp_path / "plan"


def _figures(page: str) -> list[dict]:
    """The figure specs the page hands to Plotly.newPlot."""
    match = re.search(r"const figures = (\[.*?\]);\nconst config", page, re.S)
    assert match, "figure payload not found"
    return json.loads(match.group(1).replace("<\\/", "</"))


def test_report_command_writes_report_html_beside_plan_json(plan_dir):
    assert main(["report", str(plan_dir)]) == 0
    page = (plan_dir / "report.html").read_text()
    assert page.startswith("<!DOCTYPE html>")
    ids = [f["id"] for f in _figures(page)]
    assert ids == ["view3d", "profiles", "slices"]
    # the candidate table lists every candidate, best first and highlighted
    plan = json.loads((plan_dir / "plan.json").read_text())
    assert page.count('<tr class="best">') == 1
    for i in range(len(plan["candidates"])):
        assert f"<td class=\"left\">#{i + 1}" in page
    assert "no raw path within the search volume" in page  # the failure's reason


def test_plan_json_file_itself_is_accepted(plan_dir):
    assert main(["report", str(plan_dir / "plan.json")]) == 0
    assert (plan_dir / "report.html").is_file()


def test_report_is_self_contained_no_external_resources(plan_dir):
    page = planning_report_html(plan_dir)
    from plotly.offline import get_plotlyjs

    bundle = get_plotlyjs().replace("</script>", "<\\/script>")
    assert bundle in page  # plotly's bundled JavaScript is inlined, whole
    ours = page.replace(bundle, "")  # links inside plotly's strings (its logo's href) load nothing
    # no element loads anything by URL: no script src, no stylesheet link, no image by http(s)
    assert not re.search(r"<script[^>]*\bsrc\s*=", ours, re.I)
    assert not re.search(r"<link\b", ours, re.I)
    assert not re.search(r"https?://", ours, re.I)
    assert not re.search(r"@import", ours, re.I)
    assert "window.needlenavReady = true" in page


def test_obstacle_meshes_are_in_world_ras_and_in_class_colours(plan_dir):
    plan = read_plan_json(plan_dir / "plan.json")
    scene, _ = load_plan_scene(plan, plan_dir / "plan.json")  # names from plan.json's scene.labels
    fig, colours = view3d_figure(plan, scene)
    meshes = {t.name: t for t in fig.data if t.type == "mesh3d"}
    vent = meshes["lateral ventricles (label 1)"]
    assert vent.color == "#2f6fde"  # thesis Fig. 3.6b: ventricles blue
    assert meshes["thalamus (label 2)"].color == "#f2c300"  # thalamus yellow
    xyz = np.stack([vent.x, vent.y, vent.z], axis=1)
    centre, radius = D.VENTRICLE
    # the grid is LPS-ordered: a mesh drawn in voxel order would sit at the mirrored place
    r = np.linalg.norm(xyz - centre, axis=1)
    assert np.all(np.abs(r - radius) < 1.6), (r.min(), r.max())
    brain = meshes["brain surface (workspace mask)"]
    rb = np.linalg.norm(np.stack([brain.x, brain.y, brain.z], axis=1), axis=1)
    assert np.all(np.abs(rb - D.BRAIN_RADIUS_MM) < 2.0)
    assert "entry area (r = 10 mm)" in meshes
    area = meshes["entry area (r = 10 mm)"]
    d = np.linalg.norm(np.stack([area.x, area.y, area.z], axis=1) - plan.query["entry"], axis=1)
    assert d.max() <= 10.0 + 0.5


def test_candidates_coloured_by_cost_best_highlighted_hover_has_metrics(plan_dir, scene):
    plan = read_plan_json(plan_dir / "plan.json")
    fig, _ = view3d_figure(plan, scene)
    paths = [t for t in fig.data if t.type == "scatter3d" and t.mode == "lines"]
    assert len(paths) == len(plan.candidates)
    best = [t for t in paths if t.line.color == F.BEST_COLOUR]
    assert len(best) == 1 and best[0].line.width > max(t.line.width for t in paths if t is not best[0])
    np.testing.assert_allclose(np.stack([best[0].x, best[0].y, best[0].z], axis=1),
                               plan.best.points)
    for rank, c in enumerate(plan.candidates, start=1):
        trace = next(t for t in paths if f"#{rank}</b>" in t.hovertemplate)
        assert f"{c.metrics['cost']:.4g}" in trace.hovertemplate
        assert f"{c.metrics['d_min_mm']:.2f}" in trace.hovertemplate
    others = {t.line.color for t in paths if t is not best[0]}
    assert len(others) == len(paths) - 1  # distinct costs -> distinct colours on the scale
    feasible = next(t for t in fig.data if t.name == "entry points (feasible)")
    np.testing.assert_allclose(np.asarray(feasible.marker.color), [c.metrics["cost"] for c in plan.candidates])
    failed = next(t for t in fig.data if t.name == "entry points (no feasible path)")
    assert len(failed.x) == len(plan.failures)


def test_clearance_profile_matches_the_scene_and_its_minimum_is_d_min(plan_dir, scene):
    plan = read_plan_json(plan_dir / "plan.json")
    prof = best_path_profiles(plan, scene)
    best = plan.best
    s = prof["s_clear"]
    assert np.all(np.diff(s) <= 0.1 + 1e-9) and abs(s[-1] - polyline.cumulative_length(best.points)[-1]) < 1e-9
    expected = scene.surface_clearance(polyline.densify(best.points, 0.1), D.DIAMETER / 2)  # exact (CONTRACTS §2)
    assert abs(float(np.min(prof["surface_clearance"])) - expected.min()) < 1e-6
    assert abs(float(np.min(prof["surface_clearance"])) - best.metrics["d_min_mm"]) < 1e-6


def test_curvature_profile_uses_the_nurbs_when_the_plan_has_one(tmp_path, scene_paths):
    D.make_plan(tmp_path / "p", scene_paths, n_candidates=1, failures=0)  # the only candidate has a curve
    plan = read_plan_json(tmp_path / "p" / "plan.json")
    scene, _ = load_plan_scene(plan, tmp_path / "p" / "plan.json")
    prof = best_path_profiles(plan, scene)
    assert "NURBS" in prof["curvature_source"]
    curve = plan.candidates[0].curve  # plan.json's curve object, read as a NurbsCurve
    assert abs(prof["curvature"].max() - curve.curvature(np.linspace(0, 1, 2001)).max()) < 1e-4
    assert abs(prof["s_curv"][-1] - curve.length()) < 0.05


@pytest.mark.parametrize("kappa", [0.0, 0.006, 0.012])
def test_discrete_curvature_of_a_circular_arc(kappa):
    pts = D.arc_points(np.array([0.0, 0.0, 30.0]), np.array([0.0, 0.0, -30.0]), kappa, np.array([1.0, 0, 0]))
    pts = np.round(pts, 4)  # as stored with 4 decimals
    s, k = polyline.windowed_curvature(pts)
    assert abs(s[-1] - polyline.cumulative_length(pts)[-1]) < 1e-9
    np.testing.assert_allclose(k, kappa, atol=0.0006)


def test_slices_put_the_anatomy_at_its_world_position_despite_the_lps_grid(scene):
    centre, radius = D.VENTRICLE
    sl = F.sample_slice(scene.obstacles, "axial", centre[2], order=0)
    h = int(round((centre[0] - sl.h0) / sl.spacing))
    v = int(round((centre[1] - sl.v0) / sl.spacing))
    assert sl.values[v, h] == 1
    hm = int(round((-centre[0] - sl.h0) / sl.spacing))  # mirrored in x: free
    assert sl.values[v, hm] == 0
    sag = F.sample_slice(scene.obstacles, "sagittal", centre[0], order=0)
    h = int(round((centre[1] - sag.h0) / sag.spacing))
    v = int(round((centre[2] - sag.v0) / sag.spacing))
    assert sag.values[v, h] == 1


def test_slice_figure_traces_the_best_path(plan_dir):
    page = planning_report_html(plan_dir)
    slices = next(f for f in _figures(page) if f["id"] == "slices")
    images = [t for t in slices["data"] if t["type"] == "image"]
    assert len(images) == 3 and all(t["source"].startswith("data:image/png;base64,") for t in images)
    solid = [t for t in slices["data"] if t.get("name", "").startswith("path within")]
    assert len(solid) == 3


def test_plan_without_feasible_path_still_gets_a_report(tmp_path, scene_paths):
    D.make_plan(tmp_path / "p", scene_paths, n_candidates=0, failures=3)
    assert main(["report", str(tmp_path / "p")]) == 0
    page = (tmp_path / "p" / "report.html").read_text()
    assert "No feasible path" in page
    assert [f["id"] for f in _figures(page)] == ["view3d", "slices"]


def test_relative_scene_paths_are_found_beside_the_plan(tmp_path, scene_paths, monkeypatch):
    folder = tmp_path / "work"
    D.make_scene(folder / "scene")
    plan = D.make_plan(folder / "plan", {"obstacles": Path("../scene/obstacles_label.nii.gz"),
                                         "brain": Path("../scene/brain_mask.nii.gz")})
    monkeypatch.chdir(tmp_path)  # not the plan's folder: found relative to the plan
    assert main(["report", str(plan.parent)]) == 0


def test_plan_json_reads_back_everything_the_writer_writes(plan_dir):
    from needlenav.io.plan_json import plan_to_dict

    written = json.loads((plan_dir / "plan.json").read_text())
    plan = read_plan_json(plan_dir / "plan.json")
    assert plan.best is plan.candidates[0]
    assert [type(c.curve).__name__ for c in plan.candidates].count("NurbsCurve") == 1
    assert json.loads(json.dumps(plan_to_dict(plan))) == {**written, "notes": []}


# ------------------------------------------------------------------------ bad input


def _assert_bad(capsys, target, folder, needle):
    assert main(["report", str(target)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and needle in err, err
    assert not (folder / "report.html").exists()
    assert not list(folder.glob(".report.html*"))


def test_folder_without_plan_json_is_bad_input(tmp_path, capsys):
    (tmp_path / "other.txt").write_text("x")
    _assert_bad(capsys, tmp_path, tmp_path, "no plan.json")


def test_missing_path_is_bad_input(tmp_path, capsys):
    _assert_bad(capsys, tmp_path / "nothing", tmp_path, "no such file")


def test_file_that_is_neither_is_bad_input(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("hello")
    _assert_bad(capsys, tmp_path / "notes.txt", tmp_path, "neither")
    (tmp_path / "other.json").write_text("{}")
    _assert_bad(capsys, tmp_path / "other.json", tmp_path, "neither")


def test_malformed_plan_json_is_bad_input(plan_dir, capsys):
    (plan_dir / "plan.json").write_text('{"version": 1, "query": ')
    _assert_bad(capsys, plan_dir, plan_dir, "malformed JSON at line 1")


def test_binary_plan_json_is_bad_input(plan_dir, capsys):
    (plan_dir / "plan.json").write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe\x00")
    _assert_bad(capsys, plan_dir, plan_dir, "plan.json")


@pytest.mark.parametrize("edit, needle", [
    (lambda p: p.pop("needle"), "missing key 'needle'"),
    (lambda p: p["query"].update(target=[1, 2]), "query.target"),
    (lambda p: p["candidates"][0].update(points=[[0, 0, 0]]), "candidates[0].points"),
    (lambda p: p["candidates"][1]["metrics"].pop("cost"), "candidates[1].metrics: missing key 'cost'"),
    (lambda p: p["candidates"][0]["metrics"].update(d_min_mm="wide"), "d_min_mm must be a finite number"),
    (lambda p: p.update(best=17), "'best' must index candidates"),
    (lambda p: p["scene"].update(source="/no/such/labels.nii.gz"), "does not exist"),
    (lambda p: p.update(candidates="none"), "'candidates' must be a list"),
    (lambda p: p.pop("version"), "missing key 'version'"),
    (lambda p: p["needle"].update(kmax_per_mm=0), "needle.kmax_per_mm must be a finite number > 0"),
    (lambda p: p.update(best=1), "'best' must index candidates"),
    (lambda p: p["candidates"][2]["entry"].__setitem__(0, "1"), "candidates[2].entry"),
    (lambda p: next(c for c in p["candidates"] if "curve" in c)["curve"].update(knots=[0, 1]), ".curve.knots"),
    (lambda p: next(c for c in p["candidates"] if "curve" in c)["curve"].update(
        knots=[0.0] * len(next(c for c in p["candidates"] if "curve" in c)["curve"]["knots"])), ".curve.knots"),
    (lambda p: p["failures"][0].pop("reason"), "failures[0]: missing key 'reason'"),
    (lambda p: p["scene"].update(labels=["ventricles"]), "scene.labels"),
])
def test_plan_json_with_a_wrong_field_is_bad_input(plan_dir, capsys, edit, needle):
    plan = json.loads((plan_dir / "plan.json").read_text())
    edit(plan)
    (plan_dir / "plan.json").write_text(json.dumps(plan))
    _assert_bad(capsys, plan_dir, plan_dir, needle)


def test_astar_plan_with_null_curvature_and_cost_reads_and_reports(plan_dir, capsys):
    """CONTRACTS §3: for astar, k_max_per_mm and cost are null (not judged)."""
    plan = json.loads((plan_dir / "plan.json").read_text())
    plan["query"]["planner"] = "astar"
    for c in plan["candidates"]:
        c.pop("curve", None)
        c["metrics"].update(k_max_per_mm=None, cost=None)
    (plan_dir / "plan.json").write_text(json.dumps(plan))
    back = read_plan_json(plan_dir / "plan.json")
    assert all(c.metrics["k_max_per_mm"] is None and c.metrics["cost"] is None for c in back.candidates)
    assert main(["report", str(plan_dir)]) == 0, capsys.readouterr().err
    assert (plan_dir / "report.html").exists()


def test_mni_plan_report_uses_the_t1_and_stays_small(tmp_path):
    """A plan on the built-in brain: the T1 under the slices, report.html well under 15 MB."""
    scene = load_scene(builtin="mni")
    target = np.array([-22.0, 10.0, -2.0])
    entry = np.array([-39.0, 21.0, 57.0])
    pts = entry + np.linspace(0, 1, 160)[:, None] * (target - entry)
    c = scene.clearance.clearance(pts) - 1.25
    length = float(np.linalg.norm(target - entry))
    plan = {"version": 1,
            "query": {"entry": entry.tolist(), "entry_radius_mm": 10.0, "target": target.tolist(),
                      "planner": "ksv", "seed": 0},
            "needle": {"kmax_per_mm": 0.014, "diameter_mm": 2.5},
            "scene": {"source": "mni", "brain": None, "labels": scene.labels, "voxel_size_mm": [1.0, 1.0, 1.0]},
            "candidates": [{"entry": entry.tolist(), "target": target.tolist(), "points": pts.tolist(),
                            "metrics": {"length_mm": length, "normalized_length_pct": 0.0, "d_min_mm": float(c.min()),
                                        "d_mean_mm": float(c.mean()), "k_max_per_mm": 0.0, "cost": 0.07},
                            "timing_s": {"total": 1.0}}],
            "failures": [], "best": 0, "timing_s": {"total": 1.0}}
    (tmp_path / "plan.json").write_text(json.dumps(plan))
    assert main(["report", str(tmp_path)]) == 0
    size = (tmp_path / "report.html").stat().st_size
    assert size < 15e6, size
    page = (tmp_path / "report.html").read_text()
    assert "Obstacles over the MNI152 T1" in page
    fig = next(f for f in _figures(page) if f["id"] == "view3d")
    names = {t.get("name") for t in fig["data"]}
    assert {"ventricles (label 1)", "thalamus (label 2)", "globus pallidus (label 3)",
            "sulcal CSF (vessel proxy) (label 4)"} <= names
