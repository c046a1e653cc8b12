"""RG-RRT (Patil & Alterovitz 2010): arcs, the root heading cone, the tree's paths, refusals."""

import numpy as np
import pytest
from _planning_scenes import box_scene
from hypothesis import given, settings
from hypothesis import strategies as st

from needlenav.errors import NoFeasiblePathError
from needlenav.geometry.polyline import densify, menger_curvature
from needlenav.planning.planners.rg_rrt import (
    RGRRTPlanner,
    reachable_arcs,
    root_lead_length,
    sample_arc,
)
from needlenav.planning.problem import NeedleSpec, PlanningProblem
from needlenav.planning.reachability import reachable_cone_half_angle, sample_cone_heading
from needlenav.planning.registry import get_planner
from needlenav.planning.validity import FreeSpace
from needlenav.planning.verify import verify_path

ENTRY = (-20.0, 0.0, 0.0)
TARGET = (18.0, 0.0, 0.0)


def problem(scene, entry=ENTRY, target=TARGET, kmax=0.014):
    return PlanningProblem(scene, np.array(entry, float), np.array(target, float), NeedleSpec(kmax_per_mm=kmax))


def angle(u, v):
    """Angle (rad) between vectors ndarray(...,3), atan2(|u x v|, u.v) (exact near 0)."""
    return np.arctan2(np.linalg.norm(np.cross(u, v), axis=-1), np.sum(u * v, axis=-1))


def angles_between_steps(points):
    d = np.diff(points, axis=0)
    return angle(d[:-1], d[1:])


def assert_tangent_continuous_arcs(points, kmax):
    """Menger curvature <= k_max everywhere, and no kink: the direction turns between two
    steps by at most k_max times their mean length (a polyline of an arc of curvature k turns
    by k * step; a corner would turn by far more)."""
    kappa = menger_curvature(points)
    assert kappa.max() <= kmax * (1 + 1e-9)
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    assert steps.max() <= 0.5 + 1e-9
    turn = angles_between_steps(points)
    assert np.all(turn <= kmax * (steps[:-1] + steps[1:]) / 2 * (1 + 1e-6) + 1e-9)


# ---------------------------------------------------------------- arcs


def test_arc_to_gives_curvature_length_and_reachability():
    p = np.zeros((3, 3))
    t = np.tile([1.0, 0, 0], (3, 1))
    # q on a circle of radius 50 tangent to +x at the origin, quarter turn: (50, 50)
    q = np.array([50.0, 50.0, 0.0])
    reach, kappa, length = reachable_arcs(p, t, q, kmax=0.05)
    assert np.allclose(kappa, 1 / 50) and np.allclose(length, np.pi / 2 * 50) and reach.all()
    reach, _, _ = reachable_arcs(p, t, q, kmax=0.014)  # needs 0.02 > k_max: inside the torus, unreachable
    assert not reach.any()
    reach, _, _ = reachable_arcs(p, t, np.array([-10.0, 1.0, 0.0]), kmax=1.0)  # behind the node
    assert not reach.any()
    reach, kappa, length = reachable_arcs(p[:1], t[:1], np.array([7.0, 0, 0]), kmax=0.014)  # on the heading line
    assert reach[0] and kappa[0] == 0 and length[0] == pytest.approx(7.0)


def test_sample_arc_ends_at_the_sample_with_constant_curvature_and_reflected_heading():
    p, t, q = np.zeros(3), np.array([1.0, 0, 0]), np.array([30.0, 5.0, 2.0])
    pts, heading = sample_arc(p, t, q, 0.25)
    assert np.array_equal(pts[-1], q)
    r = np.linalg.norm(np.diff(np.vstack([p, pts]), axis=0), axis=1)
    assert r.max() <= 0.25
    d = q / np.linalg.norm(q)
    assert np.allclose(heading, 2 * (t @ d) * d - t)
    _, kappa, _ = reachable_arcs(p[None], t[None], q, 1.0)
    perp = q - (q @ t) * t
    centre = perp / np.linalg.norm(perp) / kappa[0]
    assert np.allclose(np.linalg.norm(pts - centre, axis=1), 1 / kappa[0], atol=1e-6)


@settings(max_examples=60, deadline=None)
@given(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1), st.floats(5, 80), st.floats(0, 1), st.floats(0, 6.3))
def test_sample_arc_polyline_has_the_arc_curvature_and_leaves_along_the_heading(tx, ty, tz, dist, frac, az):
    t = np.array([tx, ty, tz]) + [1e-3, 0, 0]
    t /= np.linalg.norm(t)
    a = np.cross(t, [0, 0, 1.0] if abs(t[2]) < 0.9 else [1.0, 0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(t, a)
    kmax = 0.014
    phi = frac * np.arcsin(min(1.0, kmax * dist / 2)) * 0.999  # inside the reachable set
    q = np.array([5.0, -3.0, 1.0]) + dist * (np.cos(phi) * t + np.sin(phi) * (np.cos(az) * a + np.sin(az) * b))
    p = np.array([5.0, -3.0, 1.0])
    reach, kappa, length = reachable_arcs(p[None], t[None], q, kmax)
    assert reach[0]
    pts, heading = sample_arc(p, t, q, 0.5)
    path = np.vstack([p, pts])
    assert np.allclose(menger_curvature(path), kappa[0], atol=1e-9) if len(path) > 2 else True
    assert np.linalg.norm(np.diff(path, axis=0), axis=1).sum() == pytest.approx(length[0], rel=1e-4)
    first = (path[1] - path[0]) / np.linalg.norm(path[1] - path[0])
    assert angle(first, t) <= kappa[0] * 0.5 / 2 + 1e-12  # chord half the turn
    assert np.linalg.norm(heading) == pytest.approx(1.0)


# ---------------------------------------------------------------- the root heading


def test_root_heading_is_uniform_in_the_cone_where_the_target_is_reachable():
    ep, tp = np.array(ENTRY), np.array(TARGET)
    alpha = reachable_cone_half_angle(ep, tp, 0.014)
    assert np.sin(alpha) == pytest.approx(0.014 * 38 / 2)
    assert reachable_cone_half_angle(ep, ep + [200.0, 0, 0], 0.014) == pytest.approx(np.pi / 2)  # k D / 2 > 1
    rng = np.random.default_rng(5)
    h = np.array([sample_cone_heading(ep, tp, 0.014, rng) for _ in range(4000)])
    cos = h @ [1.0, 0, 0]
    assert np.allclose(np.linalg.norm(h, axis=1), 1)
    assert cos.min() >= np.cos(alpha) - 1e-12
    # uniform by solid angle: cos theta uniform in [cos alpha, 1]
    u = (1 - cos) / (1 - np.cos(alpha))
    assert np.mean(u) == pytest.approx(0.5, abs=0.02) and np.mean(u < 0.25) == pytest.approx(0.25, abs=0.03)
    assert abs(np.mean(h[:, 1])) < 0.01 and abs(np.mean(h[:, 2])) < 0.01  # no preferred azimuth
    # TP lies in the reachable set of every drawn heading
    reach, _, _ = reachable_arcs(np.tile(ep, (len(h), 1)), h, tp, 0.014)
    assert reach.all()


def test_free_scene_gives_one_tilted_arc_along_the_root_heading_not_the_chord():
    pb = problem(box_scene())
    chord = np.linalg.norm(pb.target - pb.entry)
    for seed in range(3):
        res = RGRRTPlanner().plan(pb, seed)
        assert verify_path(pb, res.points).ok
        assert np.array_equal(res.points[0], pb.entry) and np.array_equal(res.points[-1], pb.target)
        assert_tangent_continuous_arcs(res.points, 0.014)
        h = np.array(res.info["root_heading"])
        assert np.degrees(angle(h, pb.target - pb.entry)) <= res.info["root_cone_deg"] + 1e-9
        first = res.points[1] - res.points[0]
        step = np.linalg.norm(first)
        # the first chord of an arc tangent to h makes half its turning angle with h
        assert angle(first, h) <= 0.014 * step / 2 + 1e-12
        kappa = menger_curvature(res.points)
        assert kappa.min() > 1e-6  # a curved arc: never the straight chord
        length = np.linalg.norm(np.diff(res.points, axis=0), axis=1).sum()
        assert length > chord * (1 + 1e-6)
        if res.info["arcs"] == 1:
            assert np.ptp(kappa) < 1e-9


def test_multi_arc_paths_are_tangent_continuous_with_bounded_curvature():
    # a rare goal sample lets the tree grow before TP is drawn; even so the root is usually
    # the nearest node that reaches TP (3 multi-arc paths in 12 seeds when this was written)
    pb = problem(box_scene(obstacle=sphere_on_axis), kmax=0.05)
    multi = 0
    for seed in range(20):
        try:
            res = RGRRTPlanner(goal_bias=0.01).plan(pb, seed)
        except NoFeasiblePathError:
            continue
        assert verify_path(pb, res.points).ok
        assert_tangent_continuous_arcs(res.points, 0.05)
        multi += res.info["arcs"] >= 2
    assert multi >= 2


# ---------------------------------------------------------------- obstacles and refusals


def sphere_on_axis(w):
    return np.linalg.norm(w, axis=1) < 2.5


def test_obstacle_on_the_chord_is_passed_by_a_curved_path_on_most_seeds():
    pb = problem(box_scene(obstacle=sphere_on_axis), kmax=0.05)
    assert not verify_path(pb, np.linspace(pb.entry, pb.target, 200)).ok  # the straight path is blocked
    found = 0
    for seed in range(10):
        try:
            res = RGRRTPlanner().plan(pb, seed)
        except NoFeasiblePathError:
            continue
        found += 1
        assert verify_path(pb, res.points).ok
        assert_tangent_continuous_arcs(res.points, 0.05)
        assert res.info["samples"] <= 1000
    assert found >= 8


def test_target_behind_a_wall_the_needle_cannot_bend_around_is_refused():
    # a sphere of radius 8 mm 12 mm ahead of EP: from a heading within the cone (15.4 deg at
    # 38 mm) and k_max 0.014, the tip moves at most ~6 mm sideways in 12 mm; it needs 9.25
    scene = box_scene(obstacle=lambda w: np.linalg.norm(w - [-8.0, 0, 0], axis=1) < 8)
    with pytest.raises(NoFeasiblePathError, match="300 samples"):
        RGRRTPlanner(max_samples=300).plan(problem(scene), 0)
    shell = box_scene(obstacle=lambda w: np.abs(np.linalg.norm(w - [18, 0, 0], axis=1) - 6) < 1.5)
    with pytest.raises(NoFeasiblePathError):
        RGRRTPlanner(max_samples=200).plan(problem(shell), 0)


def test_root_heading_lead_is_free_where_a_plain_draw_is_often_blocked():
    # a slab beside EP (obstacle voxels from y = 1.5 mm): headings tilted towards +y hit it
    # within the lead of 3.8 mm
    scene = box_scene(obstacle=lambda w: (w[:, 1] > 1.0) & (w[:, 0] < -14) & (w[:, 0] > -19.5))
    pb = problem(scene)
    free = FreeSpace(pb)
    lead = root_lead_length(0.014)
    assert lead == pytest.approx(np.sqrt(0.2 / 0.014))

    def lead_free(h):
        return free.points_free(densify(np.vstack([pb.entry, pb.entry + lead * h]), 0.1)).all()

    plain = [lead_free(sample_cone_heading(pb.entry, pb.target, 0.014, s)) for s in range(40)]
    assert 5 < sum(plain) < 35  # the scene blocks some headings and not others
    for seed in range(6):
        res = RGRRTPlanner(max_samples=150).plan(pb, seed)
        assert lead_free(np.array(res.info["root_heading"]))
        assert verify_path(pb, res.points).ok


def test_same_seed_same_path_and_other_seeds_differ():
    pb = problem(box_scene(obstacle=sphere_on_axis), kmax=0.05)
    a = RGRRTPlanner().plan(pb, 3)
    b = RGRRTPlanner().plan(pb, np.random.default_rng(3))
    assert np.array_equal(a.points, b.points) and a.info == b.info
    c = RGRRTPlanner().plan(pb, 4)
    assert c.info["root_heading"] != a.info["root_heading"]


def test_degenerate_and_blocked_problems_are_refused_with_a_reason():
    scene = box_scene(obstacle=lambda w: np.linalg.norm(w - [18, 0, 0], axis=1) < 2)
    with pytest.raises(NoFeasiblePathError, match="coincides"):
        RGRRTPlanner().plan(problem(box_scene(), target=ENTRY), 0)
    with pytest.raises(NoFeasiblePathError, match="target is not free"):
        RGRRTPlanner().plan(problem(scene), 0)
    with pytest.raises(NoFeasiblePathError, match="entry point is not free"):
        RGRRTPlanner().plan(problem(scene, entry=(17.0, 0.0, 0.0), target=(-18.0, 0.0, 0.0)), 0)
    with pytest.raises(NoFeasiblePathError, match="finite"):
        RGRRTPlanner().plan(problem(box_scene(), entry=(np.nan, 0.0, 0.0)), 0)
    with pytest.raises(NoFeasiblePathError, match="entry point is not free"):  # outside the volume
        RGRRTPlanner().plan(problem(box_scene(), entry=(-60.0, 0.0, 0.0)), 0)


def test_registry_builds_it_curvature_bounded():
    planner = get_planner("rg-rrt")
    assert isinstance(planner, RGRRTPlanner) and planner.curvature_bounded and planner.name == "rg-rrt"
    assert planner.max_samples == 1000 and planner.goal_bias == pytest.approx(0.1)
