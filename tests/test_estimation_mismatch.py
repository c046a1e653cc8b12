"""Model mismatch (needlenav.estimation.mismatch): no mismatch leaves the simulators untouched;
each perturbation changes the truth as documented; the CONTRACTS §6 presets; the bench section."""

import hashlib
import math

import numpy as np
import pytest

from needlenav.errors import BadInputError
from needlenav.estimation import mismatch as mm
from needlenav.estimation.mismatch import (
    NONE,
    Mismatch,
    child_rng,
    draw,
    first_order_lag,
    from_dict,
    slip_walk,
)
from needlenav.estimation.needles.pbn4.simulate import integrate_rear_pose
from needlenav.estimation.needles.pbn4.simulate import simulate as simulate_pbn4
from needlenav.estimation.needles.spbn.simulate import K1_NOMINAL, integrate_planar, simulate_spbn

# sha256 (first 16 hex) of (t, lengths, sensors, valid, truth position, quaternion rounded to
# 12 decimals, roll) of today's simulators (before the mismatch argument existed), sigma 0.14,
# seed 5 (the quaternions rounded: their conversion became a compiled one equal to scipy's to
# 1e-16; the same digests with scipy's, checked on the commit before that change)
BEFORE = {("spbn", "p1"): "bb9480f25f3d562f", ("spbn", "p3"): "8fbaeec5feb764eb",
          ("pbn4", "planar-c"): "831cb33455c6b420", ("pbn4", "helix"): "7ecd3f5ae973f562"}


def _sim(model, profile, seed=5, sigma=0.14, **kw):
    return (simulate_spbn if model == "spbn" else simulate_pbn4)(profile, sigma, seed, **kw)


def _digest(sim):
    m = hashlib.sha256()
    for a in (sim.log.t, sim.log.lengths, sim.log.sensors, sim.log.valid, sim.truth.position,
              np.round(sim.truth.quaternion, 12) + 0.0, sim.truth.roll_deg):
        m.update(np.ascontiguousarray(a).tobytes())
    return m.hexdigest()[:16]


@pytest.mark.parametrize("model,profile", sorted(BEFORE))
def test_no_mismatch_gives_todays_insertion_bit_for_bit(model, profile):
    a = _sim(model, profile)
    b = _sim(model, profile, mismatch=Mismatch())
    assert _digest(a) == _digest(b) == BEFORE[(model, profile)]
    for x, y in ((a.log.sensors, b.log.sensors), (a.truth.position, b.truth.position), (a.truth.roll_deg, b.truth.roll_deg)):
        np.testing.assert_array_equal(x, y)
    assert "mismatch" not in a.params.simulation and a.params.simulation == b.params.simulation


@pytest.mark.parametrize("model,profile", [("spbn", "p1"), ("pbn4", "helix")])
@pytest.mark.parametrize("f", [0.5, 1.5])
def test_torsion_factor_scales_the_torsion_and_nothing_else(model, profile, f):
    a = _sim(model, profile, length_mm=60.0)
    b = _sim(model, profile, length_mm=60.0, mismatch=Mismatch(torsion=f))
    assert np.abs(a.truth.roll_deg).max() > 1.0 and np.abs(b.truth.roll_deg).max() < 60.0  # below phi_max
    np.testing.assert_allclose(b.truth.roll_deg, f * a.truth.roll_deg, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(a.log.lengths, b.log.lengths)
    assert b.params.simulation["mismatch"]["torsion"] == f and b.params.k == a.params.k


def test_steering_factor_is_the_truths_k_and_not_the_filters():
    a = simulate_spbn("p1", 0.1, 3, length_mm=40.0, mismatch=Mismatch(steering=2.0))
    b = simulate_spbn("p1", 0.1, 3, length_mm=40.0, k1=2.0 * K1_NOMINAL)
    np.testing.assert_array_equal(a.truth.position, b.truth.position)
    np.testing.assert_array_equal(a.log.sensors, b.log.sensors)
    assert a.params.k == K1_NOMINAL and b.params.k == 2.0 * K1_NOMINAL
    assert a.params.simulation["k1_true"] == 2.0 * K1_NOMINAL
    c = simulate_pbn4("planar-c", 0.1, 3, length_mm=40.0, mismatch=Mismatch(steering=0.5))
    d = simulate_pbn4("planar-c", 0.1, 3, length_mm=40.0, k=0.5 * 1.85e-4)
    np.testing.assert_allclose(c.truth.position, d.truth.position, rtol=0, atol=1e-12)
    assert c.params.k == 1.85e-4 and c.params.simulation["k_true"] == 0.5 * 1.85e-4


def test_curvature_factor_is_the_documented_sine():
    m = Mismatch(curvature_amplitude=0.25, curvature_period_mm=50.0, curvature_phase_rad=0.7)
    s = np.linspace(0, 110, 23)
    np.testing.assert_allclose(m.curvature_factor(s), 1 + 0.25 * np.sin(2 * np.pi * s / 50 + 0.7))
    assert m.curvature_factor(12.5) == pytest.approx(1 + 0.25 * math.sin(math.pi / 2 + 0.7))
    np.testing.assert_array_equal(NONE.curvature_factor(s), np.ones_like(s))


def test_depth_varying_curvature_enters_the_kinematics_as_k_of_s():
    # eps = 0, constant offset d: psi' = k(s) d, so psi(s) = k d (s - a P/(2 pi) [cos(2 pi s/P + p0) - cos p0])
    a, P, p0, k, d = 0.25, 50.0, 0.7, 3e-4, 5.0
    m = Mismatch(curvature_amplitude=a, curvature_period_mm=P, curvature_phase_rad=p0)
    t = np.arange(1101) / 10.0
    s = t.copy()
    psi_exact = k * d * (s - a * P / (2 * np.pi) * (np.cos(2 * np.pi * s / P + p0) - np.cos(p0)))
    psi = integrate_planar(t, s, np.full_like(t, d), k, 0.0, 10, m.curvature_factor)[:, 2]
    np.testing.assert_allclose(psi, psi_exact, rtol=1e-6, atol=1e-9)
    L = np.stack([s, s + d, s, s], axis=1)  # delta_H = l2 - l4 = d, delta_V = 0
    pose = integrate_rear_pose(L, k, 0.0, 4, m.curvature_factor)
    np.testing.assert_allclose(pose[:, 4], psi_exact, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(pose[:, 3], 0.0, atol=1e-15)


def test_slip_is_a_random_walk_with_the_given_sigma_per_root_mm_while_behind():
    T = 201
    s = np.linspace(0.0, 20.0, T)
    L = np.stack([s + 3.0, s], axis=1)  # segment 1 ahead throughout, segment 2 behind for 20 mm
    sigma = math.radians(0.15)
    ends = np.array([slip_walk(L, sigma, seed)[-1] for seed in range(3000)])
    assert np.all(ends[:, 0] == 0.0)  # the front never slips
    var = np.var(ends[:, 1])
    assert var == pytest.approx(sigma ** 2 * 20.0, rel=0.1)  # 3000 draws: ~2.6 % std error
    assert abs(np.mean(ends[:, 1])) < 4 * sigma * math.sqrt(20.0 / 3000)
    inc = np.diff(slip_walk(L, sigma, 1)[:, 1])
    assert np.corrcoef(inc[:-1], inc[1:])[0, 1] == pytest.approx(0.0, abs=0.2)  # independent increments


def test_simulators_add_the_slip_on_its_own_stream():
    m = Mismatch(slip_deg_per_sqrt_mm=0.15)
    a = simulate_spbn("p1", 0.1, 4, length_mm=60.0)
    b = simulate_spbn("p1", 0.1, 4, length_mm=60.0, mismatch=m)
    walk = np.degrees(slip_walk(a.log.lengths, math.radians(0.15), child_rng(4)))
    np.testing.assert_allclose(b.truth.roll_deg - a.truth.roll_deg, walk, atol=1e-9)
    assert np.abs(walk).max() > 0.1
    np.testing.assert_array_equal(a.log.valid, b.log.valid)
    # the same sensor noise: the readings differ only where the truth does
    c = simulate_pbn4("helix", 0.0, 4, length_mm=60.0)
    d = simulate_pbn4("helix", 0.0, 4, length_mm=60.0, mismatch=m)
    assert not np.allclose(c.truth.roll_deg, d.truth.roll_deg)
    np.testing.assert_array_equal(c.log.lengths, d.log.lengths)


def test_lag_is_first_order():
    tau = 0.5
    t = np.arange(0, 5.0, 0.1)
    u = np.where(t >= 1.0, 2.0, 0.0)  # a step (a ramp over the one sample interval 0.9-1.0 s)
    x = first_order_lag(t, u, tau)
    assert x[0] == 0.0 and np.all(np.diff(x) >= 0) and x[-1] < 2.0
    err = (u - x)[10:]
    np.testing.assert_allclose(err[1:] / err[:-1], math.exp(-0.1 / tau), rtol=1e-9)  # e^{-t/tau}
    ramp = first_order_lag(t, 1.5 * t, tau)
    # a ramp of speed v from rest: v tau (1 - e^{-t/tau}) behind, exactly (-> v tau)
    np.testing.assert_allclose(1.5 * t - ramp, 1.5 * tau * (1 - np.exp(-t / tau)), rtol=1e-9, atol=1e-12)


def test_lagged_needle_with_the_encoders_in_the_log():
    a = simulate_spbn("p1", 0.0, 2, length_mm=30.0)
    b = simulate_spbn("p1", 0.0, 2, length_mm=30.0, mismatch=Mismatch(lag_s=0.5))
    np.testing.assert_array_equal(a.log.lengths, b.log.lengths)
    lag = np.linalg.norm(a.truth.position[-1, 1] - b.truth.position[-1, 1])
    assert lag == pytest.approx(0.5, abs=0.01)  # 1 mm/s x 0.5 s behind the encoders
    c = simulate_pbn4("planar-c", 0.0, 2, length_mm=30.0)
    d = simulate_pbn4("planar-c", 0.0, 2, length_mm=30.0, mismatch=Mismatch(lag_s=0.5))
    np.testing.assert_array_equal(c.log.lengths, d.log.lengths)
    assert np.linalg.norm(c.truth.position[-1, 0] - d.truth.position[-1, 0]) == pytest.approx(0.5, abs=0.01)


@pytest.mark.parametrize("preset,steer,tors,slip,curv,lag", [
    ("nominal", (0.8, 1.2), (0.5, 1.5), 0.05, 0.15, 0.5), ("severe", (0.6, 1.4), (0.3, 2.0), 0.15, 0.30, 1.0)])
def test_presets_draw_within_their_ranges_and_are_deterministic(preset, steer, tors, slip, curv, lag):
    ms = [draw(preset, seed) for seed in range(300)]
    st = np.array([m.steering for m in ms])
    to = np.array([m.torsion for m in ms])
    ph = np.array([m.curvature_phase_rad for m in ms])
    assert steer[0] <= st.min() and st.max() <= steer[1] and st.max() - st.min() > 0.8 * (steer[1] - steer[0])
    assert tors[0] <= to.min() and to.max() <= tors[1] and to.max() - to.min() > 0.8 * (tors[1] - tors[0])
    assert 0 <= ph.min() and ph.max() < 2 * math.pi
    assert all(m.slip_deg_per_sqrt_mm == slip and m.curvature_amplitude == curv and m.lag_s == lag
               and m.curvature_period_mm == 50.0 for m in ms)
    assert draw(preset, 7) == draw(preset, 7) and draw(preset, 7) != draw(preset, 8)
    g = np.random.default_rng(3)
    assert draw(preset, g) != draw(preset, g)  # a Generator is used, not re-seeded
    assert from_dict(ms[0].to_dict()) == ms[0]


def test_none_preset_and_bad_mismatch_input():
    assert draw("none", 1) == NONE and NONE.is_none and NONE.label() == "none"
    assert set(NONE.to_dict()) == {"steering", "torsion", "slip_deg_per_sqrt_mm", "curvature_amplitude",
                                   "curvature_period_mm", "curvature_phase_rad", "lag_s"}
    with pytest.raises(BadInputError, match="unknown mismatch preset 'harsh'"):
        draw("harsh", 0)
    for kw in ({"steering": 0.0}, {"torsion": -1.0}, {"slip_deg_per_sqrt_mm": -0.1}, {"lag_s": float("nan")},
               {"curvature_amplitude": 1.0}):
        with pytest.raises(BadInputError) as err:
            Mismatch(**kw)
        assert "\n" not in str(err.value)
    with pytest.raises(BadInputError, match="unknown key"):
        from_dict({"steering": 1.0, "tissue": 2.0})
    with pytest.raises(BadInputError):
        simulate_spbn("p1", 0.1, 0, mismatch={"torsion": 2.0})


def test_mismatch_bench_section_rows_name_the_mismatch_and_resume(tmp_path, monkeypatch):
    import csv
    import json

    from needlenav.bench.estimation import mismatch as bm

    cfg = {"spbn": {"cases": ["p1"], "repetitions": 1, "methods": ["ekf", "ekf-thesis", "geometric"]},
           "pbn4": {"cases": ["planar-c"], "repetitions": 1, "methods": ["ekf-thesis"]},
           "mismatches": ["none", "k×2"], "methods": list(bm.METHODS), "sigma_mm": bm.SIGMA}
    monkeypatch.setattr(bm, "config", lambda quick: cfg)
    md, rows, summ = bm.bench_section(tmp_path, quick=True)
    assert {r["case"] for r in rows} == {"p1/none", "p1/k×2", "planar-c/none", "planar-c/k×2"}
    assert len(rows) == 2 * 3 + 2 * 1
    assert set(summ["spbn"]["k×2"]) == {"ekf", "ekf-thesis", "geometric"}
    assert "## Model mismatch" in md and "k×2" in md
    with open(tmp_path / "mismatch.csv") as fh:
        assert len(list(csv.DictReader(fh))) == 8
    assert json.loads((tmp_path / "mismatch.json").read_text())["summary"]["pbn4"]["none"]["ekf-thesis"]["n"] == 1
    n = len((tmp_path / "mismatch_jobs.jsonl").read_text().splitlines())
    _, rows2, _ = bm.bench_section(tmp_path, quick=True)  # resumes: nothing re-run
    assert len((tmp_path / "mismatch_jobs.jsonl").read_text().splitlines()) == n
    assert [r["e_t_median_mm"] for r in rows2] == [r["e_t_median_mm"] for r in rows]


def test_label_names_what_differs():
    assert mm.Mismatch(torsion=0.5).label() == "torsion×0.5"
    assert mm.Mismatch(steering=2.0, lag_s=0.5).label() == "k×2+lag0.5s"
