"""`ksv` (ours: KSV + exact straight chord + fallbacks) versus `ksv-thesis` (Fig. 3.2 only),
A*'s metrics "not judged", and the bench's tables that tell them apart."""

import numpy as np
import pytest
from _planning_scenes import ball_scene, problem

from needlenav.bench.planning.jobs import is_straight_chord
from needlenav.bench.planning.tables import (
    _paired_differences,
    _table_3_3,
    attempt_group,
    attempt_table,
    raw_path_seconds,
)
from needlenav.errors import NoFeasiblePathError
from needlenav.planning.evaluate import evaluate
from needlenav.planning.pose_planner import heading_error_deg
from needlenav.planning.registry import get_planner
from needlenav.planning.verify import path_curvature, verify_path


@pytest.fixture(scope="module")
def open_scene():
    return ball_scene(n=80, balls=((10, 10, 10, 3),))  # the chord (5,40,40)->(75,40,40) is free


@pytest.fixture(scope="module")
def blocked_scene():
    return ball_scene(n=80, balls=((40, 40, 40, 3),))  # a ball on the chord


def test_ksv_offers_the_exact_straight_chord_when_it_is_free_and_thesis_ksv_does_not(open_scene):
    prob = problem(open_scene, (5, 40, 40), (75, 40, 40))
    ours = evaluate(prob, get_planner("ksv"), np.random.default_rng(0))
    assert ours.ok and ours.info["attempt"] == "straight chord"
    assert ours.curve.degree == 1
    assert np.max(path_curvature(ours.points, ours.curve)) == 0.0  # exactly, not a NURBS that approximates it
    assert ours.metrics["k_max_per_mm"] == 0.0 and ours.metrics["normalized_length_pct"] == pytest.approx(0, abs=1e-9)
    assert is_straight_chord(ours.points)
    thesis = evaluate(prob, get_planner("ksv-thesis"), np.random.default_rng(0))
    assert thesis.ok and thesis.info["attempt"] == "ksv"
    assert thesis.metrics["k_max_per_mm"] > 0  # its NURBS keeps a little curvature
    assert ours.metrics["cost"] <= thesis.metrics["cost"]


def test_ksv_does_not_return_a_blocked_chord(blocked_scene):
    prob = problem(blocked_scene, (5, 40, 40), (75, 40, 40))
    assert get_planner("ksv").straight_chord(prob) is None
    ev = evaluate(prob, get_planner("ksv"), np.random.default_rng(1))
    assert ev.ok and ev.info["attempt"] != "straight chord" and not is_straight_chord(ev.points)


def test_ksv_thesis_tries_fig_3_2_with_and_without_margin_and_nothing_else(blocked_scene):
    planner = get_planner("ksv-thesis")
    prob = problem(blocked_scene, (5, 40, 40), (75, 40, 40))
    assert [a.label for a in planner.attempts(prob)] == ["ksv", "ksv, no margin"]
    assert len(get_planner("ksv").attempts(prob)) > 2  # ours widens the search after a failure
    # a needle too stiff for the detour: the thesis's planner gives up after its two attempts
    stiff = problem(blocked_scene, (5, 40, 40), (75, 40, 40), kmax=0.001)
    with pytest.raises(NoFeasiblePathError) as exc:
        planner.plan(stiff, np.random.default_rng(0))
    assert str(exc.value).count(";") == 1 and "arcs" not in str(exc.value)


def test_ksv_thesis_has_no_path_when_fig_3_2_cannot_be_drawn(open_scene):
    # Fig. 3.2 needs |TP - EP| < sqrt(8) / k_max; here |TP - EP| = 35 sqrt(3) = 60.6 mm
    far = problem(open_scene, (2, 2, 2), (37, 37, 37), kmax=0.04)  # sqrt(8) / 0.04 = 70.7 mm: drawn
    assert get_planner("ksv-thesis").attempts(far)
    farthest = problem(open_scene, (2, 2, 2), (37, 37, 37), kmax=0.05)  # sqrt(8) / 0.05 = 56.6 mm: not
    with pytest.raises(NoFeasiblePathError, match="does not exist"):
        get_planner("ksv-thesis").attempts(farthest)


def test_astar_metrics_are_not_judged_and_ksv_timing_has_the_first_attempt(blocked_scene):
    prob = problem(blocked_scene, (5, 40, 40), (75, 40, 40))
    ev = evaluate(prob, get_planner("astar"), np.random.default_rng(0))
    assert ev.ok and ev.metrics["k_max_per_mm"] is None and ev.metrics["cost"] is None
    assert ev.metrics["length_mm"] > 20.0
    ksv = evaluate(prob, get_planner("ksv"), np.random.default_rng(0))
    assert 0 < ksv.timing_s["raw_paths_first_attempt"] <= ksv.timing_s["raw_paths"]


def _rec(method, query, entry, success=True, cost=None, attempt="ksv", seconds=None):
    return {"kind": "grid", "method": method, "query": query, "entry_index": entry, "success": success,
            "metrics": {"cost": cost} if success else None, "info": {"attempt": attempt},
            "seconds": seconds or {"total": 1.0}}


def test_attempt_table_groups_the_labels_and_counts_failures():
    assert attempt_group("ksv, no margin") == "KSV no margin" and attempt_group("ksv") == "KSV"
    assert attempt_group("free-heading arcs after ksv failure, no margin") == "arcs"
    assert attempt_group("cubic C/S-curves after ksv failure") == "cubics"
    assert attempt_group("ellipsoid after ksv failure") == "ellipsoid"
    assert attempt_group("straight chord") == "straight chord"
    records = [_rec("ksv", "A", 0, attempt="ksv"), _rec("ksv", "A", 1, attempt="straight chord"),
               _rec("ksv", "A", 2, success=False), _rec("ksv", "B", 0, attempt="free-heading arcs after ksv failure"),
               _rec("rg-rrt", "A", 0)]
    assert attempt_table(records, "ksv") == {"A": {"KSV": 1, "straight chord": 1, "none": 1}, "B": {"arcs": 1}}


def test_paired_cost_differences_are_on_shared_points_only():
    records = [_rec("ksv", "A", 0, cost=1.0), _rec("ksv", "A", 1, cost=2.0), _rec("ksv", "A", 2, cost=5.0),
               _rec("rg-rrt", "A", 0, cost=1.5), _rec("rg-rrt", "A", 1, cost=1.0), _rec("rg-rrt", "A", 3, cost=0.1),
               _rec("astar", "A", 0, cost=None)]
    out = _paired_differences(records, "ksv", ["rg-rrt", "astar"])
    assert out["rg-rrt"] == {"n": 2, "median_difference": 0.25, "share_reference_lower": 0.5}
    assert out["astar"]["n"] == 0 and out["astar"]["median_difference"] is None  # A*'s cost is not judged


def test_table_3_3_times_the_first_attempt_only():
    first = _rec("ksv", "A", 0, seconds={"raw_paths_first_attempt": 0.2, "raw_paths": 3.0, "total": 4.0})
    assert raw_path_seconds(first) == 0.2
    table = _table_3_3([first, _rec("ellipsoidal", "A", 0, seconds={"raw_paths": 1.0, "total": 2.0}),
                        _rec("ksv", "B", 0, seconds={"raw_paths_first_attempt": 0.1, "raw_paths": 0.1, "total": 1}),
                        _rec("ellipsoidal", "B", 0, seconds={"raw_paths": 0.3, "total": 1.0})])
    assert table["ksv"][1] == pytest.approx(0.15)


def test_straight_chord_detection():
    line = np.linspace([0, 0, 0], [10, 5, 2], 50)
    assert is_straight_chord(line)
    bent = line.copy()
    bent[25] += [0, 0, 0.01]
    assert not is_straight_chord(bent)


def test_pose_fallback_plans_from_the_entry_with_a_heading_in_the_reachable_cone(blocked_scene):
    prob = problem(blocked_scene, (5, 40, 40), (75, 40, 40))
    planner = get_planner("ksv")
    result, why = planner._pose_fallback(prob, np.random.default_rng(3))
    assert result is not None, why
    assert result.info["attempt"].startswith("pose fallback")
    h = np.asarray(result.info["heading"])
    alpha = np.degrees(np.arcsin(0.014 * 70 / 2))
    assert np.degrees(np.arccos(h @ [1.0, 0, 0])) <= alpha + 1e-9
    assert heading_error_deg(result.points, h) <= 0.5
    assert verify_path(prob, result.points, result.curve).ok
    assert get_planner("ksv-thesis").offers_pose_fallback is False
