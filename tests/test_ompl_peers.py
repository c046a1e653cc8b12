"""OMPL peers: validity test, frames, planning on small scenes, and OMPL as an optional extra."""

import sys

import numpy as np
import pytest
from test_baselines import box_scene, problem

from needlenav.errors import BadInputError
from needlenav.geometry.frames import chord_transform
from needlenav.planning.registry import get_planner
from needlenav.planning.validity import FieldLookup, FreeSpace
from needlenav.planning.verify import verify_path

ompl = pytest.importorskip("ompl")


def test_scalar_validity_test_agrees_with_the_scene():
    scene = box_scene(n=32, obstacle=lambda w: np.linalg.norm(w - [2, 1, 0], axis=1) < 5)
    test = FieldLookup(scene, 1.25)
    rng = np.random.default_rng(0)
    pts = rng.uniform(-17, 17, size=(400, 3))  # some outside the 32 mm grid
    expected = scene.is_free(pts, 1.25)
    got = np.array([test.point_free(*p) for p in pts])
    assert expected.any() and (~expected).any()
    assert np.array_equal(got, expected)
    assert all(type(test.point_free(*p)) is bool for p in pts[:3])  # a numpy bool makes OMPL's binding raise


def test_scalar_validity_test_in_a_local_frame():
    scene = box_scene(n=32, obstacle=lambda w: np.linalg.norm(w - [2, 1, 0], axis=1) < 5)
    T = chord_transform(np.array([-10.0, 3.0, 1.0]), np.array([12.0, -4.0, 2.0]), "least")
    local = np.random.default_rng(1).uniform(-10, 25, size=(400, 3))
    world = local @ T[:3, :3].T + T[:3, 3]
    test = FieldLookup(scene, 1.25, transform=T)
    expected = scene.is_free(world, 1.25)
    assert expected.any() and (~expected).any()
    assert np.array_equal([test.point_free(*p) for p in local], expected)


def test_scalar_validity_margin_ramps_from_entry_and_target():
    scene = box_scene(n=32)
    far = np.array([0.0, 0.0, 0.0])
    entry, target = np.array([-15.0, 0, 0]), np.array([15.0, 0, 0])
    sc = float(scene.surface_clearance(far[None], 1.25)[0])
    pb = problem(scene, entry=entry, target=target)
    plain = FreeSpace(pb)
    strict = FreeSpace(pb, margin_mm=sc + 1.0, slope=10.0)
    assert plain.point_free(*far) and not strict.point_free(*far)
    assert strict.point_free(*entry)  # depth 0: no margin at the entry


def test_chord_transform_is_orthonormal_and_maps_x_to_entry_target():
    ep, tp = np.array([3.0, -2.0, 5.0]), np.array([-20.0, 14.0, -1.0])
    T = chord_transform(ep, tp, "least")
    R = T[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)
    D = np.linalg.norm(tp - ep)
    assert np.allclose(R @ [D, 0, 0] + T[:3, 3], tp)


def test_vana_path_is_curvature_bounded_and_verified():
    # turning radius 1/(0.7 k_max) = 102 mm: a 56 mm query with a bend of ~2 mm
    scene = box_scene(n=64, obstacle=lambda w: np.linalg.norm(w - [0, 2, 0], axis=1) < 3)
    pb = problem(scene, entry=(-30.0, 0.3, 0.2), target=(26.0, 0.0, 0.0))
    assert not verify_path(pb, np.linspace(pb.entry, pb.target, 300)).ok  # it must bend
    planner = get_planner("ompl-vana", budget_s=10.0)  # RRT stops at its first solution; the budget only guards a loaded machine
    res = planner.plan(pb, 0)
    check = verify_path(pb, res.points)
    assert check.ok, check.reason
    assert res.timing_s["to_first_feasible"] <= res.timing_s["total"]


def test_r3_rrtstar_then_eop_gives_a_verified_curve_with_first_solution_time():
    scene = box_scene(obstacle=lambda w: np.linalg.norm(w - [0, 9, 0], axis=1) < 3)
    pb = problem(scene)
    res = get_planner("ompl-rrtstar", budget_s=1.0).plan(pb, 0)
    assert verify_path(pb, res.points, res.curve).ok
    assert 0 < res.timing_s["first_solution"] <= res.timing_s["ompl"]
    assert res.curve is not None


def test_ompl_planners_say_the_extra_is_missing(monkeypatch):
    monkeypatch.setitem(sys.modules, "ompl", None)  # import ompl -> ImportError
    for name in ("ompl-rrtstar", "ompl-bitstar", "ompl-informed-rrtstar", "ompl-vana"):
        with pytest.raises(BadInputError, match=r'optional dependency ompl: pip install "needlenav\[ompl\]" '
                                                r'\(or pip install ompl\)'):
            get_planner(name)
    from needlenav.bench.planning.jobs import METHODS, available_methods

    assert available_methods(METHODS) == ["ksv", "ellipsoidal", "rg-rrt", "astar", "ksv-thesis"]
