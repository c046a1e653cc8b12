"""The generic EKF core: textbook equations, Joseph form, missing rows, gating, angles, shapes."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from needlenav.errors import NeedlenavError
from needlenav.estimation.filters.kalman import (
    ExtendedKalmanFilter,
    mahalanobis,
    predict_step,
    update_step,
    wrap_angle,
)


def _spd(rng, n, scale=1.0):
    A = rng.normal(size=(n, n))
    return scale * (A @ A.T + n * np.eye(n))


def test_update_matches_textbook_kalman_equations():
    rng = np.random.default_rng(0)
    n, m = 4, 3
    x, P = rng.normal(size=n), _spd(rng, n)
    H, R, z = rng.normal(size=(m, n)), _spd(rng, m, 0.1), rng.normal(size=m)
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    x_ref = x + K @ (z - H @ x)
    P_ref = (np.eye(n) - K @ H) @ P
    xc, Pc = x.copy(), P.copy()
    d2 = update_step(xc, Pc, z, H @ x, H, R, np.ones(m, bool), np.zeros(m, bool), 0.0)
    np.testing.assert_allclose(xc, x_ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(Pc, P_ref, rtol=1e-8, atol=1e-10)
    assert d2 == pytest.approx((z - H @ x) @ np.linalg.solve(S, z - H @ x))
    assert mahalanobis(z - H @ x, S) == pytest.approx(np.sqrt(d2))


def test_predict_propagates_covariance_and_state():
    rng = np.random.default_rng(1)
    x, P, F, Q = rng.normal(size=3), _spd(rng, 3), rng.normal(size=(3, 3)), _spd(rng, 3, 0.01)
    xn = rng.normal(size=3)
    xc, Pc = x.copy(), P.copy()
    predict_step(xc, Pc, xn, F, Q)
    np.testing.assert_allclose(xc, xn)
    np.testing.assert_allclose(Pc, F @ P @ F.T + Q, rtol=1e-12)
    assert np.array_equal(Pc, Pc.T)


def test_missing_rows_equal_the_reduced_measurement():
    rng = np.random.default_rng(2)
    n = 5
    x, P = rng.normal(size=n), _spd(rng, n)
    H, R, z = rng.normal(size=(6, n)), _spd(rng, 6, 0.2), rng.normal(size=6)
    keep = np.array([True, True, False, True, False, True])
    x1, P1 = x.copy(), P.copy()
    update_step(x1, P1, z, H @ x, H, R, keep, np.zeros(6, bool), 0.0)
    x2, P2 = x.copy(), P.copy()
    Hs, Rs, zs = H[keep], R[np.ix_(keep, keep)], z[keep]
    update_step(x2, P2, zs, Hs @ x, Hs, Rs, np.ones(4, bool), np.zeros(4, bool), 0.0)
    np.testing.assert_allclose(x1, x2, rtol=1e-10)
    np.testing.assert_allclose(P1, P2, rtol=1e-10)
    x3, P3 = x.copy(), P.copy()
    assert update_step(x3, P3, z, H @ x, H, R, np.zeros(6, bool), np.zeros(6, bool), 0.0) == 0.0
    assert np.array_equal(x3, x) and np.array_equal(P3, P)


def test_gate_skips_an_outlier_and_keeps_the_state():
    x, P = np.zeros(2), np.eye(2)
    H, R = np.eye(2), np.eye(2) * 0.01
    z = np.array([100.0, 0.0])
    d2 = update_step(x, P, z, H @ x, H, R, np.ones(2, bool), np.zeros(2, bool), 9.0)
    assert d2 > 9.0 and np.array_equal(x, np.zeros(2)) and np.array_equal(P, np.eye(2))


def test_angle_residual_is_wrapped():
    x, P = np.array([np.pi - 0.05]), np.eye(1)
    z = np.array([-np.pi + 0.05])  # 0.1 rad away across the cut, not 2 pi - 0.1
    update_step(x, P, z, x.copy(), np.eye(1), np.eye(1), np.ones(1, bool), np.ones(1, bool), 0.0)
    assert wrap_angle(x[0] - (np.pi - 0.05)) == pytest.approx(0.05, abs=1e-9)
    assert wrap_angle(3 * np.pi) == pytest.approx(np.pi)
    assert wrap_angle(-np.pi) == pytest.approx(np.pi)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(1, 6), m=st.integers(1, 6))
def test_joseph_update_keeps_P_symmetric_psd_and_shrinks_it(seed, n, m):
    rng = np.random.default_rng(seed)
    x, P = rng.normal(size=n), _spd(rng, n)
    H, R, z = rng.normal(size=(m, n)), _spd(rng, m, 1e-3), rng.normal(size=m)
    P0 = P.copy()
    update_step(x, P, z, H @ x, H, R, np.ones(m, bool), np.zeros(m, bool), 0.0)
    assert np.array_equal(P, P.T)
    assert np.linalg.eigvalsh(P).min() > -1e-9
    assert np.linalg.eigvalsh(P0 - P).min() > -1e-7 * np.abs(P0).max()


def test_class_agrees_with_compiled_steps_and_keeps_prior_posterior():
    rng = np.random.default_rng(3)
    n, m = 3, 2
    F = np.array([[1, 0.1, 0], [0, 1, 0.1], [0, 0, 1.0]])
    H = rng.normal(size=(m, n))
    kf = ExtendedKalmanFilter(n, m, np.zeros(n), np.eye(n), 1e-3, [0.1, 0.2])
    x, P = np.zeros(n), np.eye(n)
    Q, R = np.eye(n) * 1e-3, np.diag([0.1, 0.2])
    for k in range(20):
        z = rng.normal(size=m)
        kf.predict(None, lambda x, u: F @ x, lambda x, u: F)
        predict_step(x, P, F @ x, F, Q)
        np.testing.assert_allclose(kf.x_prior, x)
        kf.update(z, lambda x: H @ x, lambda x: H)
        update_step(x, P, z, H @ x, H, R, np.ones(m, bool), np.zeros(m, bool), 0.0)
        np.testing.assert_allclose(kf.x_post, x, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(kf.P, P, rtol=1e-9, atol=1e-12)
    # NaN in z is a missing row
    before = kf.x.copy()
    kf.update(np.array([np.nan, np.nan]), lambda x: H @ x, lambda x: H)
    np.testing.assert_array_equal(kf.x, before)


def test_shape_errors_are_reported():
    with pytest.raises(NeedlenavError, match="P0"):
        ExtendedKalmanFilter(3, 2, np.zeros(3), np.eye(2), 1.0, 1.0)
    kf = ExtendedKalmanFilter(2, 1, np.zeros(2), np.eye(2), 0.0, 1.0)
    with pytest.raises(NeedlenavError, match="fx"):
        kf.predict(None, lambda x, u: np.zeros(3), lambda x, u: np.eye(2))
    with pytest.raises(NeedlenavError, match="H"):
        kf.update(np.zeros(1), lambda x: np.zeros(1), lambda x: np.eye(2))
