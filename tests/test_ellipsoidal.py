"""The ellipsoidal baseline (Favaro 2018b as the thesis describes it): spline repair,
uncertainty margin, verified output, determinism and reported failure reasons."""

import numpy as np
import pytest
from _planning_scenes import box_scene

from needlenav.errors import NoFeasiblePathError
from needlenav.geometry.cardinal_spline import CardinalSpline
from needlenav.planning.planners.ellipsoidal import STAGES, EllipsoidalPlanner, uncertainty_margin
from needlenav.planning.problem import NeedleSpec, PlanningProblem
from needlenav.planning.validity import FreeSpace
from needlenav.planning.verify import path_curvature, verify_path


def problem(scene, entry=(-19.0, 0.0, 0.0), target=(19.0, 0.0, 0.0), kmax=0.014):
    return PlanningProblem(scene, np.array(entry, float), np.array(target, float), NeedleSpec(kmax_per_mm=kmax))


# ---------------------------------------------------------------- cardinal spline at parameters


def test_cardinal_spline_point_and_curvature_at_parameters_match_its_sampling():
    v = np.array([[0, 0, 0], [10, 3, 0], [20, 0, 1], [35, 5, 2.0]])
    c = CardinalSpline.through(v, 0.2)
    assert np.allclose(c.point(c.knots), v)
    u = c.arc_length_parameters(0.1)
    pts = c.point(u)
    gaps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    assert u[0] == 0.0 and u[-1] == c.knots[-1] and gaps.max() <= 0.1 * 1.01
    _, kappa = c.evaluate(0.05)
    # at the interior knots curvature() is the larger one-sided value, as evaluate() reports
    k_knots = c.curvature(c.knots[1:-1])
    one_sided = [max(c.curvature(np.array([k - 1e-9]))[0], c.curvature(np.array([k + 1e-9]))[0])
                 for k in c.knots[1:-1]]
    assert np.allclose(k_knots, one_sided, rtol=1e-5)
    assert kappa.max() == pytest.approx(max(c.curvature(u).max(), k_knots.max()), rel=0.05)
    # the verifier's curvature of the spline is its true curvature
    assert np.allclose(path_curvature(pts, c), c.curvature(c.arc_length_parameters(0.1)))


def test_cardinal_spline_written_as_nurbs_is_the_same_curve():
    from needlenav.geometry.nurbs import NurbsCurve

    v = np.array([[0, 0, 0], [10, 3, 0], [20, 0, 1], [35, 5, 2.0], [40, 9, 1.0]])
    c = CardinalSpline.through(v, 0.25)
    n = NurbsCurve.from_dict(c.to_dict())
    assert np.allclose(c.to_nurbs().control_points, n.control_points)
    u = np.linspace(0.0, c.knots[-1], 301)
    assert np.allclose(n.evaluate(u / c.knots[-1]), c.point(u), atol=1e-9)
    inside = ~np.isin(u, c.knots)
    assert np.allclose(n.curvature(u[inside] / c.knots[-1]), c.curvature(u[inside]), rtol=1e-6)


# ---------------------------------------------------------------- uncertainty margin


def test_uncertainty_margin_grows_linearly_with_insertion_depth_and_tapers_into_the_target():
    x = np.linspace(-19.0, 19.0, 381)
    line = np.c_[x, np.zeros_like(x), np.zeros_like(x)]
    d = uncertainty_margin(line, line[-1], rate=0.01, taper_slope=0.2)
    s = x - x[0]
    deep = s < 0.95 * s[-1]
    assert np.allclose(d[deep], 0.01 * s[deep])  # 0.01 mm per mm of insertion
    assert np.all(np.diff(d[deep]) > 0) and d[0] == 0.0 and d[-1] == 0.0
    assert d.max() == pytest.approx(0.01 * 38.0 * 0.2 / 0.21, rel=0.02)  # where the two lines cross
    pb = problem(box_scene())
    assert np.allclose(EllipsoidalPlanner().required_clearance(pb, line), d)


def test_the_margin_rejects_a_spline_that_clears_the_obstacle_only_near_the_entry():
    # the line runs through a row of voxel centres 2 mm above a slab of obstacle centres:
    # surface clearance 0.75 mm all along it (trilinear; exact between 0.75 and 0.81)
    scene = box_scene(obstacle=lambda w: w[:, 1] < -1.0)
    pb = problem(scene, entry=(-19.0, 0.5, 0.5), target=(19.0, 0.5, 0.5))
    line = CardinalSpline.through(np.array([pb.entry, pb.target]))
    sc = scene.surface_clearance(line.point(np.linspace(0, 38, 77)), pb.needle.radius_mm)
    assert sc.min() >= 0.75 - 1e-6 and sc.max() <= 0.82
    free = FreeSpace(pb)
    # largest requirement: rate * 38 * 0.2 / 0.21 mm, where the growth meets the taper
    assert EllipsoidalPlanner(uncertainty_rate=0.015).check(pb, free, line).status == "ok"  # 0.54 mm
    deep = EllipsoidalPlanner(uncertainty_rate=0.03).check(pb, free, line)  # 1.09 mm at depth
    assert deep.status == "clearance" and list(deep.bad_spans) == [0]
    assert EllipsoidalPlanner(uncertainty_rate=0.0).check(pb, free, line).status == "ok"


# ---------------------------------------------------------------- repair


def _corner_problem():
    # a small obstacle on the chord; a raw path with a sharp corner 8 mm above it
    scene = box_scene(obstacle=lambda w: np.linalg.norm(w, axis=1) < 2.0)
    pb = problem(scene, kmax=0.03)
    raw = np.array([pb.entry, [0.0, 8.0, 0.0], pb.target])
    return pb, raw


def test_repair_brings_a_sharp_corner_under_k_max_where_catmull_rom_exceeds_it():
    pb, raw = _corner_problem()
    planner = EllipsoidalPlanner()
    plain = CardinalSpline.through(raw, 0.0)
    assert plain.evaluate(0.25)[1].max() > pb.needle.kmax_per_mm  # the plain pass fails
    assert planner.check(pb, FreeSpace(pb), plain).status == "curvature"
    pts, spline, stage, cost, tally = planner.smooth(pb, [raw])
    assert stage == "fairing"  # the chord is blocked: neither tension nor shortcutting helps
    assert tally["catmull-rom"]["curvature"] == 1 and tally["tension"]["curvature"] == 2
    assert tally["shortcut"]["ok"] == 0 and tally["fairing"]["ok"] == 1
    k = spline.curvature(spline.arc_length_parameters(0.1))
    assert k.max() <= pb.needle.kmax_per_mm
    assert verify_path(pb, pts, spline).ok and verify_path(pb, pts).ok
    assert np.isfinite(cost)


def test_shortcut_drops_vertices_only_where_the_straight_edge_is_free():
    pb, raw = _corner_problem()
    search = FreeSpace(pb, 1.0, 0.2)
    zigzag = np.array([pb.entry, [-10, 8, 0], [0, 8, 0], [10, 8, 0], pb.target])
    short = EllipsoidalPlanner.shortcut(zigzag, search, 0.5)
    assert len(short) < len(zigzag) and np.array_equal(short[[0, -1]], zigzag[[0, -1]])
    assert search.edges_free(short[:-1], short[1:], 0.5).all()
    free_pb = problem(box_scene())
    assert len(EllipsoidalPlanner.shortcut(zigzag, FreeSpace(free_pb, 1.0, 0.2), 0.5)) == 2


def test_subdivision_inserts_midpoints_up_to_the_edge_limit():
    V = np.array([[0, 0, 0], [25.0, 0, 0], [30, 0, 0]])
    S = EllipsoidalPlanner(fair_edge_mm=10.0).subdivide(V)
    assert np.linalg.norm(np.diff(S, axis=0), axis=1).max() <= 10.0
    assert all(np.isclose(S, p).all(axis=1).any() for p in V)
    assert np.allclose(S[[0, -1]], V[[0, -1]])


# ---------------------------------------------------------------- the planner


def test_every_returned_path_verifies_and_is_reproducible_per_seed():
    scene = box_scene(obstacle=lambda w: np.linalg.norm(w - [0, 4, 0], axis=1) < 2.5)
    pb = problem(scene)
    for seed in (0, 1, 2):
        a = EllipsoidalPlanner().plan(pb, seed)
        assert verify_path(pb, a.points, a.curve).ok and verify_path(pb, a.points).ok
        assert np.allclose(a.points[0], pb.entry) and np.allclose(a.points[-1], pb.target)
        assert np.linalg.norm(np.diff(a.points, axis=0), axis=1).max() <= 0.5
        assert a.info["repair"] in STAGES and a.info["repair"] in a.info["repair_tally"]
        assert a.info["spline_k_max_per_mm"] <= pb.needle.kmax_per_mm
        b = EllipsoidalPlanner().plan(pb, seed)
        assert np.array_equal(a.points, b.points) and a.info == b.info


def test_failure_reasons_name_every_stage_and_count_curvature_and_clearance():
    # an obstacle on the axis: the raw paths hug it and no cardinal spline is feasible
    scene = box_scene(obstacle=lambda w: np.linalg.norm(w, axis=1) < 7)
    with pytest.raises(NoFeasiblePathError) as err:
        EllipsoidalPlanner(max_samples=300).plan(problem(scene), 0)
    msg = str(err.value)
    assert msg.startswith("ellipsoidal: none of the")
    for stage in STAGES:
        assert f"{stage}: " in msg
    counts = [int(v) for v in __import__("re").findall(r"(\d+) over k_max", msg)]
    assert len(counts) == len(STAGES) and sum(counts) > 0
