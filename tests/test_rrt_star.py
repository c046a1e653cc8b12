"""RRT* raw paths over a pluggable sample stream."""

import numpy as np
from _planning_scenes import ball_scene, problem

from needlenav.planning.rrt_star import GridSampler, RRTStarParams, grow_raw_paths
from needlenav.planning.search_volume import EllipsoidRegion, KinematicSearchVolume
from needlenav.planning.validity import FreeSpace
from needlenav.scene import Scene, Volume

SCENE = ball_scene(40, balls=((20, 20, 20, 5),))


def blocked_problem():
    return problem(SCENE, (1, 20, 20), (39, 20, 21))


def lengths(paths):
    return [float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) for p in paths]


def test_raw_paths_join_entry_to_target_and_get_shorter():
    pb = blocked_problem()
    free = FreeSpace(pb, margin_mm=1.0)
    paths = grow_raw_paths(pb, GridSampler(pb, EllipsoidRegion(pb.entry, pb.target, 15.0), free), 0,
                           RRTStarParams(), free)
    assert len(paths) >= 2
    for p in paths:
        assert np.allclose(p[0], pb.entry) and np.allclose(p[-1], pb.target)
    L = lengths(paths)
    assert all(b < a for a, b in zip(L, L[1:]))
    assert L[-1] >= np.linalg.norm(pb.target - pb.entry)


def test_every_edge_is_free_and_at_most_the_maximum_edge():
    pb = blocked_problem()
    free = FreeSpace(pb, margin_mm=1.0)
    params = RRTStarParams(max_edge_mm=15.0)
    paths = grow_raw_paths(pb, GridSampler(pb, EllipsoidRegion(pb.entry, pb.target, 15.0), free), 1, params, free)
    assert paths
    for p in paths:
        assert np.all(np.linalg.norm(np.diff(p, axis=0), axis=1) <= 15.0 + 1e-9)
        assert free.edges_free(p[:-1], p[1:], 0.1).all()
        # the path really goes round the ball
        assert SCENE.surface_clearance(p, 1.25).min() >= 0


def test_same_seed_same_paths_other_seed_other_paths():
    pb = blocked_problem()
    free = FreeSpace(pb, margin_mm=1.0)

    def run(seed):
        return grow_raw_paths(pb, GridSampler(pb, EllipsoidRegion(pb.entry, pb.target, 15.0), free), seed,
                              RRTStarParams(), free)

    a, b, c = run(5), run(5), run(6)
    assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))
    assert len(a) != len(c) or not all(np.array_equal(x, y) for x, y in zip(a, c))


def test_stops_at_the_maximum_number_of_solutions():
    pb = blocked_problem()
    free = FreeSpace(pb)
    paths = grow_raw_paths(pb, GridSampler(pb, EllipsoidRegion(pb.entry, pb.target, 15.0), free), 0,
                           RRTStarParams(max_solutions=2), free)
    assert len(paths) == 2


class ListStream:
    """A custom sample stream: the protocol is draw(rng) and notify(event)."""

    def __init__(self, points):
        self.points = list(points)
        self.events = []

    def draw(self, rng):
        return np.asarray(self.points.pop(0), float) if self.points else None

    def notify(self, event):
        self.events.append(event)


def test_a_custom_sample_stream_plugs_in_and_is_notified():
    pb = problem(SCENE, (1, 5, 5), (30, 5, 6))
    stream = ListStream([(10, 5, 5), (20, 5, 5)] * 3)
    paths = grow_raw_paths(pb, stream, 0, RRTStarParams(goal_bias=0.5), FreeSpace(pb))
    assert paths and np.allclose(paths[-1][0], pb.entry)
    assert stream.events and stream.events[-1].n_vertices >= 2


def test_empty_stream_and_unreachable_target_give_no_path():
    # target enclosed in a hollow shell: free itself, but no edge reaches it
    n = 30
    ijk = np.indices((n, n, n)).transpose(1, 2, 3, 0)
    d = np.linalg.norm(ijk - 15, axis=-1)
    shell = Scene.from_volumes(Volume(((d >= 5) & (d <= 8)).astype(np.int16), np.eye(4)))
    pb = problem(shell, (0, 15, 15), (15, 15, 15))
    free = FreeSpace(pb)
    assert grow_raw_paths(pb, GridSampler(pb, EllipsoidRegion(pb.entry, pb.target, 10.0), free), 0,
                          RRTStarParams(max_samples=300), free) == []
    assert grow_raw_paths(pb, ListStream([]), 0, RRTStarParams(goal_bias=0.0), free) == []


def test_grid_sampler_only_offers_free_points_in_the_region_once():
    pb = blocked_problem()
    free = FreeSpace(pb, margin_mm=1.0)
    region = EllipsoidRegion(pb.entry, pb.target, 6.0)
    s = GridSampler(pb, region, free)
    rng = np.random.default_rng(0)
    first = [s.draw(rng) for _ in range(20)]
    s.set_region(region.grown(2.0))
    rest = []
    while (p := s.draw(rng)) is not None:
        rest.append(p)
    drawn = np.array(first + rest)
    assert len(np.unique(np.round(drawn, 6), axis=0)) == len(drawn)
    assert region.grown(2.0).contains(drawn).all()
    assert free.points_free(drawn).all()
    # the grid spacing is 1.3 mm
    assert np.allclose(np.round((drawn - drawn[0]) / 1.3), (drawn - drawn[0]) / 1.3, atol=1e-6)


def test_ksv_restricts_samples_to_the_kinematic_volume():
    pb = problem(SCENE, (1, 5, 5), (39, 6, 5))
    free = FreeSpace(pb)
    v = KinematicSearchVolume.build(pb.entry, pb.target, 0.014)
    s = GridSampler(pb, v, free)
    rng = np.random.default_rng(0)
    pts = [s.draw(rng) for _ in range(s.size)]
    assert len(pts) > 0 and v.contains(np.array(pts)).all()


def test_safety_margin_ramps_from_zero_at_the_ends():
    pb = blocked_problem()
    f = FreeSpace(pb, margin_mm=1.0, slope=0.2)
    req = f.required(np.array([pb.entry, pb.entry + [2.0, 0, 0], pb.entry + [10.0, 0, 0], pb.target]))
    assert np.allclose(req, [0.0, 0.4, 1.0, 0.0])


def test_compiled_and_numpy_free_space_tests_agree():
    pb = blocked_problem()
    f = FreeSpace(pb, margin_mm=1.0, slope=0.2)
    pts = np.random.default_rng(0).uniform(-2, 42, (3000, 3))
    reference = f.points_free_reference(pts)
    # interpolated field >= d_safe, and where the field may overestimate (below E) the exact check too
    si = SCENE.interpolated_surface_clearance(pts, pb.needle.radius_mm)
    sx = SCENE.surface_clearance(pts, pb.needle.radius_mm)
    E = SCENE.clearance.overestimate_mm
    assert np.array_equal(reference, SCENE.inside_workspace(pts) & (si >= f.required(pts)) & ((si >= E) | (sx >= 0)))
    assert reference.any() and (~reference).any()
    assert np.array_equal(f.points_free(pts), reference)
    assert np.array_equal(f.points_free(pts, f.required(pts)), reference)
    assert np.array_equal([f.point_free(*p) for p in pts], reference)
