"""Vectorised clamped NURBS: basis, derivatives, curvature, length, resampling."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from needlenav.geometry.nurbs import NurbsCurve, basis_functions, curvature, knot_vector, rational_derivatives

CTRL = np.array([[0, 0, 0], [10, 5, 0], [20, -3, 2], [30, 0, 0], [40, 2, 1.0], [50, 0, 0]])


def quarter_circle():
    # rational quadratic arc of the unit circle (NURBS Book Ex. 7.1)
    return NurbsCurve(2, np.array([[1, 0, 0], [1, 1, 0], [0, 1, 0.0]]), np.array([1, np.sqrt(0.5), 1]),
                      np.array([0, 0, 0, 1, 1, 1.0]))


@settings(max_examples=40, deadline=None)
@given(st.integers(4, 9), st.integers(2, 4), st.integers(0, 10_000))
def test_basis_is_a_partition_of_unity_and_its_derivatives_sum_to_zero(n, p, seed):
    rng = np.random.default_rng(seed)
    pts = np.cumsum(rng.uniform(1, 5, (max(n, p + 1), 3)), axis=0)
    U = knot_vector(pts, p)
    B = basis_functions(U, p, np.linspace(0, 1, 53))
    assert np.allclose(B[0].sum(1), 1.0)
    assert np.all(B[0] >= -1e-12)
    assert np.allclose(B[1].sum(1), 0.0, atol=1e-8) and np.allclose(B[2].sum(1), 0.0, atol=1e-6)


def test_knot_vector_is_clamped_and_non_decreasing():
    U = knot_vector(CTRL, 3)
    assert len(U) == len(CTRL) + 4
    assert np.all(U[:4] == 0) and np.all(U[-4:] == 1) and np.all(np.diff(U) >= 0)


def test_too_few_control_points_for_the_degree_is_an_error():
    with pytest.raises(ValueError):
        knot_vector(CTRL[:3], 3)


def test_derivatives_match_finite_differences():
    c = NurbsCurve.clamped(CTRL, [1, 2, 0.5, 1.3, 0.7, 1])
    u = np.array([0.1, 0.37, 0.62, 0.9])
    h = 1e-4
    d = c.derivatives(u)
    fd1 = (c.evaluate(u + h) - c.evaluate(u - h)) / (2 * h)
    fd2 = (c.evaluate(u + h) - 2 * c.evaluate(u) + c.evaluate(u - h)) / h**2
    assert np.allclose(d[1], fd1, rtol=1e-5, atol=1e-4)
    assert np.allclose(d[2], fd2, rtol=1e-3, atol=1e-2)


def test_rational_arc_has_the_circle_curvature_and_length():
    q = quarter_circle()
    assert np.allclose(q.curvature(np.linspace(0, 1, 11)), 1.0, atol=1e-12)
    assert q.length() == pytest.approx(np.pi / 2, rel=1e-6)
    assert np.allclose(np.linalg.norm(q.evaluate(np.linspace(0, 1, 11)), axis=1), 1.0)


def test_curvature_is_not_the_second_derivative():
    q = quarter_circle()
    d = q.derivatives(np.array([0.3]))
    assert np.linalg.norm(d[2][0]) != pytest.approx(1.0, rel=0.05)
    assert curvature(d[1], d[2])[0] == pytest.approx(1.0)


def test_clamped_curve_passes_through_its_end_points_for_any_weights():
    rng = np.random.default_rng(3)
    for _ in range(5):
        c = NurbsCurve.clamped(CTRL, np.exp(rng.uniform(-2, 2, len(CTRL))))
        ends = c.evaluate(np.array([0.0, 1.0]))
        assert np.allclose(ends, CTRL[[0, -1]])


def test_population_evaluation_equals_one_curve_at_a_time():
    rng = np.random.default_rng(0)
    W = np.exp(rng.uniform(-1, 1, (7, len(CTRL))))
    U = knot_vector(CTRL, 3)
    u = np.linspace(0, 1, 31)
    D = rational_derivatives(basis_functions(U, 3, u), W, CTRL)
    for t in range(len(W)):
        single = NurbsCurve(3, CTRL, W[t], U).derivatives(u)
        assert np.allclose(D[:, t], single)


def test_arc_length_resampling_keeps_spacing_under_the_target():
    c = NurbsCurve.clamped(CTRL, [1, 3, 0.3, 2, 0.5, 1])
    pts = c.resample(0.5)
    gaps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    assert gaps.max() <= 0.5 + 1e-3
    assert gaps.min() > 0.3
    assert np.allclose(pts[[0, -1]], CTRL[[0, -1]])
    assert gaps.sum() == pytest.approx(c.length(), rel=1e-4)


def test_curve_round_trips_through_its_plan_json_dict():
    c = NurbsCurve.clamped(CTRL, [1, 2, 0.5, 1.3, 0.7, 1])
    d = c.to_dict()
    assert d["type"] == "nurbs" and d["degree"] == 3
    back = NurbsCurve.from_dict(d)
    u = np.linspace(0, 1, 9)
    assert np.allclose(back.evaluate(u), c.evaluate(u))


@pytest.mark.parametrize("degree", [1, 2, 3, 4])
def test_compiled_derivatives_equal_the_vectorised_reference(degree):
    """NurbsCurve.derivatives (A2.3 per u, compiled) = basis_functions + rational_derivatives, knots included."""
    from needlenav.geometry.nurbs import basis_functions, rational_derivatives

    rng = np.random.default_rng(degree)
    for _ in range(20):
        n = int(rng.integers(degree + 1, 14))
        P, w = rng.normal(size=(n, 3)) * 20, np.exp(rng.uniform(-1.5, 1.5, n))
        c = NurbsCurve.clamped(P, w, degree=degree)
        u = np.concatenate([[0.0, 1.0], rng.uniform(0, 1, 100), c.knots])
        ref = rational_derivatives(basis_functions(c.knots, degree, u, 2), w, P)[:, 0]
        scale = np.abs(ref).max(axis=(1, 2), keepdims=True) + 1.0
        assert np.all(np.abs(c.derivatives(u) - ref) <= 1e-12 * scale)
