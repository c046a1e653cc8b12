"""Unscented Kalman filter: the generic core (weights, transform, masked update, angles,
gating, PD repair) and the pose filters on both needle models."""

import dataclasses
import math

import numpy as np
import pytest

from needlenav.estimation import metrics
from needlenav.estimation.filters.kalman import update_step
from needlenav.estimation.filters.ukf import (
    UnscentedKalmanFilter,
    angle_mean,
    angle_residual,
    predict_from_sigma,
    sigma_points,
    sigma_weights,
    update_from_sigma,
    weighted_mean,
)


def _spd(n, rng, scale=1.0):
    A = rng.normal(size=(n, n))
    return scale * (A @ A.T + n * np.eye(n))


@pytest.mark.parametrize("alpha, beta, kappa", [(1.0, 2.0, 0.0), (0.5, 2.0, 0.0), (1.0, 0.0, 1.0)])
def test_unscented_transform_is_exact_for_a_linear_map(alpha, beta, kappa):
    rng = np.random.default_rng(1)
    n = 5
    w = sigma_weights(n, alpha, beta, kappa)
    assert math.isclose(w.Wm.sum(), 1.0, abs_tol=1e-12)
    x, P, Q = rng.normal(size=n), _spd(n, rng), _spd(n, rng, 0.01)
    F = rng.normal(size=(n, n))
    X, rep = sigma_points(x, P, w.c, np.zeros(n, dtype=bool))
    assert not rep
    xm, Pm = predict_from_sigma(X @ F.T, w.Wm, w.Wc, Q, np.zeros(n, dtype=bool))
    np.testing.assert_allclose(xm, F @ x, atol=1e-10)
    # the covariance is exact for a linear map whatever beta (the beta term multiplies a zero deviation)
    np.testing.assert_allclose(Pm, F @ P @ F.T + Q, rtol=1e-9, atol=1e-9)


def test_update_with_linear_h_equals_the_kalman_update_on_present_rows():
    rng = np.random.default_rng(2)
    n, m = 4, 6
    w = sigma_weights(n)
    x, P = rng.normal(size=n), _spd(n, rng, 0.1)
    H = rng.normal(size=(m, n))
    R = np.diag(rng.uniform(0.01, 0.1, m))
    z = H @ x + rng.normal(scale=0.1, size=m)
    valid = np.array([True, False, True, True, False, True])
    ang = np.zeros(n, dtype=bool)
    X, _ = sigma_points(x, P, w.c, ang)
    xu, Pu = x.copy(), P.copy()
    d2u = update_from_sigma(xu, Pu, X, X @ H.T, z, R, valid, w.Wm, w.Wc, ang, np.zeros(m, dtype=bool), 0.0)
    xk, Pk = x.copy(), P.copy()
    d2k = update_step(xk, Pk, z, H @ x, H, R, valid, np.zeros(m, dtype=bool), 0.0)
    np.testing.assert_allclose(xu, xk, atol=1e-10)
    np.testing.assert_allclose(Pu, Pk, atol=1e-10)
    assert math.isclose(d2u, d2k, rel_tol=1e-9)


def test_no_present_row_leaves_the_state_alone_and_gating_rejects_an_outlier():
    n, m = 3, 3
    w = sigma_weights(n)
    x, P = np.zeros(n), np.eye(n) * 0.01
    X, _ = sigma_points(x, P, w.c, np.zeros(n, dtype=bool))
    R = np.eye(m) * 0.01
    x1, P1 = x.copy(), P.copy()
    assert update_from_sigma(x1, P1, X, X.copy(), np.ones(m), R, np.zeros(m, dtype=bool), w.Wm, w.Wc,
                             np.zeros(n, dtype=bool), np.zeros(m, dtype=bool), 0.0) == 0.0
    np.testing.assert_array_equal(x1, x)
    d2 = update_from_sigma(x1, P1, X, X.copy(), np.full(m, 5.0), R, np.ones(m, dtype=bool), w.Wm, w.Wc,
                           np.zeros(n, dtype=bool), np.zeros(m, dtype=bool), 16.0)
    assert d2 > 16.0
    np.testing.assert_array_equal(x1, x)
    np.testing.assert_array_equal(P1, P)


def test_angle_states_average_across_the_wrap():
    ang = np.array([True, False])
    X = np.array([[math.pi - 0.1, 1.0], [-math.pi + 0.1, 3.0]])
    m = weighted_mean(X, np.array([0.5, 0.5]), ang)
    assert abs(abs(m[0]) - math.pi) < 1e-12 and m[1] == pytest.approx(2.0)
    hook = angle_mean(ang)
    assert abs(abs(hook(X, np.array([0.5, 0.5]))[0]) - math.pi) < 1e-12
    r = angle_residual(ang)(np.array([math.pi - 0.1, 0.0]), np.array([-math.pi + 0.1, 0.0]))
    assert r[0] == pytest.approx(-0.2)


def test_an_indefinite_covariance_is_repaired_not_silently_used():
    x = np.zeros(3)
    P = np.diag([1.0, -1e-3, 1.0])
    X, repaired = sigma_points(x, P, 3.0, np.zeros(3, dtype=bool))
    assert repaired and np.all(np.isfinite(X))


def test_class_tracks_a_wrapping_angle_with_the_residual_hook():
    # a heading turning at 0.3 rad per step, observed through (cos, sin) — crosses +-pi many times
    rng = np.random.default_rng(4)
    ang = np.array([True, False])
    ukf = UnscentedKalmanFilter(2, 2, [0.0, 0.3], np.diag([0.1, 0.01]), np.diag([1e-4, 1e-6]), 0.01 ** 2,
                                residual_x=angle_residual(ang), mean_x=angle_mean(ang))
    th, err = 0.0, []
    for _ in range(200):
        th = (th + 0.3 + math.pi) % (2 * math.pi) - math.pi
        ukf.predict(None, lambda x, u: np.array([x[0] + x[1], x[1]]))
        ukf.update(np.array([math.cos(th), math.sin(th)]) + rng.normal(scale=0.01, size=2),
                   lambda x: np.array([math.cos(x[0]), math.sin(x[0])]))
        err.append(abs((ukf.x[0] - th + math.pi) % (2 * math.pi) - math.pi))
    assert max(err[20:]) < 0.05 and ukf.x[1] == pytest.approx(0.3, abs=0.01)


def _spbn(profile="p2", sigma=0.21, seed=11, length=45.0):
    from needlenav.estimation.needles.spbn.simulate import simulate_spbn
    return simulate_spbn(profile, sigma, seed, length_mm=length)


def _errors(sim, track, skip=10.0):
    depth = sim.log.lengths.min(axis=1)
    late = depth - depth[0] >= skip
    et = metrics.position_error(track.position, sim.truth.position)[late]
    roll = np.abs(metrics.roll_error_deg(track.roll_deg, sim.truth.roll_deg))[late]
    return float(np.median(et)), float(np.percentile(roll, 95))


def test_spbn_ukf_matches_the_ekf_accuracy():
    from needlenav.estimation.registry import make_filter

    sim = _spbn()
    et_u, roll_u = _errors(sim, make_filter(sim.params, "ukf").run(sim.log))
    et_e, roll_e = _errors(sim, make_filter(sim.params, "ekf").run(sim.log))
    assert et_u < 0.15 and roll_u < 5.0
    assert et_u <= 1.3 * et_e + 0.01 and roll_u <= 1.3 * roll_e + 0.5


def test_spbn_ukf_converges_from_a_wrong_initial_roll():
    from needlenav.estimation.registry import make_filter

    sim = _spbn("p1", 0.14, 12, 60.0)
    wrong = dataclasses.replace(sim.params, initial_roll_deg=30.0)
    tr = make_filter(wrong, "ukf").run(sim.log)
    depth = sim.log.lengths.min(axis=1)
    roll = np.abs(metrics.roll_error_deg(tr.roll_deg, sim.truth.roll_deg))
    assert max(metrics.convergence_length(depth, roll[:, i]) for i in range(2)) <= 15.0


def test_pbn4_ukf_tracks_the_four_segments():
    from needlenav.estimation.needles.pbn4.simulate import simulate
    from needlenav.estimation.registry import get_model, make_filter

    sim = simulate("helix", 0.14, 5, length_mm=30.0)
    assert get_model("pbn4").n_segments == 4
    tr = make_filter(sim.params, "ukf").run(sim.log)
    et, roll = _errors(sim, tr)
    assert tr.position.shape[1] == 4 and et < 0.15 and roll < 6.0
    assert {"rejected", "low_confidence", "nis", "frozen"} <= set(tr.extras)


def test_ukf_output_is_independent_of_the_tracker_frame():
    from scipy.spatial.transform import Rotation

    from needlenav.estimation.needles.spbn.simulate import simulate_spbn
    from needlenav.estimation.registry import make_filter

    M = np.eye(4)
    M[:3, :3] = Rotation.from_euler("xyz", [20, -35, 50], degrees=True).as_matrix()
    M[:3, 3] = [12.0, -40.0, 7.5]
    a = simulate_spbn("p3", 0.14, 21, length_mm=30.0)
    b = simulate_spbn("p3", 0.14, 21, length_mm=30.0, insertion_frame=M)
    ea = _errors(a, make_filter(a.params, "ukf").run(a.log))
    eb = _errors(b, make_filter(b.params, "ukf").run(b.log))
    np.testing.assert_allclose(ea, eb, rtol=1e-6, atol=1e-8)
