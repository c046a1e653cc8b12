"""EM faults: injection (estimation.faults), gating that reports, frozen sensors,
confidence flags, re-acquisition (estimation.filters.monitoring and the sequential filters);
the covariance stays symmetric positive definite over 10^5 random steps; batch studies."""

import dataclasses

import numpy as np
import pytest
from numba import njit

from needlenav.errors import BadInputError
from needlenav.estimation import faults, metrics
from needlenav.estimation.filters import monitoring
from needlenav.estimation.filters.kalman import predict_step, update_step
from needlenav.estimation.filters.ukf import (
    cholesky_lower,
    predict_from_sigma,
    sigma_points,
    sigma_weights,
    update_from_sigma,
)
from needlenav.estimation.registry import make_filter


def _sim(profile="p2", sigma=0.21, seed=51, length=50.0):
    from needlenav.estimation.needles.spbn.simulate import simulate_spbn
    return simulate_spbn(profile, sigma, seed, length_mm=length)


def test_outliers_move_the_chosen_share_of_samples_by_the_magnitude():
    sim = _sim(length=110.0)
    log, mask = faults.inject_outliers(sim.log, 0.02, 5.0, 3)
    assert 0.01 < mask.mean() < 0.03
    d = np.linalg.norm(log.sensors - sim.log.sensors, axis=2)
    np.testing.assert_allclose(d[mask], 5.0, rtol=1e-9)
    assert np.all(d[~mask] == 0.0)
    again, mask2 = faults.inject_outliers(sim.log, 0.02, 5.0, 3)
    np.testing.assert_array_equal(mask, mask2)
    with pytest.raises(BadInputError):
        faults.inject_outliers(sim.log, 1.5)


@pytest.mark.parametrize("which", ["one", "all"])
def test_dropouts_come_in_stretches_and_keep_the_first_row(which):
    sim = _sim(length=110.0)
    log, mask = faults.inject_dropouts(sim.log, 0.05, 10, which, 4)
    assert 0.05 <= mask.mean() < 0.07 and not mask[0].any()
    assert np.all(~log.valid[mask]) and np.all(np.isnan(log.sensors[mask]))
    if which == "all":
        np.testing.assert_array_equal(mask[:, 0], mask[:, 1])
    runs = np.diff(np.flatnonzero(np.diff(np.concatenate([[0], mask[:, 0].astype(int), [0]]))))[::2]
    assert runs.min() >= 10 or which == "one"


def test_a_frozen_sensor_is_detected_and_a_still_needle_is_not():
    sim = _sim(length=30.0)
    log, mask = faults.inject_freeze(sim.log, 1, 100, 40)
    np.testing.assert_array_equal(monitoring.detect_frozen(log), mask)
    still = dataclasses.replace(log, lengths=np.zeros_like(log.lengths))  # encoders not moving
    assert not monitoring.detect_frozen(still).any()


def test_frozen_samples_are_dropped_and_counted_in_the_output():
    sim = _sim(length=30.0)
    log, mask = faults.inject_freeze(sim.log, 0, 120, 30)
    for kind in ("ekf", "ukf"):
        tr = make_filter(sim.params, kind).run(log)
        assert tr.extras["frozen"].sum() == mask.sum()
        late = sim.log.lengths.min(axis=1) >= 10
        assert np.median(metrics.position_error(tr.position, sim.truth.position)[late]) < 0.2


def _roll_p95(sim, tr):
    late = sim.log.lengths.min(axis=1) >= 10.0
    return float(np.percentile(np.abs(metrics.roll_error_deg(tr.roll_deg, sim.truth.roll_deg))[late], 95))


def test_gated_ekf_keeps_its_roll_under_two_percent_5mm_outliers():
    sim = _sim("p4", 0.28, 52, 110.0)
    gated = dataclasses.replace(sim.params, gate=float(monitoring.gate_threshold(6, 1e-3)))
    bad, mask = faults.inject_outliers(sim.log, 0.02, 5.0, 53)
    clean = _roll_p95(sim, make_filter(gated, "ekf").run(sim.log))
    tr = make_filter(gated, "ekf").run(bad)
    assert _roll_p95(sim, tr) <= 1.5 * clean
    # the rejections are reported: every row with an outlier is rejected
    rows_out = mask.any(axis=1)
    assert np.all(tr.extras["rejected"][rows_out] > 0)


@pytest.mark.parametrize("kind", ["ekf-gated", "ukf", "pf"])
def test_per_sensor_gates_reject_outliers_and_keep_clean_samples(kind):
    sim = _sim("p1", 0.14, 54, 40.0)
    bad, mask = faults.inject_outliers(sim.log, 0.05, 5.0, 55)
    filt = make_filter(sim.params, kind, 1)
    tr = filt.run(bad)
    assert tr.extras["rejected"].sum() >= 0.9 * mask.sum()
    assert tr.extras["rejected"].sum() <= mask.sum() + 0.01 * sim.log.valid.sum()


def test_a_filter_that_loses_track_flags_it_and_reacquires():
    sim = _sim("p1", 0.07, 56, 60.0)
    # the tracker frame jumps by 8 mm at row 300 (a coil knocked, a field distortion):
    # the gate rejects the new readings, then the filter must say so and re-acquire
    sensors = sim.log.sensors.copy()
    sensors[300:, :, 1] += 8.0
    log = dataclasses.replace(sim.log, sensors=sensors)
    filt = make_filter(sim.params, "ekf-gated")
    tr = filt.run(log)
    low = tr.extras["low_confidence"].astype(bool)
    assert low[300:330].any() and not low[:290].any()
    # re-acquisition frees the position only: the steering coefficient and heading survive
    xs, _, _ = make_filter(sim.params, "ekf-gated").run_states(log)
    from needlenav.estimation.needles.spbn import model as sm
    k1_true = sim.params.simulation["k1_true"]
    assert abs(xs[-1, sm.IK1] / k1_true - 1.0) < 0.5
    # after re-acquisition the estimate follows the (shifted) readings again
    res = np.abs(tr.position[-50:, :, 1] - (sim.truth.position[-50:, :, 1] + 8.0))
    assert np.median(res) < 1.0


def test_a_blind_stretch_is_flagged_low_confidence():
    sim = _sim("p2", 0.14, 57, 40.0)
    log = monitoring.drop_samples(sim.log, np.zeros_like(sim.log.valid) | (np.arange(len(sim.log)) >= 150)[:, None]
                              & (np.arange(len(sim.log)) < 200)[:, None])
    tr = make_filter(sim.params, "ekf").run(log)
    low = tr.extras["low_confidence"].astype(bool)
    assert low[175:200].all() and not low[:150].any()


def test_confidence_columns_flag_an_inconsistent_innovation_sequence():
    T = 200
    dof = np.full((T, 2), 3)
    d2 = np.full((T, 2), 3.0)
    d2[120:] = 30.0  # NIS ten times its expectation, accepted (gate off): model mismatch
    cols = monitoring.confidence_columns(np.linspace(0, 20, T), d2, dof, np.ones((T, 2), bool), None)
    low = cols["low_confidence"].astype(bool)
    assert not low[:120].any() and low[130:].all()


# --- covariance stays symmetric positive definite: 10^5 random steps, compiled ----------------

@njit(cache=True)
def _ekf_random_steps(seed, steps, n, m):
    np.random.seed(seed)
    x = np.zeros(n)
    P = np.eye(n)
    ang = np.zeros(m, dtype=np.bool_)
    worst = 0.0
    for s in range(steps):
        F = np.eye(n) + 0.3 * np.random.standard_normal((n, n))
        Q = np.diag(10.0 ** np.random.uniform(-9.0, -2.0, n))
        predict_step(x, P, F @ x, F, Q)
        H = np.random.standard_normal((m, n)) * 10.0 ** np.random.uniform(-2.0, 2.0)
        R = np.diag(10.0 ** np.random.uniform(-8.0, 0.0, m))
        valid = np.random.uniform(0.0, 1.0, m) > 0.3
        z = H @ x + np.random.standard_normal(m)
        gate = 16.0 if np.random.uniform(0.0, 1.0) < 0.5 else 0.0
        update_step(x, P, z, H @ x, H, R, valid, ang, gate)
        for i in range(n):
            for j in range(n):
                if P[i, j] != P[j, i]:
                    return -1.0, s
        _, ok = cholesky_lower(P)
        if not ok:
            return -2.0, s
        # keep the random walk bounded so the test checks rounding, not overflow
        tr = np.trace(P)
        if tr > 1e6:
            P /= tr
        worst = max(worst, tr)
    return worst, steps


@njit(cache=True)
def _ukf_random_steps(seed, steps, n, m, Wm, Wc, c):
    np.random.seed(seed)
    x = np.zeros(n)
    P = np.eye(n) * 0.1
    ang = np.zeros(n, dtype=np.bool_)
    ang[0] = True
    angz = np.zeros(m, dtype=np.bool_)
    repairs = 0
    for s in range(steps):
        X, rep = sigma_points(x, P, c, ang)
        repairs += rep
        Xf = X.copy()
        for i in range(X.shape[0]):  # a nonlinear map: rotation-like coupling of the states
            Xf[i, 0] = X[i, 0] + 0.1 * np.sin(X[i, 1])
            for j in range(1, n):
                Xf[i, j] = X[i, j] + 0.05 * np.cos(X[i, j - 1])
        Q = np.diag(10.0 ** np.random.uniform(-9.0, -3.0, n))
        x, P = predict_from_sigma(Xf, Wm, Wc, Q, ang)
        X, rep = sigma_points(x, P, c, ang)
        repairs += rep
        Z = np.empty((X.shape[0], m))
        for i in range(X.shape[0]):
            for a in range(m):
                Z[i, a] = np.sin(X[i, a % n]) + X[i, (a + 1) % n] ** 2 * 0.1
        R = np.diag(10.0 ** np.random.uniform(-6.0, -1.0, m))
        valid = np.random.uniform(0.0, 1.0, m) > 0.3
        z = Z[0] + 0.01 * np.random.standard_normal(m)
        update_from_sigma(x, P, X, Z, z, R, valid, Wm, Wc, ang, angz, 25.0)
        for i in range(n):
            for j in range(n):
                if P[i, j] != P[j, i]:
                    return -1, s
        _, ok = cholesky_lower(P)
        if not ok:
            P = np.eye(n) * 0.1  # counted below as a failure
            return -2, s
    return repairs, steps


def test_ekf_covariance_stays_symmetric_positive_definite_over_1e5_random_steps():
    worst, steps = _ekf_random_steps(7, 100_000, 6, 4)
    assert steps == 100_000 and worst > 0


def test_ukf_covariance_stays_symmetric_positive_definite_over_1e5_random_steps():
    w = sigma_weights(4)
    repairs, steps = _ukf_random_steps(8, 100_000, 4, 3, w.Wm, w.Wc, w.c)
    # no step needed the eigenvalue repair of sigma_points (a failure returns a negative code)
    assert steps == 100_000 and repairs == 0


# --- batch studies ------------------------------------------------------------------------

def test_batch_study_over_a_folder_writes_every_estimate_and_reports_bad_inputs(tmp_path):
    from needlenav.bench.estimation.batch import run_many, run_study, study_jobs
    from needlenav.cli import main
    from needlenav.io.estimate_csv import read_track

    for i, prof in enumerate(("p1", "p3")):
        assert main(["simulate", "--model", "spbn", "--profile", prof, "--seed", str(i),
                     "--out", str(tmp_path / f"ins{i}")]) == 0
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "params.toml").write_text((tmp_path / "ins0" / "params.toml").read_text())
    (tmp_path / "broken" / "log.csv").write_text("t,l1\n0,0\n")
    jobs = study_jobs(tmp_path, "ekf")
    res = run_study(jobs)
    assert [r.ok for r in res] == [False, True, True]
    assert "missing column" in res[0].error
    for r in res[1:]:
        tr = read_track(r.job.out_path)
        assert tr.position.shape == (r.rows, 2, 3) and "low_confidence" in tr.extras
    from needlenav.estimation.needles.spbn.simulate import simulate_spbn
    sims = [simulate_spbn("p1", 0.14, s, length_mm=20.0) for s in (1, 2)]
    tracks = run_many(sims[0].params, [s.log for s in sims], "ukf")
    assert len(tracks) == 2 and tracks[0].position.shape[0] == len(sims[0].log)
    with pytest.raises(BadInputError):
        study_jobs(tmp_path / "nowhere")


# --- the comparison section ------------------------------------------------------------------

def _row(method, cond, roll, et, sps, sigma=0.28):
    return {"model": "spbn", "method": method, "condition": cond, "case": "p1", "sigma_mm": sigma, "repetition": 0,
            "e_t_median_mm": et / 3, "e_t_p95_mm": et, "roll_median_deg": roll / 3, "roll_p95_deg": roll,
            "orientation_median_deg": 1.0, "convergence_mm": 5.0, "steps_per_s": sps, "rejected_fraction": 0.02,
            "low_confidence_fraction": 0.0, "defined_fraction": 1.0, "seconds_run": 0.1}


def test_default_filter_is_the_fastest_of_the_accurate_ones():
    from needlenav.bench.estimation import filters as comparison

    rows = []
    for cond in ("clean", "outliers", "wrong_roll", "dropouts", "5dof", "5dof_wrong_roll"):
        rows += [_row("ekf", cond, 2.6, 0.10, 30000), _row("ukf", cond, 2.5, 0.10, 3000),
                 _row("pf", cond, 3.5, 0.12, 300)]
    rows.append(_row("geometric", "clean", 40.0, 0.6, 4000))
    summ = comparison.summarise(rows)
    assert comparison.choose_default(summ)[0] == "ekf"
    # an EKF that breaks under outliers loses the default
    worse = [dict(r, roll_p95_deg=9.0) if r["method"] == "ekf" and r["condition"] == "outliers" else r for r in rows]
    assert comparison.choose_default(comparison.summarise(worse))[0] == "ukf"
    md = comparison.report_section(rows)
    assert "Default filter for spbn: ekf" in md and "| geometric |" in md and "5-DoF" in md
    crow = comparison.contract_rows(rows)
    assert {r["method"] for r in crow} == {"ukf", "pf"} and set(comparison.contract_summary(crow)) == {"ukf", "pf"}
