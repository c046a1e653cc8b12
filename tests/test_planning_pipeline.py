"""Entry area -> verified, ranked plan; verification; metrics; query checks."""

import json

import numpy as np
import pytest
from _planning_scenes import ball_scene, problem

from needlenav.errors import BadInputError
from needlenav.geometry.nurbs import NurbsCurve
from needlenav.geometry.polyline import densify, menger_curvature
from needlenav.io.plan_json import plan_to_dict, strip_timing
from needlenav.planning.metrics import path_metrics
from needlenav.planning.pipeline import plan_entry_area
from needlenav.planning.verify import verify_path

SCENE = ball_scene(40, balls=((20, 20, 20, 4),))
ENTRY, TARGET = (0.0, 20.0, 13.0), (36.0, 21.0, 15.0)


def straight(pb, spacing=0.25):
    n = int(np.ceil(np.linalg.norm(pb.target - pb.entry) / spacing)) + 1
    return pb.entry + np.linspace(0, 1, n)[:, None] * (pb.target - pb.entry)


@pytest.fixture(scope="module")
def small_plan():
    return plan_entry_area(SCENE, ENTRY, TARGET, entry_radius_mm=4, max_entries=3, seed=3, workers=1)


def test_every_candidate_is_verified_and_ranked_by_cost(small_plan):
    plan = small_plan
    assert plan.feasible and len(plan.candidates) + len(plan.failures) == 3
    costs = [c.metrics["cost"] for c in plan.candidates]
    assert costs == sorted(costs)
    for c in plan.candidates:
        pb = problem(SCENE, c.entry, c.target)
        assert verify_path(pb, c.points, c.curve).ok
        assert np.linalg.norm(np.diff(c.points, axis=0), axis=1).max() <= 0.5
        assert isinstance(c.curve, NurbsCurve)
        assert c.metrics["k_max_per_mm"] <= 0.014


def test_same_seed_same_plan_with_one_and_two_workers(small_plan):
    two = plan_entry_area(SCENE, ENTRY, TARGET, entry_radius_mm=4, max_entries=3, seed=3, workers=2)
    a = json.dumps(strip_timing(plan_to_dict(small_plan)), sort_keys=True)
    b = json.dumps(strip_timing(plan_to_dict(two)), sort_keys=True)
    assert a == b


def test_verification_rejects_collision_curvature_ends_and_spacing():
    pb = problem(SCENE, (0, 20, 20), (39, 20, 20))
    line = straight(pb)
    ok, why = verify_path(pb, line)
    assert not ok and "clearance" in why
    pb2 = problem(SCENE, ENTRY, TARGET)
    good = straight(pb2)
    assert verify_path(pb2, good).ok
    assert "start" in verify_path(pb2, good[1:]).reason
    assert "end" in verify_path(pb2, good[:-1]).reason
    assert "apart" in verify_path(pb2, np.concatenate([good[:-1:4], good[-1:]])).reason
    # a kink: two straight legs meeting at an angle
    mid = (pb2.entry + pb2.target) / 2 + np.array([0, 0, -4.0])
    legs = np.concatenate([pb2.entry + np.linspace(0, 1, 80)[:, None] * (mid - pb2.entry),
                           mid + np.linspace(0, 1, 80)[1:, None] * (pb2.target - mid)])
    ok, why = verify_path(pb2, legs)
    assert not ok and "curvature" in why
    assert verify_path(pb2, legs, check_curvature=False).ok


def test_verification_checks_the_workspace():
    scene = ball_scene(40, balls=((20, 20, 20, 3),), brain=True)
    pb = problem(scene, (1.5, 19.5, 19.5), (10.0, 19.5, 19.5))
    outside = np.array([[1.5, 19.5, 19.5], [1.5, 1.5, 1.5], [10.0, 19.5, 19.5]])
    ok, why = verify_path(pb, densify(outside, 0.4), check_curvature=False)
    assert not ok and "workspace" in why


def test_densify_and_menger_curvature():
    pts = np.array([[0, 0, 0], [1.0, 0, 0], [1, 1, 0]])
    d = densify(pts, 0.1)
    assert np.linalg.norm(np.diff(d, axis=0), axis=1).max() <= 0.1 + 1e-12
    t = np.linspace(0, 1, 50)
    circle = np.column_stack([50 * np.cos(t), 50 * np.sin(t), 0 * t])
    assert np.allclose(menger_curvature(circle), 1 / 50)


def test_metrics_of_a_straight_path():
    pb = problem(SCENE, ENTRY, TARGET)
    m = path_metrics(pb, straight(pb))
    assert m["normalized_length_pct"] == pytest.approx(0.0, abs=1e-9)
    assert m["k_max_per_mm"] == pytest.approx(0.0, abs=1e-9)
    sc = SCENE.surface_clearance(densify(straight(pb), 0.1), 1.25)  # exact, over the 0.1 mm polyline
    assert m["d_min_mm"] == pytest.approx(sc.min()) and m["d_mean_mm"] == pytest.approx(sc.mean())
    assert m["cost"] == pytest.approx(0.3 / (sc.min() + sc.mean()))


def test_distance_beyond_sqrt8_r_is_planned_with_the_fallback():
    from needlenav.planning.problem import NeedleSpec

    # the chord passes through the ball (a free chord would be returned at once)
    plan = plan_entry_area(SCENE, (0.0, 20.0, 19.0), (36.0, 20.0, 21.0), NeedleSpec(kmax_per_mm=1.0),
                           entry_radius_mm=0, seed=0)
    assert plan.feasible
    assert "sqrt(8)" in plan.candidates[0].info["attempt"]
    assert any("sqrt(8)" in n for n in plan.notes)


def test_unreachable_target_gives_failures_with_reasons():
    n = 30
    d = np.linalg.norm(np.indices((n, n, n)).transpose(1, 2, 3, 0) - 15, axis=-1)
    from needlenav.scene import Scene, Volume

    shell = Scene.from_volumes(Volume(((d >= 5) & (d <= 8)).astype(np.int16), np.eye(4)))
    from needlenav.planning.planners.ksv import KSVParams
    from needlenav.planning.rrt_star import RRTStarParams

    plan = plan_entry_area(shell, (0, 15, 15), (15, 15, 15), entry_radius_mm=0, seed=0,
                           planner_options={"params": KSVParams(rrt=RRTStarParams(max_samples=150))})
    assert not plan.feasible and len(plan.failures) == 1
    assert "no raw path" in plan.failures[0].reason


@pytest.mark.parametrize("kwargs,message", [
    ({"target": (100.0, 0, 0)}, "outside the image volume"),
    ({"target": (20.0, 20, 20)}, "surface clearance"),
    ({"target": (20.0, 20, 25.0)}, "surface clearance"),
    ({"entry": (36.0, 21.0, 15.0)}, "same point"),
    ({"entry_radius_mm": -1.0}, "entry_radius_mm"),
    ({"max_entries": 0}, "max_entries"),
    ({"target": (np.nan, 0, 0)}, "finite"),
    ({"target": (1.0, 2.0)}, "three coordinates"),
    ({"planner": "nope"}, "unknown planner"),
])
def test_bad_queries_are_refused(kwargs, message):
    args = {"entry": ENTRY, "target": TARGET, "entry_radius_mm": 0.0, "max_entries": 1, **kwargs}
    with pytest.raises(BadInputError, match=message):
        plan_entry_area(SCENE, args.pop("entry"), args.pop("target"), **args)


def test_free_arcs_go_round_an_obstacle_on_the_chord():
    from needlenav.planning.planners.ksv import arc_raw_paths
    from needlenav.planning.validity import FreeSpace

    pb = problem(SCENE, (0, 20, 20), (39, 20, 20), kmax=0.08)  # the ball sits on the chord
    arcs = arc_raw_paths(pb, FreeSpace(pb, margin_mm=0.5))
    assert arcs
    for ctrl, weights in arcs:
        curve = NurbsCurve.clamped(ctrl, weights)
        u = np.linspace(0, 1, 400)
        pts = curve.evaluate(u)
        assert np.allclose(pts[[0, -1]], [pb.entry, pb.target])
        kappa = curve.curvature(u)
        assert np.ptp(kappa) < 1e-9 * kappa.max() and kappa.max() <= 0.08  # an exact circular arc
        assert SCENE.surface_clearance(pts, 1.25).min() >= 0


def test_after_the_ksv_the_planner_tries_free_arcs_then_the_ellipsoid():
    from needlenav.planning.planners.ksv import KSVPlanner, RawPathFamily
    from needlenav.planning.search_volume import EllipsoidRegion, KinematicSearchVolume

    steps = KSVPlanner().attempts(problem(SCENE, ENTRY, TARGET))
    kinds = [a.region if isinstance(a.region, RawPathFamily) else type(a.region) for a in steps]
    assert kinds == ([KinematicSearchVolume] * 2 + [RawPathFamily.ARCS] * 2 + [RawPathFamily.BEZIERS] * 2
                     + [EllipsoidRegion] * 2)
    assert [a.search_margin for a in steps][:2] == [1.0, 0.05]


def test_cubic_curve_family_is_free_and_curvature_bounded():
    from needlenav.planning.planners.ksv import bezier_raw_paths
    from needlenav.planning.validity import FreeSpace

    pb = problem(SCENE, (0, 20, 20), (39, 20, 20), kmax=0.08)  # the ball sits on the chord
    curves = bezier_raw_paths(pb, FreeSpace(pb))
    assert curves
    for ctrl, weights in curves:
        c = NurbsCurve.clamped(ctrl, weights)
        u = np.linspace(0, 1, 500)
        assert c.curvature(u).max() <= 0.08
        assert SCENE.surface_clearance(c.evaluate(u), 1.25).min() >= 0
