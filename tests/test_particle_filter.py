"""Particle filter: systematic resampling, ESS, likelihood, seeding, angles; the pose PF."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from needlenav.estimation.filters.particle import (
    ParticleFilter,
    effective_sample_size,
    gaussian_loglik_update,
    normalise_log_weights,
    systematic_resample,
)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0.0, 1.0), min_size=2, max_size=40), st.floats(0.0, 0.999999))
def test_systematic_resampling_copies_each_particle_floor_or_ceil_of_N_w_times(raw, u0):
    w = np.asarray(raw) + 1e-9
    w /= w.sum()
    N = w.size
    idx = systematic_resample(w, u0)
    counts = np.bincount(idx, minlength=N)
    assert counts.sum() == N and np.all(np.diff(idx) >= 0)
    assert np.all(counts >= np.floor(N * w) - 1) and np.all(counts <= np.ceil(N * w) + 1)


def test_effective_sample_size_limits():
    assert effective_sample_size(np.full(50, 1 / 50)) == pytest.approx(50.0)
    w = np.zeros(50)
    w[3] = 1.0
    assert effective_sample_size(w) == pytest.approx(1.0)
    assert np.all(np.isfinite(normalise_log_weights(np.array([-1e4, -1e4 - 1.0]))))


def test_loglik_update_is_the_gaussian_log_density_up_to_a_constant():
    from scipy.stats import multivariate_normal

    rng = np.random.default_rng(0)
    Z = rng.normal(size=(20, 3))
    z = rng.normal(size=3)
    R = np.array([[0.5, 0.1, 0.0], [0.1, 0.4, 0.05], [0.0, 0.05, 0.3]])
    logw = np.zeros(20)
    gaussian_loglik_update(logw, Z, z, R, np.ones(3, dtype=bool), 0.0)
    ref = np.array([multivariate_normal(Z[i], R).logpdf(z) for i in range(20)])
    np.testing.assert_allclose(logw - logw[0], ref - ref[0], atol=1e-10)
    # a missing row is ignored, not treated as a measurement
    lw2 = np.zeros(20)
    gaussian_loglik_update(lw2, Z, np.array([z[0], 1e6, z[2]]), R, np.array([True, False, True]), 0.0)
    ref2 = np.array([multivariate_normal(Z[i, [0, 2]], R[np.ix_([0, 2], [0, 2])]).logpdf(z[[0, 2]]) for i in range(20)])
    np.testing.assert_allclose(lw2 - lw2[0], ref2 - ref2[0], atol=1e-10)


def test_gate_leaves_the_weights_unchanged_for_an_outlier():
    Z = np.random.default_rng(1).normal(scale=0.1, size=(100, 2))
    logw = np.zeros(100)
    d2 = gaussian_loglik_update(logw, Z, np.array([10.0, 0.0]), np.eye(2) * 0.01, np.ones(2, dtype=bool), 16.0)
    assert d2 > 16.0 and np.all(logw == 0.0)


def _random_walk_pf(seed):
    rng = np.random.default_rng(100)
    truth = np.cumsum(rng.normal(scale=0.1, size=60))
    zs = truth + rng.normal(scale=0.2, size=60)
    pf = ParticleFilter(np.random.default_rng(7).normal(scale=1.0, size=(3000, 1)), seed)
    kx, kp = 0.0, 1.0
    est, kal = [], []
    for z in zs:
        pf.predict(None, lambda X, u: X, np.array([[0.1]]))
        pf.update(np.array([z]), lambda X: X, np.array([[0.04]]))
        est.append(pf.estimate()[0][0])
        kp += 0.01
        k = kp / (kp + 0.04)
        kx, kp = kx + k * (z - kx), (1 - k) * kp
        kal.append(kx)
    return np.array(est), np.array(kal), pf


def test_pf_matches_the_kalman_filter_on_a_linear_gaussian_model_and_is_seeded():
    est, kal, pf = _random_walk_pf(5)
    assert np.max(np.abs(est - kal)) < 0.05 and pf.resamples > 0
    est2, _, _ = _random_walk_pf(5)
    est3, _, _ = _random_walk_pf(6)
    np.testing.assert_array_equal(est, est2)
    assert not np.array_equal(est, est3)


def test_pf_circular_estimate_across_the_wrap():
    X = np.concatenate([np.full((50, 1), math.pi - 0.05), np.full((50, 1), -math.pi + 0.05)])
    pf = ParticleFilter(X, 0, angle_states=[True])
    m, C = pf.estimate()
    assert abs(abs(m[0]) - math.pi) < 1e-9 and C[0, 0] < 0.01


def test_pose_pf_on_the_two_segment_needle_is_accurate_and_reproducible():
    from needlenav.estimation import metrics
    from needlenav.estimation.needles.spbn.simulate import simulate_spbn
    from needlenav.estimation.registry import make_filter

    sim = simulate_spbn("p4", 0.14, 31, length_mm=35.0)
    a = make_filter(sim.params, "pf", seed=3).run(sim.log)
    b = make_filter(sim.params, "pf", seed=3).run(sim.log)
    c = make_filter(sim.params, "pf", seed=4).run(sim.log)
    np.testing.assert_array_equal(a.position, b.position)
    assert not np.array_equal(a.roll_deg, c.roll_deg)
    late = sim.log.lengths.min(axis=1) >= 10.0
    et = metrics.position_error(a.position, sim.truth.position)[late]
    roll = np.abs(metrics.roll_error_deg(a.roll_deg, sim.truth.roll_deg))[late]
    assert np.median(et) < 0.15 and np.percentile(roll, 95) < 6.0
    assert np.all(np.isfinite(a.pos_std_mm)) and np.all(a.pos_std_mm > 0)


def test_estimate_command_seeds_the_particle_filter(tmp_path):
    from needlenav.cli import main

    sim_dir = tmp_path / "sim"
    assert main(["simulate", "--model", "spbn", "--profile", "p2", "--sigma", "0.14", "--seed", "2",
                 "--out", str(sim_dir)]) == 0
    # a short log keeps the test fast: the first 200 rows
    lines = (sim_dir / "log.csv").read_text().splitlines()[:201]
    (tmp_path / "short.csv").write_text("\n".join(lines) + "\n")
    outs = []
    for seed, name in ((5, "a"), (5, "b"), (6, "c")):
        out = tmp_path / f"{name}.csv"
        assert main(["estimate", "--params", str(sim_dir / "params.toml"), "--log", str(tmp_path / "short.csv"),
                     "--filter", "pf", "--seed", str(seed), "--out", str(out)]) == 0
        outs.append(out.read_text())
    assert outs[0] == outs[1] and outs[0] != outs[2]
    header = outs[0].splitlines()[0].split(",")
    assert header[:3] == ["t", "1_x", "1_y"] and header[-1] == "low_confidence"
