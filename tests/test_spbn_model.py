"""Two-segment needle model (4.1-4.12), torsion model (4.40-4.41) and simulator facts."""

import math

import numpy as np
import pytest

from needlenav.estimation.needles.spbn import model as sm
from needlenav.estimation.needles.spbn.simulate import PROFILE_K1, offset_profile, simulate_spbn
from needlenav.estimation.needles.torsion import (
    TorsionParams,
    delta_phi,
    saturated_increment,
    simulate_torsion,
)

EPS = sm.epsilon(1.25)
OFFSETS = np.array([[-1.0, 0.6, 0.2], [-0.8, -0.6, -0.1]])


def _random_state(rng, sign):
    x = rng.normal(size=11) * np.array([5, 3, 0.3, 6, 1e-4, 0.5, 0.01, 0.001, 0.5, 0.01, 0.001])
    x[sm.IK1] = abs(x[sm.IK1]) + 1e-4
    x[sm.IDELTA] = sign * (abs(x[sm.IDELTA]) + 0.5) + EPS * x[sm.IPSI]  # delta_t has the sign
    return x


def _numeric_jacobian(fun, x, steps):
    cols = []
    for j in range(x.shape[0]):
        e = np.zeros_like(x)
        e[j] = steps[j]
        cols.append((fun(x + e) - fun(x - e)) / (2 * steps[j]))
    return np.stack(cols, axis=1)


STEPS = np.array([1e-5, 1e-5, 1e-6, 1e-5, 1e-7, 1e-6, 1e-6, 1e-6, 1e-6, 1e-6, 1e-6])


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_measurement_jacobian_matches_finite_differences(sign):
    rng = np.random.default_rng(1 if sign > 0 else 2)
    for _ in range(20):
        x = _random_state(rng, sign)
        _, H = sm.measurement_and_jacobian(x, EPS, OFFSETS)
        Hn = _numeric_jacobian(lambda v: sm.measurement(v, EPS, OFFSETS), x, STEPS)
        np.testing.assert_allclose(H, Hn, rtol=1e-5, atol=1e-5 * max(1.0, np.abs(H).max()))


def test_transition_jacobian_matches_finite_differences():
    rng = np.random.default_rng(3)
    for _ in range(20):
        x = _random_state(rng, rng.choice([-1.0, 1.0]))
        ds, dd, dt = rng.uniform(0, 0.5), rng.normal(), rng.uniform(0.01, 0.5)
        F = sm.transition_jacobian(x, ds, dd, dt, EPS)
        Fn = _numeric_jacobian(lambda v: sm.transition(v, ds, dd, dt, EPS), x, STEPS)
        np.testing.assert_allclose(F, Fn, rtol=1e-6, atol=1e-8)


def test_aligned_segments_give_a_straight_needle_with_coincident_tips():
    x = np.zeros(11)
    x[sm.IK1] = 1.85e-4
    for _ in range(500):
        x = sm.transition(x, 0.1, 0.0, 0.1, EPS)
    assert x[sm.IX] == pytest.approx(50.0) and x[sm.IY] == 0.0 and x[sm.IPSI] == 0.0
    pos, rot = sm.tip_poses(x, EPS)
    np.testing.assert_allclose(pos[0], pos[1])
    np.testing.assert_allclose(rot[0], np.eye(3), atol=1e-15)


def test_constant_offset_without_epsilon_follows_a_circle_of_radius_one_over_k_delta():
    k1, delta = 9.25e-4, 8.0
    x = np.zeros(11)
    x[sm.IK1], x[sm.IDELTA] = k1, delta
    ds = 0.01
    for _ in range(10000):  # 100 mm of arc
        x = sm.transition(x, ds, 0.0, 0.01, 0.0)
    radius = 1.0 / (k1 * delta)
    centre = np.array([0.0, radius])
    assert np.linalg.norm(x[:2] - centre) == pytest.approx(radius, rel=1e-3)
    assert x[sm.IPSI] == pytest.approx(100.0 / radius, rel=1e-9)


def test_leading_tip_is_the_tip_offset_of_arc_ahead_on_the_same_circle():
    k1, dtip = 9.25e-4, 6.0
    for sign, lead in ((1.0, 0), (-1.0, 1)):
        x = np.zeros(11)
        x[sm.IK1], x[sm.IDELTA] = k1, sign * dtip
        pl = sm.planar_poses(x, EPS)
        rho = k1 * sign * dtip  # signed curvature (4.4)
        arc = dtip
        expected = np.array([math.sin(rho * arc) / rho, (1 - math.cos(rho * arc)) / rho])
        np.testing.assert_allclose(pl[lead, :2], expected, rtol=1e-12)
        assert pl[lead, 2] == pytest.approx(rho * arc)  # xi = k1 dt |dt| (4.6)
        np.testing.assert_allclose(pl[1 - lead], [0, 0, 0])


def test_torsion_is_a_world_rotation_about_the_insertion_axis():
    rng = np.random.default_rng(4)
    x = _random_state(rng, 1.0)
    x0 = x.copy()
    x0[sm.IPHI_A] = x0[sm.IPHI_B] = 0.0
    p0, r0 = sm.tip_poses(x0, EPS)
    p, r = sm.tip_poses(x, EPS)
    for i, phi in enumerate((x[sm.IPHI_A], x[sm.IPHI_B])):
        c, s = math.cos(phi), math.sin(phi)
        Rx = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
        np.testing.assert_allclose(p[i], Rx @ p0[i], atol=1e-12)
        np.testing.assert_allclose(r[i], Rx @ r0[i], atol=1e-12)
        m = sm.measurement(x, EPS, OFFSETS)[3 * i:3 * i + 3]
        np.testing.assert_allclose(m, p[i] + r[i] @ OFFSETS[i], atol=1e-12)


def test_torsion_increment_is_odd_zero_at_zero_and_saturates():
    tp = TorsionParams()
    d = np.linspace(-30, 30, 121)
    inc = np.rad2deg(delta_phi(d, tp))
    np.testing.assert_allclose(inc, -inc[::-1], atol=1e-15)
    assert delta_phi(0.0, tp) == 0.0
    assert np.all(np.diff(inc[60:]) >= 0)
    top = tp.a_deg * (1 - 1 / (1 + math.exp(tp.b * tp.c)))
    assert inc[-1] == pytest.approx(top, rel=1e-3)
    assert np.rad2deg(delta_phi(15.0, tp)) > 0.9 * top  # constant beyond ~15 mm (thesis text)


def test_torsion_saturation_decays_past_phi_max_symmetrically():
    tp = TorsionParams()
    below = saturated_increment(np.deg2rad(50.0), 10.0, tp)
    at = saturated_increment(np.deg2rad(65.0), 10.0, tp)
    neg = saturated_increment(np.deg2rad(-65.0), -10.0, tp)
    assert at == pytest.approx(below * math.exp(-tp.d * 5.0))
    assert neg == pytest.approx(-at)


def test_rear_segment_follows_the_leader_by_depth():
    T = 400
    lr = 0.1 * np.arange(T)
    lead = 5.0
    depth = np.stack([lr + lead, lr], axis=1)
    drive = np.full((T, 2), 8.0)
    leading = np.stack([np.ones(T, bool), np.zeros(T, bool)], axis=1)
    phi = simulate_torsion(depth, drive, leading)
    assert phi[-1, 0] > phi[-1, 1] > 0
    # the rear at depth l has the leader's torsion at depth l
    for k in (100, 200, 399):
        j = np.flatnonzero(np.isclose(depth[:, 0], depth[k, 1]))[0]
        assert phi[k, 1] == pytest.approx(phi[j, 0], abs=1e-9)


def test_profiles_are_distinct_and_the_log_follows_the_contract_conventions():
    t = np.arange(1101) / 10.0
    deltas = [offset_profile(p, t) for p in ("p1", "p2", "p3", "p4")]
    for i in range(4):
        assert deltas[i][0] == 0.0
        for j in range(i):
            assert np.abs(deltas[i] - deltas[j]).max() > 1.0
    assert [PROFILE_K1[p] for p in ("p1", "p2", "p3", "p4")] == pytest.approx([1.85e-4, 3.7e-4, 9.25e-4, 1.85e-4])
    sim = simulate_spbn("p3", 0.0, 0)
    L = sim.log.lengths
    np.testing.assert_allclose(np.diff(L.min(axis=1)), 0.1, atol=1e-12)  # v1 = 1 mm/s at 10 Hz
    assert len(sim.log) == 1101
    np.testing.assert_allclose(sim.truth.position[0], 0.0, atol=1e-12)  # rear tip at the origin
    # noise-free sensors are exactly the model's sensors at the truth
    assert np.abs(sim.truth.roll_deg).max() > 5.0  # the insertion twists


def test_simulation_is_reproducible_from_the_seed():
    a = simulate_spbn("p2", 0.14, 5)
    b = simulate_spbn("p2", 0.14, 5)
    c = simulate_spbn("p2", 0.14, 6)
    np.testing.assert_array_equal(a.log.sensors, b.log.sensors)
    assert not np.allclose(a.log.sensors, c.log.sensors)
    noise = a.log.sensors - simulate_spbn("p2", 0.0, 5).log.sensors
    assert noise.std() == pytest.approx(0.14, rel=0.05)
