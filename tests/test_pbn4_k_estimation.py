"""The four-segment EKF estimates the steering coefficient on line (state ln k)."""

import dataclasses

import numpy as np
import pytest

from needlenav.errors import BadInputError
from needlenav.estimation import metrics as me
from needlenav.estimation.mismatch import Mismatch
from needlenav.estimation.needles.pbn4 import defaults as pd
from needlenav.estimation.needles.pbn4 import ekf as pe
from needlenav.estimation.needles.pbn4.simulate import simulate
from needlenav.estimation.registry import make_filter


def _roll95_et(sim, track):
    after = sim.log.lengths.min(axis=1) >= 10.0
    et = me.position_error(track.position, sim.truth.position)[after]
    re = np.abs(me.roll_error_deg(track.roll_deg, sim.truth.roll_deg))[after]
    return np.percentile(re, 95), np.median(et)


@pytest.mark.parametrize("factor", [0.5, 2.0])
def test_k_is_learned_and_the_pose_stays_accurate_when_the_truth_steers_differently(factor):
    sim = simulate("helix", 0.14, 21, length_mm=60.0, mismatch=Mismatch(steering=factor))
    est = make_filter(sim.params, "ekf").run(sim.log)
    fixed = make_filter(sim.params, "ekf-fixed-k").run(sim.log)
    assert est.extras["k_per_mm2"][-1] / sim.params.k == pytest.approx(factor, rel=0.1)
    roll_k, et_k = _roll95_et(sim, est)
    roll_f, et_f = _roll95_et(sim, fixed)
    assert et_k < 0.5 * et_f
    assert roll_k <= 5.0


def test_without_mismatch_k_stays_at_its_value_and_the_fixed_k_filter_agrees():
    sim = simulate("planar-c", 0.14, 22, length_mm=60.0)
    est = make_filter(sim.params, "ekf").run(sim.log)
    fixed = make_filter(sim.params, "ekf-fixed-k").run(sim.log)
    kr = est.extras["k_per_mm2"][sim.log.lengths.min(axis=1) >= 10.0] / sim.params.k
    assert np.median(kr) == pytest.approx(1.0, abs=0.05) and np.percentile(np.abs(kr - 1.0), 90) < 0.25
    (rk, ek), (rf, ef) = _roll95_et(sim, est), _roll95_et(sim, fixed)
    assert ek <= ef + 0.01 and rk <= rf + 0.5


def test_ln_k_jacobians_match_finite_differences_and_the_reference_filter():
    sim = simulate("helix", 0.14, 23, length_mm=8.0)
    f = pe.make_ekf(sim.params, estimate_k=True)
    assert f.n_state == 17 and f.ik == 16
    np.testing.assert_allclose(f.run_states(sim.log)[0], pe.run_reference(f, sim.log), atol=1e-8)
    x, _, _ = f.run_states(sim.log)
    x = x[-1].copy()
    x[pe.pm.IDV], x[pe.pm.IDH] = 4.0, -3.0
    L = sim.log.lengths[-1]
    xn, F = pe.step_full(x, L + 0.1, L, 0.1, np.exp(x[16]), f.eps, 15, 16)
    h = 1e-6
    xp = x.copy()
    xp[16] += h
    xnp, _ = pe.step_full(xp, L + 0.1, L, 0.1, np.exp(xp[16]), f.eps, 15, 16)
    np.testing.assert_allclose((xnp - xn) / h, F[:, 16], atol=1e-7)
    H = np.zeros((12, 17))
    G = np.zeros((12, 17))
    hx = pe.pm.measurement_and_tip_jacobians(x[:15], np.exp(x[16]), f.eps, f.offsets, H, G)
    pe.k_columns(x, f.eps, H, G, 16)
    hp = pe.pm.measurement(xp[:15], np.exp(xp[16]), f.eps, f.offsets)
    np.testing.assert_allclose((hp - hx) / h, H[:, 16], atol=1e-6)


def test_qp_and_p0_per_state_take_15_16_or_17_values():
    sim = simulate("planar-c", 0.14, 24, length_mm=5.0)
    for n in (15, 16, 17):
        p = dataclasses.replace(sim.params, Qp=np.full(n, 1e-6), P0=np.full(n, 1e-4))
        f = pe.make_ekf(p, estimate_k=True)
        assert np.diag(f.Q)[16] == (1e-6 if n == 17 else pd.LOGK_QP)
        assert f.P0_diag[16] == (1e-4 if n == 17 else pd.LOGK_P0)
    with pytest.raises(BadInputError, match="17"):
        pe.make_ekf(dataclasses.replace(sim.params, Qp=np.full(18, 1e-6)), estimate_k=True)
    with pytest.raises(BadInputError, match="must be > 0"):
        make_filter(dataclasses.replace(sim.params, k=0.0), "ekf")
