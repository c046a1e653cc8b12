"""Planning from a pose (CONTRACTS §3 "Planning from a pose"): reachability, planner, CLI, bad input."""

from __future__ import annotations

import json
import math

import nibabel as nib
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from needlenav.cli import main
from needlenav.errors import BadInputError
from needlenav.geometry.polyline import cumulative_length, densify, menger_curvature
from needlenav.io.plan_json import read_plan_json
from needlenav.planning.eop import optimise_raw_path_all
from needlenav.planning.from_pose import plan_from_pose, solve_pose
from needlenav.planning.pose_arcs import arc_to, arcs_nurbs, sample_arcs
from needlenav.planning.pose_planner import PoseParams, PosePlanner, _Context, heading_error_deg
from needlenav.planning.problem import NeedleSpec, PlanningProblem
from needlenav.planning.reachability import BEHIND, BEYOND, REACHABLE, TORUS, PoseReach, single_arc_curvature
from needlenav.scene import Scene
from needlenav.scene.volume import Volume

K = 0.014
R = 1 / K
NEEDLE = NeedleSpec(kmax_per_mm=K, diameter_mm=2.5)


# ------------------------------------------------------------------ the test's own verifier


def independent_check(scene: Scene, points, tip, heading, target, needle=NEEDLE) -> None:
    """Start at the tip, leave along the heading, end at the target, Menger curvature <= k_max,
    brute-force exact clearance (every obstacle voxel centre) >= 0 every 0.1 mm."""
    pts = np.asarray(points, float)
    assert np.linalg.norm(pts[0] - tip) <= 0.01
    assert np.linalg.norm(pts[-1] - target) <= 1e-6
    s = cumulative_length(pts)
    at1 = np.array([np.interp(1.0, s, pts[:, a]) for a in range(3)])
    chord = at1 - pts[0]
    h = np.asarray(heading, float) / np.linalg.norm(heading)
    assert math.degrees(math.acos(np.clip(chord @ h / np.linalg.norm(chord), -1, 1))) <= 0.5
    assert menger_curvature(pts).max() <= needle.kmax_per_mm * (1 + 1e-6)
    centres = scene.obstacles.voxel_to_world(np.argwhere(np.asarray(scene.obstacles.data) != 0))
    dist, _ = cKDTree(centres).query(densify(pts, 0.1))
    assert dist.min() - needle.radius_mm >= -1e-9


def ball_scene(n=48, balls=((24, 24, 24, 5),), vox=1.0, labels=None) -> Scene:
    ijk = np.indices((n, n, n)).transpose(1, 2, 3, 0).astype(float)
    data = np.zeros((n, n, n), np.uint8)
    for i, (x, y, z, r) in enumerate(balls):
        data[np.linalg.norm(ijk - (x, y, z), axis=-1) <= r] = i + 1
    aff = np.diag([vox, vox, vox, 1.0])
    return Scene.from_volumes(Volume(data, aff), labels=labels or {"1": "ball"})


# ------------------------------------------------------------------ reachability


def test_single_arc_curvature_is_two_perp_over_distance_squared():
    tip, h = np.zeros(3), np.array([1.0, 0, 0])
    q = np.array([30.0, 10.0, 0.0])
    assert single_arc_curvature(tip, h, q[None])[0] == pytest.approx(2 * 10 / (30**2 + 10**2))
    k, n, L, x = arc_to(tip, h, q)
    pts = sample_arcs([(tip, h, n, float(k), float(L))], 0.25)
    assert np.allclose(pts[-1], q) and np.allclose(menger_curvature(pts), k)


def test_zones_behind_torus_beyond_and_reachable():
    reach = PoseReach.build([0, 0, 0], [2, 0, 0], K)
    pts = np.array([[-1.0, 5, 0],             # behind
                    [10.0, 20, 0],            # inside the horn torus (k_arc = 40/500 > K)
                    [10.0, R + math.sqrt(R * R - 100) + 5, 0],  # beside, beyond the circles
                    [50.0, 5, 0], [R + 1, 300, 0], [0.0, 0, 0]])
    assert list(reach.classify(pts)) == [BEHIND, TORUS, BEYOND, REACHABLE, REACHABLE, REACHABLE]
    assert "dead zone" in reach.certificate(pts[1]) and "behind" in reach.certificate(pts[0])
    assert reach.certificate(pts[3]) is None


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(0, 1), st.floats(0, 2 * np.pi)), min_size=1, max_size=8),
       st.floats(2.0, 40.0))
def test_curvature_bounded_curves_that_turn_at_most_90_deg_stay_in_the_reachable_set(pieces, step):
    """The theorem of reachability.py: integrate piecewise-constant curvature vectors (|k| <= K)."""
    p, t = np.zeros(3), np.array([0.0, 0, 1])
    reach = PoseReach.build(p, t, K)
    pts = [p]
    for frac, ang in pieces:
        a = np.cross(t, [1.0, 0, 0]) if abs(t[0]) < 0.9 else np.cross(t, [0, 1.0, 0])
        a /= np.linalg.norm(a)
        b = np.cross(t, a)
        n = math.cos(ang) * a + math.sin(ang) * b
        k = frac * K
        for _ in range(int(step)):
            q, t_new = arc_to_step(p, t, n, k, 1.0)
            if t_new @ reach.heading < 0:  # the assumption: never more than 90 deg from h
                break
            p, t = q, t_new
            n = n - (n @ t) * t
            n /= np.linalg.norm(n)
            pts.append(p)
    assert np.all(reach.classify(np.array(pts), tol_mm=1e-6) == REACHABLE)


def arc_to_step(p, t, n, k, s):
    from needlenav.planning.pose_arcs import arc_point

    q, tt = arc_point(p, t, n, k, s)
    return q, tt / np.linalg.norm(tt)


# ------------------------------------------------------------------ the planner (API)


OFF_LINE = ((24, 34, 24, 4),)  # a ball beside the way from x = 5 to x = 43 along y ~ 24


def test_pose_plan_starts_at_the_tip_and_leaves_along_the_heading():
    scene = ball_scene(balls=OFF_LINE)
    tip, target = np.array([5.0, 22.0, 24.0]), np.array([42.0, 27.0, 24.0])
    heading = np.array([1.0, 0.05, 0.0])
    plan = plan_from_pose(scene, tip, heading, target, NEEDLE)
    assert plan.feasible
    c = plan.best
    independent_check(scene, c.points, tip, heading, target)
    assert np.array_equal(c.points[0], tip)
    assert plan.query["entry_radius_mm"] == 0 and np.allclose(plan.query["heading"], heading / np.linalg.norm(heading))
    assert 0 <= plan.timing_s["first_verified"] <= plan.timing_s["total"]


def test_without_a_budget_the_plan_is_a_function_of_the_seed():
    scene = ball_scene(balls=OFF_LINE)
    args = (scene, [5.0, 24.0, 24.0], [1.0, 0.0, 0.02], [42.0, 24.5, 24.0], NEEDLE)
    a, b = plan_from_pose(*args), plan_from_pose(*args)
    assert a.feasible and np.array_equal(a.best.points, b.best.points)


def test_a_target_in_the_dead_zone_is_refused_with_that_reason_first():
    scene = ball_scene(balls=((40, 40, 40, 2),))
    res = solve_pose(scene, [10.0, 10.0, 10.0], [1.0, 0, 0], [20.0, 25.0, 10.0], NEEDLE)
    assert not res.plan.feasible and res.info["failure_kind"] == "unreachable"
    assert res.plan.failures[0].reason.startswith("unreachable from this pose: the target lies in the dead zone")


def test_the_api_returns_a_failure_for_a_tip_without_clearance():
    scene = ball_scene()
    plan = plan_from_pose(scene, [24.0, 24.0, 24.0], [1, 0, 0], [42.0, 24.0, 24.0], NEEDLE)
    assert not plan.feasible
    assert "'ball' (label 1)" in plan.failures[0].reason and "surface clearance" in plan.failures[0].reason


def test_a_free_single_arc_is_found_and_two_arcs_when_the_arc_is_blocked():
    scene = ball_scene(n=64, balls=((30, 27, 24, 3),))
    tip, h = np.array([5.0, 24.0, 24.0]), np.array([1.0, 0, 0])
    free_arc = solve_pose(scene, tip, h, np.array([58.0, 18.0, 24.0]), NEEDLE)
    assert free_arc.info["single_arc_free"] and free_arc.plan.feasible
    # a target whose single arc passes by the ball too closely: found by the two-arc family
    target = np.array([58.0, 30.0, 24.0])
    k, n, L, _ = arc_to(tip, h, target)
    arc = sample_arcs([(tip, h, n, float(k), float(L))], 0.25)
    assert k < K and not scene.is_free(arc, NEEDLE.radius_mm).all()
    res = solve_pose(scene, tip, h, target, NEEDLE)
    assert res.plan.feasible and not res.info["single_arc_free"] and res.info["stage"].startswith("two arcs")
    independent_check(scene, res.plan.best.points, tip, h, target)


def test_the_tree_stage_roots_at_the_pose_and_its_eop_leaves_along_the_heading():
    scene = ball_scene(balls=OFF_LINE)
    tip, h, target = np.array([5.0, 24.0, 24.0]), np.array([1.0, 0.0, 0.0]), np.array([43.0, 24.0, 24.0])
    problem = PlanningProblem(scene, tip, target, NEEDLE)
    from needlenav.planning.pose_planner import PoseOutcome

    out = PoseOutcome()
    ctx = _Context(PoseParams(), problem, h, None, 0.0, out)
    assert ctx.tree(np.random.default_rng(0)) == ""
    path = out.paths[0]
    assert path.stage == "tree + EOP"
    independent_check(scene, path.points, tip, h, target)
    d = path.curve.derivatives(np.array([0.0]))[1][0]
    assert np.degrees(np.arccos(d @ h / np.linalg.norm(d))) < 1e-6


def test_eop_with_a_heading_puts_p1_on_the_heading_line_and_default_is_unchanged():
    scene = ball_scene(balls=OFF_LINE)
    problem = PlanningProblem(scene, np.array([5.0, 24.0, 24.0]), np.array([43.0, 24.0, 24.0]), NEEDLE)
    raw = np.array([[5.0, 24, 24], [24, 22, 24], [43, 24, 24]])
    h = np.array([0.995, -0.1, 0.0])
    res = optimise_raw_path_all(problem, raw, 0, heading=h)
    P = res.curves[0].control_points
    e = (P[1] - P[0]) / np.linalg.norm(P[1] - P[0])
    assert np.allclose(e, h / np.linalg.norm(h))
    a, b = optimise_raw_path_all(problem, raw, 3), optimise_raw_path_all(problem, raw, 3, heading=None, deadline=None)
    assert all(np.array_equal(x.weights, y.weights) for x, y in zip(a.curves, b.curves))


def test_a_budget_stops_the_planner_and_a_path_found_is_still_verified():
    scene = ball_scene()
    res = solve_pose(scene, [5.0, 24.0, 24.0], [1.0, 0.0, 0.0], [43.0, 30.0, 24.0], NEEDLE, budget_s=1e-9)
    assert not res.plan.feasible and "budget" in res.plan.failures[0].reason
    with pytest.raises(BadInputError, match="budget"):
        plan_from_pose(scene, [5.0, 24.0, 24.0], [1.0, 0, 0], [43.0, 30.0, 24.0], NEEDLE, budget_s=0)


def test_planners_that_cannot_honour_a_heading_are_refused():
    scene = ball_scene()
    with pytest.raises(BadInputError, match="cannot honour a start heading"):
        plan_from_pose(scene, [5.0, 24.0, 24.0], [1, 0, 0], [43.0, 24.0, 24.0], NEEDLE, planner="astar")


def test_heading_error_measures_the_chord_over_the_first_millimetre():
    pts = np.array([[0.0, 0, 0], [0.5, 0, 0], [1.0, 0.01, 0], [2.0, 1.0, 0]])
    f = 0.5 / math.hypot(0.5, 0.01)  # the point 1 mm along lies on the second segment
    expected = math.degrees(math.atan2(0.01 * f, 0.5 + 0.5 * f))
    assert heading_error_deg(pts, [1.0, 0, 0]) == pytest.approx(expected, rel=1e-9)
    curve = arcs_nurbs([(np.zeros(3), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), 0.01, 30.0)])
    assert heading_error_deg(curve.resample(0.25), [1.0, 0, 0]) == pytest.approx(math.degrees(0.005), rel=1e-3)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 10**6))
def test_property_random_poses_in_random_scenes_verify_independently(seed):
    rng = np.random.default_rng(seed)
    n = 40
    balls = tuple((*rng.uniform(8, 32, 3), rng.uniform(2, 5)) for _ in range(int(rng.integers(1, 4))))
    scene = ball_scene(n=n, balls=balls)
    centres = scene.obstacles.voxel_to_world(np.argwhere(np.asarray(scene.obstacles.data) != 0))
    tree = cKDTree(centres)
    kmax = float(rng.choice([0.014, 0.03]))
    needle = NeedleSpec(kmax_per_mm=kmax, diameter_mm=2.0)
    for _ in range(50):
        tip, target = rng.uniform(3, n - 4, 3), rng.uniform(3, n - 4, 3)
        if min(tree.query(tip)[0], tree.query(target)[0]) > needle.radius_mm + 1.0 and np.linalg.norm(tip - target) > 8:
            break
    else:
        return
    heading = (target - tip) / np.linalg.norm(target - tip) + rng.normal(0, 0.2, 3)
    res = solve_pose(scene, tip, heading, target, needle, seed=seed)
    if res.plan.feasible:
        independent_check(scene, res.plan.best.points, tip, heading, target, needle)
        if res.plan.best.curve is not None:
            u = res.plan.best.curve.arc_length_parameters(0.1)
            assert res.plan.best.curve.curvature(u).max() <= kmax * (1 + 1e-9)
    else:
        assert res.info["failure_kind"] in ("unreachable", "not found")
        if res.info["failure_kind"] == "unreachable":
            assert PoseReach.build(tip, heading, kmax).certificate(target) is not None


# ------------------------------------------------------------------ the command line


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("pose_scene")
    n = 48
    ijk = np.indices((n, n, n)).transpose(1, 2, 3, 0)
    labels = (np.linalg.norm(ijk - (24, 34, 24), axis=-1) <= 4).astype(np.uint8)
    nib.save(nib.Nifti1Image(labels, np.eye(4)), str(d / "obstacles.nii.gz"))
    (d / "names.json").write_text(json.dumps({"1": "ventricles"}))
    return d


def run(files, out, *extra):
    return main(["plan", "--obstacles", str(files / "obstacles.nii.gz"), "--labels", str(files / "names.json"),
                 "--out", str(out), *extra])


def test_cli_plan_from_a_pose_writes_the_contract(files, tmp_path, capsys):
    out = tmp_path / "replan"
    assert run(files, out, "--tip", "6,22,24", "--heading", "2,0.1,0", "--target", "42,27,24",
               "--budget-ms", "5000") == 0
    obj = json.loads((out / "plan.json").read_text())
    q = obj["query"]
    assert q["entry"] == [6.0, 22.0, 24.0] and q["entry_radius_mm"] == 0.0 and q["planner"] == "ksv"
    assert np.isclose(np.linalg.norm(q["heading"]), 1.0) and np.allclose(q["heading"], np.array([2, 0.1, 0]) / np.hypot(2, 0.1))
    assert set(obj["timing_s"]) == {"total", "first_verified"}
    cand = obj["candidates"][0]
    assert cand["points"][0] == [6.0, 22.0, 24.0] and cand["points"][-1] == [42.0, 27.0, 24.0]
    plan = read_plan_json(out / "plan.json")
    scene = ball_scene(balls=OFF_LINE)
    independent_check(scene, plan.best.points, [6, 22, 24], [2, 0.1, 0], [42, 27, 24])
    assert "first verified path" in capsys.readouterr().out


def test_cli_an_unreachable_target_exits_3_with_the_reason(files, tmp_path, capsys):
    out = tmp_path / "dead"
    assert run(files, out, "--tip", "5,5,5", "--heading", "1,0,0", "--target", "12,20,5") == 3
    obj = json.loads((out / "plan.json").read_text())
    assert obj["candidates"] == [] and "dead zone" in obj["failures"][0]["reason"]


BAD = {
    "zero heading": (["--tip", "6,22,24", "--heading", "0,0,0", "--target", "42,27,24"], "non-zero"),
    "nan heading": (["--tip", "6,22,24", "--heading", "nan,0,1", "--target", "42,27,24"], "--heading"),
    "two-component heading": (["--tip", "6,22,24", "--heading", "1,0", "--target", "42,27,24"], "--heading"),
    "tip in an obstacle": (["--tip", "24,34,24", "--heading", "1,0,0", "--target", "42,27,24"],
                           "inside the obstacle 'ventricles' (label 1): surface clearance"),
    "tip near an obstacle": (["--tip", "24,34,29", "--heading", "1,0,0", "--target", "42,27,24"],
                             "'ventricles' (label 1): surface clearance"),
    "tip outside the workspace": (["--tip", "60,22,24", "--heading", "1,0,0", "--target", "42,27,24"],
                                  "outside the image volume"),
    "tip equals target": (["--tip", "42,27,24", "--heading", "1,0,0", "--target", "42,27,24"], "same point"),
    "tip with entry": (["--tip", "6,22,24", "--heading", "1,0,0", "--entry", "0,20,13", "--target", "42,27,24"],
                       "replace --entry"),
    "tip with entry radius": (["--tip", "6,22,24", "--heading", "1,0,0", "--entry-radius", "0",
                               "--target", "42,27,24"], "replace --entry-radius"),
    "heading without tip": (["--heading", "1,0,0", "--entry", "0,20,13", "--target", "42,27,24"], "go with --tip"),
    "tip without heading": (["--tip", "6,22,24", "--target", "42,27,24"], "needs --heading"),
    "budget zero": (["--tip", "6,22,24", "--heading", "1,0,0", "--target", "42,27,24", "--budget-ms", "0"],
                    "--budget-ms must be > 0"),
    "budget negative": (["--tip", "6,22,24", "--heading", "1,0,0", "--target", "42,27,24", "--budget-ms", "-5"],
                        "--budget-ms must be > 0"),
    "budget without tip": (["--entry", "0,20,13", "--target", "42,27,24", "--budget-ms", "50"], "go with --tip"),
    "planner without heading support": (["--tip", "6,22,24", "--heading", "1,0,0", "--target", "42,27,24",
                                         "--planner", "astar"], "cannot honour a start heading"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_cli_bad_pose_input_is_one_line_exit_2_nothing_written(files, tmp_path, capsys, case):
    argv, needle_text = BAD[case]
    out = tmp_path / "out"
    before = sorted(p.name for p in tmp_path.iterdir())
    assert run(files, out, *argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle_text in err[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_plan_json_refuses_a_heading_that_is_not_a_unit_vector(files, tmp_path):
    out = tmp_path / "p"
    assert run(files, out, "--tip", "6,22,24", "--heading", "1,0,0", "--target", "42,24,24") == 0
    obj = json.loads((out / "plan.json").read_text())
    obj["query"]["heading"] = [2.0, 0.0, 0.0]
    (out / "plan.json").write_text(json.dumps(obj))
    with pytest.raises(BadInputError, match="unit vector"):
        read_plan_json(out / "plan.json")


def test_ompl_vana_plans_from_the_pose_and_leaves_along_the_heading():
    pytest.importorskip("ompl")
    scene = ball_scene(balls=((24, 40, 40, 3),))
    tip, h, target = np.array([5.0, 20.0, 20.0]), np.array([1.0, 0.1, 0.0]), np.array([40.0, 24.0, 22.0])
    plan = plan_from_pose(scene, tip, h, target, NEEDLE, planner="ompl-vana", budget_s=3.0)
    assert plan.feasible, plan.failures
    independent_check(scene, plan.best.points, tip, h, target)


def test_pose_planner_is_registered_under_the_default_name():
    assert PosePlanner.name == "ksv"
