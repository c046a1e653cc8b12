"""geometry.rotations and geometry.frames: the one home of quaternions, the geodesic angle,
angle wrapping and insertion-frame changes — pinned to the formulas the estimation and
the benches have always used (their outputs depend on the exact arithmetic)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from needlenav.geometry import frames, rotations


def _quat(rotvec):
    q = Rotation.from_rotvec(rotvec).as_quat()
    return np.array([q[3], q[0], q[1], q[2]])


@pytest.mark.parametrize("angle", [0.0, 1.0, 30.0, 90.0, 179.0, 180.0])
def test_orientation_error_is_the_angle_of_the_relative_rotation(angle):
    a = _quat([0.3, -0.2, 0.5])
    rel = _quat(np.radians(angle) * np.array([0.0, 0.6, 0.8]))
    b = rotations.rotation_to_quaternion(rotations.quaternion_to_matrix(a) @ rotations.quaternion_to_matrix(rel))
    assert rotations.orientation_error_deg(b, a) == pytest.approx(angle, abs=1e-6)
    assert rotations.orientation_error_deg(-b, 3.0 * a) == pytest.approx(angle, abs=1e-6)  # sign, norm


def test_orientation_error_keeps_the_formula_of_the_estimation_metrics():
    # 2 acos(|<e, t>| / (|e| |t|)), the division after the dot product (the formula behind
    # every bench CSV); normalising first (the report's former copy) rounds differently
    e = np.array([0.9, 0.1, -0.3, 0.2])
    t = np.array([0.8, 0.2, -0.25, 0.3])
    dot = abs(float(np.sum(e * t)) / (np.linalg.norm(e) * np.linalg.norm(t)))
    assert rotations.orientation_error_deg(e, t) == np.rad2deg(2.0 * np.arccos(dot))
    from needlenav.estimation import metrics

    assert metrics.orientation_error_deg is rotations.orientation_error_deg


def test_wrap_deg_into_the_half_open_interval_with_the_metrics_formula():
    a = np.array([190.0, -190.0, 180.0, -180.0, 0.0, 540.0, -540.0, 359.5, 0.1, np.nan])
    w = rotations.wrap_deg(a)
    np.testing.assert_array_equal(w[:-1], [-170.0, 170.0, 180.0, 180.0, 0.0, 180.0, 180.0, -0.5,
                                           (0.1 + 180.0) % 360.0 - 180.0])
    assert np.isnan(w[-1])
    # the shift-then-fold formula: a tiny positive angle stays +0.0 (folding the negated
    # angle, the report's former copy, gave -0.0, and -79.89999999999998 at 1000.1)
    assert not np.signbit(rotations.wrap_deg(1e-20))
    assert rotations.wrap_deg(1000.1) == -79.90000000000009


@settings(max_examples=200, deadline=None)
@given(st.floats(-1e4, 1e4, allow_nan=False))
def test_wrap_deg_lands_in_range_and_differs_by_whole_turns(a):
    w = float(rotations.wrap_deg(a))
    assert -180.0 < w <= 180.0
    assert math.isclose(math.remainder(a - w, 360.0), 0.0, abs_tol=1e-9)


def test_quaternions_and_matrices_round_trip_with_w_non_negative():
    R = Rotation.random(50, random_state=1).as_matrix().reshape(5, 10, 3, 3)
    q = rotations.rotation_to_quaternion(R)
    assert q.shape == (5, 10, 4) and np.all(q[..., 0] >= 0)
    np.testing.assert_allclose(rotations.quaternion_to_matrix(q), R, atol=1e-12)
    np.testing.assert_allclose(rotations.quaternion_to_matrix(-2.0 * q), R, atol=1e-12)


def test_the_compiled_quaternions_are_scipys_on_rotation_matrices():
    from scipy.spatial.transform import Rotation

    R = Rotation.random(5000, random_state=3).as_matrix()
    # the four branches of Markley's method: large trace, and each diagonal entry largest
    R[:4] = [np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])]
    ref = Rotation.from_matrix(R).as_quat()
    ref = np.concatenate([ref[:, 3:], ref[:, :3]], axis=1)
    ref[ref[:, 0] < 0] *= -1.0
    got = rotations.rotation_to_quaternion(R)
    # q and -q are one rotation: compare up to the sign where w = 0
    same = np.minimum(np.abs(got - ref).max(axis=1), np.abs(got + ref).max(axis=1))
    assert np.max(same) < 1e-15 * 10
    assert np.all(got[:, 0] >= 0) and np.allclose(np.linalg.norm(got, axis=1), 1.0, atol=1e-15)
    assert rotations.rotation_to_quaternion(R[:6].reshape(2, 3, 3, 3)).shape == (2, 3, 4)


def test_an_undefined_quaternion_gives_an_undefined_matrix():
    q = np.array([[np.nan] * 4, [0.0] * 4, [1.0, 0.0, 0.0, 0.0]])
    R = rotations.quaternion_to_matrix(q)
    assert np.isnan(R[:2]).all() and np.array_equal(R[2], np.eye(3))


def test_elementary_rotations_and_small_products():
    a = 0.7
    for f, axis in ((rotations.rot_x, "x"), (rotations.rot_y, "y"), (rotations.rot_z, "z")):
        np.testing.assert_allclose(f(a), Rotation.from_euler(axis, a).as_matrix(), atol=1e-15)
    rng = np.random.default_rng(2)
    A, B, v = rng.normal(size=(3, 3)), rng.normal(size=(3, 3)), rng.normal(size=3)
    np.testing.assert_allclose(rotations.mm3(A, B), A @ B, atol=1e-14)
    np.testing.assert_allclose(rotations.mv3(A, v), A @ v, atol=1e-14)
    np.testing.assert_allclose(rotations.skew(v) @ B[0], np.cross(v, B[0]), atol=1e-14)


def _frame(seed):
    M = np.eye(4)
    M[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    M[:3, 3] = np.random.default_rng(seed).normal(size=3) * 50.0
    return M


def test_frame_changes_are_the_insertion_frame_einsums_bit_for_bit():
    # the filters' outputs depend on this arithmetic: one einsum each, as they were written
    rng = np.random.default_rng(3)
    for seed in range(5):
        M = _frame(seed)
        Rm, tm = M[:3, :3], M[:3, 3]
        p = rng.normal(size=(101, 4, 3)) * 100.0
        F = rng.normal(size=(101, 4, 3, 3))
        assert np.array_equal(frames.apply_transform(M, p), np.einsum("ij,tnj->tni", Rm, p) + tm)
        assert np.array_equal(frames.apply_inverse_transform(M, p), np.einsum("ji,tnj->tni", Rm, p - tm))
        assert np.array_equal(frames.rotate_vectors(M, p), np.einsum("ij,tnj->tni", Rm, p))
        assert np.array_equal(frames.rotate_frames_inverse(M, F), np.einsum("ji,tnjk->tnik", Rm, F))
        assert np.array_equal(frames.rotate_frames_inverse(M, F[:, 0]), np.einsum("ji,tjk->tik", Rm, F[:, 0]))
        np.testing.assert_allclose(frames.apply_inverse_transform(M, frames.apply_transform(M, p)), p, atol=1e-9)
