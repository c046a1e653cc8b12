"""Evolutionary optimisation of NURBS weights and the controlled mutation."""

from dataclasses import replace

import numpy as np
import pytest
from _planning_scenes import ball_scene, problem

from needlenav.planning import kernels
from needlenav.planning.eop import (
    EOPParams,
    Evaluator,
    _rank_probabilities,
    _relax,
    _relax_reference,
    _support_counts,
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


def test_pairwise_sum_is_numpys_sum_to_the_last_bit():
    rng = np.random.default_rng(1)
    for n in (0, 1, 7, 8, 9, 127, 128, 129, 255, 256, 257, 1000, 4097):
        a = rng.standard_normal(n + 5) * 10.0 ** rng.uniform(-6, 6, n + 5)
        assert kernels.pairwise_sum(a, 0, n) == a[:n].sum()
        assert kernels.pairwise_sum(a, 3, n) == a[3:3 + n].sum()


@pytest.mark.parametrize("spacing", [None, 6.0])
def test_compiled_objective_is_the_numpy_formulas_to_the_last_bit(spacing):
    # the kernel's F_obj, length, SD and support counts from its own samples equal the NumPy
    # formulas of the reference path applied to those samples, bit for bit, so the EOP's
    # comparisons decide as they would with NumPy
    problem_ = pb()
    free = FreeSpace(problem_, margin_mm=0.5)
    params = EOPParams(control_spacing_mm=spacing, sample_spacing_mm=0.1)  # > 256 samples: pairwise splits
    ev = Evaluator(problem_, control_polygon(RAW, 3, spacing), params, free)
    W = np.exp(np.random.default_rng(2).uniform(-1.5, 1.5, (11, ev.n)))
    W[:, [0, -1]] = 1.0
    st = ev._evaluate(W)
    _, kappa, speed, obst = ev.samples(W)
    assert len(ev.u) > 256 and np.array_equal(st["kappa"], kappa) and np.array_equal(st["obst"], obst)
    seg = 0.5 * (speed[..., 1:] + speed[..., :-1]) * np.diff(ev.u)
    curv = kappa > ev.k_lim
    length = np.where(np.isfinite(seg.sum(-1)), seg.sum(-1), 1e9)
    sd = np.where(np.isfinite(np.std(kappa, axis=-1)), np.std(kappa, axis=-1), 1e6)
    F = params.alpha * length + params.beta * obst.sum(-1) + params.gamma * curv.sum(-1) + params.delta * sd
    assert np.array_equal(st["seg"], seg) and np.array_equal(st["curv"], curv)
    assert np.array_equal(st["length"], length) and np.array_equal(st["sd"], sd) and np.array_equal(st["F"], F)
    ks = np.arange(ev.n)
    assert np.array_equal(st["cnt_obst"], _support_counts(obst, ev.support, ks))
    assert np.array_equal(st["cnt_curv"], _support_counts(curv, ev.support, ks))
    assert curv.any() and (obst.any() or spacing is not None)  # both counts exercised (the polygon is free)
    ref = Evaluator(problem_, control_polygon(RAW, 3, spacing), replace(params, use_numba=False), free)._evaluate(W)
    assert np.allclose(ref["F"], st["F"]) and np.array_equal(ref["cnt_obst"], st["cnt_obst"])
    assert sorted(ev.evaluate(W)) == sorted(["W", "kappa", "seg", "obst", "curv", "length", "sd", "F"])


@pytest.mark.parametrize("steps", [7, 1])
def test_compiled_relaxation_takes_the_numpy_references_steps(steps):
    problem_ = pb()
    free = FreeSpace(problem_, margin_mm=0.5)
    ev = Evaluator(problem_, control_polygon(RAW, 3, 6.0), EOPParams(ladder_steps=steps), free)
    rng = np.random.default_rng(3)
    moved = 0
    for _ in range(12):
        w = np.r_[1.0, np.exp(rng.uniform(-0.7, 0.7, ev.n - 2)), 1.0]
        cur = ev._evaluate(w[None])
        a, b = w.copy(), w.copy()
        _relax(ev, a, cur)
        _relax_reference(ev, b, cur)
        assert np.array_equal(a, b)
        moved += int((a != w).sum())
    assert moved > 0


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
