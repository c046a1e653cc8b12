"""The 11-state sPBN EKF: accuracy on simulated insertions, frames, missing samples, k1, roll."""

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from needlenav.estimation import metrics
from needlenav.estimation.needles.spbn import model as sm
from needlenav.estimation.needles.spbn.ekf import SpbnEKF, run_reference
from needlenav.estimation.needles.spbn.geometric import run_geometric_spbn
from needlenav.estimation.needles.spbn.simulate import simulate_spbn


def _errors(sim, params=None):
    est = SpbnEKF(params or sim.params).run(sim.log)
    depth = sim.log.lengths.min(axis=1)
    et = metrics.position_error(est.position, sim.truth.position)
    roll = np.abs(metrics.roll_error_deg(est.roll_deg, sim.truth.roll_deg))
    return est, depth, et, roll


def test_compiled_filter_equals_the_python_reference_filter():
    sim = simulate_spbn("p1", 0.14, 3, length_mm=20.0, drop_fraction=0.1)
    params = dataclasses.replace(sim.params, coupling_deg=0.0)
    xs, _, _ = SpbnEKF(params).run_states(sim.log)
    np.testing.assert_allclose(xs, run_reference(params, sim.log), rtol=1e-7, atol=1e-9)


def test_accuracy_at_the_largest_noise_meets_the_thesis_yardsticks():
    ets, rolls = [], []
    for j, p in enumerate(("p1", "p2", "p3", "p4")):
        sim = simulate_spbn(p, 0.28, 40 + j)
        _, depth, et, roll = _errors(sim)
        ets.append(et[depth >= 10])
        rolls.append(roll[depth >= 10])
    assert np.median(np.concatenate(ets)) <= 0.15
    assert np.percentile(np.concatenate(ets), 95) < 1.0
    assert np.percentile(np.concatenate(rolls), 95) <= 5.0


def test_the_filter_beats_the_geometric_baseline_in_roll():
    sim = simulate_spbn("p4", 0.14, 8)
    _, depth, _, roll = _errors(sim)
    geo = run_geometric_spbn(sim.log, sim.params)
    groll = np.abs(metrics.roll_error_deg(geo.track.roll_deg, sim.truth.roll_deg))
    m = (depth >= 10)[:, None] & geo.defined
    assert np.median(roll[m]) < np.median(groll[m])


def test_rotated_and_shifted_tracker_frame_gives_the_same_errors():
    rot = Rotation.from_euler("zyx", [35, -20, 60], degrees=True).as_matrix()
    M = np.eye(4)
    M[:3, :3] = rot
    M[:3, 3] = [120.0, -45.0, 300.0]
    a = simulate_spbn("p2", 0.21, 9)
    b = simulate_spbn("p2", 0.21, 9, insertion_frame=M)
    # the tracker-frame data really differ
    assert np.abs(a.log.sensors - b.log.sensors).max() > 10.0
    ea, _, eta, ra = _errors(a)
    eb, _, etb, rb = _errors(b)
    np.testing.assert_allclose(eta, etb, atol=1e-6)
    np.testing.assert_allclose(ra, rb, atol=1e-5)
    oa = metrics.orientation_error_deg(ea.quaternion, a.truth.quaternion)
    ob = metrics.orientation_error_deg(eb.quaternion, b.truth.quaternion)
    np.testing.assert_allclose(oa, ob, atol=1e-4)


def test_missing_samples_are_skipped_without_losing_accuracy():
    sim = simulate_spbn("p3", 0.14, 10, drop_fraction=0.3)
    assert (~sim.log.valid).mean() > 0.2
    est, depth, et, roll = _errors(sim)
    assert np.all(np.isfinite(est.position)) and np.all(np.isfinite(est.pos_std_mm))
    assert np.median(et[depth >= 10]) < 0.15
    assert np.percentile(roll[depth >= 10], 95) < 5.0


def test_steering_coefficient_is_learnt_from_a_wrong_initial_guess():
    sim = simulate_spbn("p3", 0.14, 11)  # true k1 = 9.25e-4
    params = dataclasses.replace(sim.params, k=1.85e-4)
    est, depth, et, _ = _errors(sim, params)
    k_final = est.extras["k1_per_mm2"][-1]
    assert k_final == pytest.approx(9.25e-4, rel=0.1)
    assert np.median(et[depth >= 30]) < 0.15


def test_wrong_initial_roll_of_30_degrees_converges_within_10_mm():
    convs = []
    for j, p in enumerate(("p1", "p2", "p3", "p4")):
        sim = simulate_spbn(p, 0.07, 60 + j)
        params = dataclasses.replace(sim.params, initial_roll_deg=30.0)
        x0 = SpbnEKF(params).inputs(sim.log)[5]
        assert np.rad2deg(x0[sm.IPHI_A]) == pytest.approx(30.0)  # it really starts wrong
        _, depth, _, roll = _errors(sim, params)
        convs += [metrics.convergence_length(depth, roll[:, i]) for i in range(2)]
    assert max(convs) <= 10.0


def test_position_std_reflects_the_covariance():
    sim = simulate_spbn("p1", 0.28, 12, length_mm=30.0)
    est = SpbnEKF(sim.params).run(sim.log)
    std = est.pos_std_mm
    assert np.all(std > 0)
    assert std[-1].max() < std[0].max() * 50  # bounded
    assert std[-1].max() < 0.5


def test_our_filter_with_the_coupling_off_still_tracks_position():
    sim = simulate_spbn("p2", 0.07, 13)
    params = dataclasses.replace(sim.params, coupling_deg=0.0)
    _, depth, et, _ = _errors(sim, params)
    assert np.median(et[depth >= 10]) < 0.1
