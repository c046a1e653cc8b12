"""Evolutionary optimisation of NURBS weights and the controlled mutation."""

import numpy as np
import pytest
from _planning_scenes import ball_scene, problem

from needlenav.planning.eop import (
    EOPParams,
    Evaluator,
    _rank_probabilities,
    control_polygon,
    controlled_mutation,
    optimise_raw_path,
    optimise_raw_path_all,
)
from needlenav.planning.validity import FreeSpace
from needlenav.planning.verify import verify_path

SCENE = ball_scene(60, balls=((30, 27, 30, 4),))
# a hand-made raw path round the ball, vertices free with a margin
RAW = np.array([[1.0, 31, 30], [20, 33.0, 30], [40, 33.0, 30], [59, 31, 30]])


def pb():
    return problem(SCENE, RAW[0], RAW[-1])


def test_short_raw_paths_get_points_inserted_not_a_lower_degree():
    two = control_polygon(np.array([[0, 0, 0], [9.0, 0, 0]]))
    assert len(two) == 4 and np.allclose(two[:, 0], [0, 3, 6, 9])
    three = control_polygon(np.array([[0, 0, 0], [4.0, 0, 0], [4, 4, 0]]))
    assert len(three) == 5 and np.allclose(three[1], [2, 0, 0]) and np.allclose(three[3], [4, 2, 0])
    assert len(control_polygon(RAW)) == 4


def test_rank_roulette_gives_the_best_sp_over_two_minus_sp_times_the_worst():
    F = np.array([5.0, 1.0, 3.0, 9.0])
    p = _rank_probabilities(F, 1.8)
    assert p.sum() == pytest.approx(1.0)
    assert p[1] / p[3] == pytest.approx(1.8 / 0.2)
    assert np.argsort(-p).tolist() == [1, 2, 0, 3]
    assert np.allclose(_rank_probabilities(F, 1.0), 0.25)


def test_compiled_kernel_and_numpy_path_agree():
    problem_ = pb()
    free = FreeSpace(problem_, margin_mm=0.5)
    W = np.exp(np.random.default_rng(0).uniform(-1.5, 1.5, (9, 4)))
    a = Evaluator(problem_, RAW, EOPParams(use_numba=True), free).evaluate(W)
    b = Evaluator(problem_, RAW, EOPParams(use_numba=False), free).evaluate(W)
    assert np.allclose(a["kappa"], b["kappa"]) and np.allclose(a["seg"], b["seg"])
    assert np.array_equal(a["obst"], b["obst"]) and np.allclose(a["F"], b["F"])


def test_eop_finds_a_feasible_curve_round_an_obstacle():
    problem_ = pb()
    curve = optimise_raw_path(problem_, RAW, 0, EOPParams(), FreeSpace(problem_, margin_mm=0.5))
    assert curve is not None and curve.degree == 3
    pts = curve.resample(0.25)
    pts[0], pts[-1] = problem_.entry, problem_.target
    ok, why = verify_path(problem_, pts, curve)
    assert ok, why
    assert curve.curvature(curve.arc_length_parameters(0.1)).max() <= 0.014


def test_unit_weights_cut_the_corner_into_the_obstacle_and_the_eop_repairs_it():
    problem_ = pb()
    free = FreeSpace(problem_, margin_mm=0.5)
    ev = Evaluator(problem_, RAW, EOPParams(), free)
    start = ev.evaluate(np.ones((1, 4)))
    assert start["obst"].any()  # the plain B-spline is infeasible
    w = controlled_mutation(ev, np.ones(4), start)
    after = ev.evaluate(w[None])
    assert after["F"][0] <= start["F"][0]
    assert after["obst"].sum() < start["obst"].sum()
    assert w[1] > 1 and w[2] > 1  # pushed towards the free vertices (Algorithm 1, line 8)


def test_mutation_never_makes_an_individual_worse():
    problem_ = pb()
    ev = Evaluator(problem_, RAW, EOPParams(), FreeSpace(problem_, margin_mm=0.5))
    rng = np.random.default_rng(4)
    for _ in range(6):
        w = np.r_[1.0, np.exp(rng.uniform(-1.5, 1.5, 2)), 1.0]
        before = ev.evaluate(w[None])["F"][0]
        assert ev.evaluate(controlled_mutation(ev, w)[None])["F"][0] <= before + 1e-9


def test_same_seed_same_curve():
    problem_ = pb()
    free = FreeSpace(problem_, margin_mm=0.5)
    a = optimise_raw_path_all(problem_, RAW, 7, EOPParams(), free)
    b = optimise_raw_path_all(problem_, RAW, 7, EOPParams(), free)
    assert a.objective == b.objective
    assert all(np.array_equal(x.weights, y.weights) for x, y in zip(a.curves, b.curves))


def test_raw_path_through_an_obstacle_has_no_solution():
    problem_ = problem(SCENE, (1, 27, 30), (59, 27, 30))
    straight = np.array([problem_.entry, problem_.target])
    assert optimise_raw_path(problem_, straight, 0, EOPParams(iterations=10)) is None


def test_a_turn_sharper_than_k_max_has_no_solution():
    problem_ = problem(SCENE, (5, 5, 5), (5, 5, 25))
    hairpin = np.array([[5, 5, 5], [15, 5, 15], [5, 5, 25.0]])
    assert optimise_raw_path(problem_, hairpin, 0, EOPParams(iterations=10)) is None
