"""Baselines behind the planner interface: cardinal spline, A*, ellipsoidal RRT* (RG-RRT: test_rg_rrt.py)."""

import numpy as np
import pytest
from _planning_scenes import box_scene

from needlenav.errors import BadInputError, NoFeasiblePathError
from needlenav.geometry.cardinal_spline import CardinalSpline
from needlenav.planning.planners.astar import AStarPlanner
from needlenav.planning.planners.ellipsoidal import EllipsoidalPlanner, GrowingEllipsoid
from needlenav.planning.problem import NeedleSpec, PlanningProblem
from needlenav.planning.registry import get_planner
from needlenav.planning.rrt_star import TreeEvent
from needlenav.planning.validity import FreeSpace
from needlenav.planning.verify import verify_path


def problem(scene, entry=(-20.0, 0.3, 0.2), target=(18.0, 0.0, 0.0)):
    return PlanningProblem(scene, np.array(entry, float), np.array(target, float), NeedleSpec())


# ---------------------------------------------------------------- cardinal spline


def test_cardinal_spline_passes_through_vertices_with_continuous_tangent():
    v = np.array([[0, 0, 0], [10, 2, 0], [20, 3, 1], [35, 0, 0.0]])
    spline = CardinalSpline.through(v)
    pts, kappa = spline.evaluate(0.25)
    for p in v:
        assert np.min(np.linalg.norm(pts - p, axis=1)) < 1e-9
    assert np.allclose(pts[0], v[0]) and np.allclose(pts[-1], v[-1])
    step = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    assert step.max() <= 0.5
    # C1: the direction changes smoothly through an interior vertex
    i = int(np.argmin(np.linalg.norm(pts - v[1], axis=1)))
    before, after = pts[i] - pts[i - 1], pts[i + 1] - pts[i]
    cos = before @ after / np.linalg.norm(before) / np.linalg.norm(after)
    assert cos > 0.999
    assert len(kappa) == len(pts) and np.all(kappa >= 0)


def test_cardinal_spline_of_collinear_points_is_straight_and_curvature_of_arc_is_close():
    pts, kappa = CardinalSpline.through(np.array([[0, 0, 0], [5, 0, 0], [20, 0, 0.0]])).evaluate()
    assert kappa.max() < 1e-9
    th = np.linspace(0, 0.8, 9)
    arc = np.c_[50 * np.cos(th), 50 * np.sin(th), 0 * th]
    _, kappa = CardinalSpline.through(arc).evaluate()
    interior = kappa[len(kappa) // 4: 3 * len(kappa) // 4]
    assert np.allclose(interior, 1 / 50, rtol=0.05)


@pytest.mark.parametrize("vertices, tension", [([[0, 0, 0]], 0.0), ([[0, 0, 0], [0, 0, 0]], 0.0),
                                                ([[0, 0, 0], [1, 0, 0]], 1.0), ([[0, 0], [1, 0]], 0.0)])
def test_cardinal_spline_refuses_bad_input(vertices, tension):
    with pytest.raises(BadInputError):
        CardinalSpline.through(np.array(vertices, float), tension)


# ---------------------------------------------------------------- A*


def wall_with_hole(w):
    """A wall at x = 0 with a hole of radius 6 mm centred at (0, 8, 0)."""
    return (np.abs(w[:, 0]) < 1.5) & (np.linalg.norm(w[:, 1:] - [8, 0], axis=1) > 6)


def test_astar_goes_through_the_hole_with_the_margin_and_engines_agree():
    scene = box_scene(obstacle=wall_with_hole)
    pb = problem(scene)
    res = AStarPlanner(engine="numba").plan(pb)
    assert res.info["margin_mm"] == pytest.approx(pb.needle.radius_mm)
    assert verify_path(pb, res.points, check_curvature=False).ok
    crossing = res.points[np.argmin(np.abs(res.points[:, 0]))]
    assert np.linalg.norm(crossing[1:] - [8, 0]) < 6
    nodes_sc = scene.surface_clearance(res.points, pb.needle.radius_mm)
    assert nodes_sc.min() >= 0
    ref = AStarPlanner(engine="scipy").plan(pb)
    assert ref.info["lattice_length_mm"] == pytest.approx(res.info["lattice_length_mm"], rel=1e-9)
    straight = np.linalg.norm(pb.target - pb.entry)
    assert res.info["lattice_length_mm"] > straight
    assert get_planner("astar").curvature_bounded is False


def test_astar_falls_back_to_zero_margin_and_fails_when_walled_off():
    narrow = box_scene(obstacle=lambda w: (np.abs(w[:, 0]) < 1.5) & (np.linalg.norm(w[:, 1:] - [8, 0], axis=1) > 2.2))
    res = AStarPlanner().plan(problem(narrow))
    assert res.info["margin_mm"] == 0.0
    closed = box_scene(obstacle=lambda w: np.abs(w[:, 0]) < 1.5)
    with pytest.raises(NoFeasiblePathError):
        AStarPlanner().plan(problem(closed))


# ---------------------------------------------------------------- ellipsoidal


def test_growing_ellipsoid_thresholds_and_growth_stop_at_the_target():
    scene = box_scene()
    pb = problem(scene)
    stream = GrowingEllipsoid(pb, FreeSpace(pb), semi_minor_mm=10.0, factor=1.5)
    assert stream.threshold() == pytest.approx(7.5)
    for it in range(8):
        stream.notify(TreeEvent(it, it + 2, True, False))
    assert stream.reshapes == 1 and stream.region.semi_minor_mm == pytest.approx(15.0)
    assert stream.threshold() == pytest.approx(15.0)
    for it in range(40):
        stream.notify(TreeEvent(it, it + 10, True, True))  # TP reached: no more growth
    assert stream.reshapes == 1
    for it in range(14):
        stream.notify(TreeEvent(it, it + 10, it % 2 == 0, False))  # only added vertices count
    assert stream.reshapes == 1


def test_ellipsoidal_plans_a_verified_smooth_path_reproducibly():
    scene = box_scene(obstacle=lambda w: np.linalg.norm(w - [0, 9, 0], axis=1) < 3)
    pb = problem(scene)
    a = EllipsoidalPlanner().plan(pb, 1)
    assert verify_path(pb, a.points).ok
    assert a.info["raw_paths"] >= 1 and "raw_paths" in a.timing_s
    b = EllipsoidalPlanner().plan(pb, 1)
    assert np.array_equal(a.points, b.points)


def test_ellipsoidal_reports_when_no_spline_is_feasible():
    # an obstacle on the axis: the raw paths hug it and their cardinal splines bend too much or collide
    scene = box_scene(obstacle=lambda w: np.linalg.norm(w - [0, 0, 0], axis=1) < 7)
    with pytest.raises(NoFeasiblePathError, match="ellipsoidal"):
        EllipsoidalPlanner(max_samples=300).plan(problem(scene), 0)
