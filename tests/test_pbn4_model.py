"""Four-segment PBN model (4.21-4.32): geometric facts, Jacobians, simulator."""

import math

import numpy as np
import pytest

from needlenav.errors import BadInputError
from needlenav.estimation.needles.pbn4 import model as pm
from needlenav.estimation.needles.pbn4 import simulate as ps
from needlenav.estimation.needles.torsion import TorsionParams
from needlenav.geometry.rotations import rot_x, rot_y, rot_z

NO_TORSION = TorsionParams(a_deg=0.0)


def _kinematics(lengths, k, radius):
    """Tip positions (T, 4, 3) and rear poses of a torsion-free needle."""
    needle = pm.Pbn4Needle(radius_mm=radius, k=k)
    t = np.arange(lengths.shape[0]) * 0.1
    return ps.truth_from_lengths(t, lengths, needle, NO_TORSION)


def _depth(n=601, step=0.1):
    return np.arange(n) * step


def test_epsilon_is_four_segment_correction():
    assert pm.epsilon_pbn4(1.25) == pytest.approx(8 * 1.25 * math.sqrt(2) / (3 * math.pi))


def test_equal_offsets_give_a_straight_needle():
    s = _depth()
    L = np.stack([s + 3.0] * 4, axis=1)          # every segment 3 mm ahead of the start: aligned
    L[:, :] = s[:, None]
    tr = _kinematics(L, 1e-3, 1.25)
    np.testing.assert_allclose(tr.tip_pos[:, :, 1:], 0.0, atol=1e-12)
    np.testing.assert_allclose(tr.tip_pos[:, 0, 0], s, atol=1e-9)
    np.testing.assert_allclose(tr.states[:, pm.ITH:pm.IPS + 1], 0.0, atol=1e-12)


def test_pure_horizontal_offset_moves_in_the_xy_plane_only():
    s = _depth()
    dh = 6.0 * np.minimum(s / 10.0, 1.0) * np.cos(s / 15.0)
    L = ps.lengths_from_offsets(s, 0.0 * s, dh)
    tr = _kinematics(L, 2e-3, 1.25)
    np.testing.assert_allclose(tr.tip_pos[..., 2], 0.0, atol=1e-12)
    np.testing.assert_allclose(tr.states[:, pm.ITH], 0.0, atol=1e-12)
    assert np.abs(tr.tip_pos[..., 1]).max() > 1.0            # it did steer
    # tip frames stay rotations about z: their z axes remain world z
    np.testing.assert_allclose(tr.tip_rot[..., :, 2], np.broadcast_to([0, 0, 1.0], tr.tip_rot[..., :, 2].shape),
                               atol=1e-12)


def test_pure_vertical_offset_moves_in_the_xz_plane_toward_minus_z():
    s = _depth()
    L = ps.lengths_from_offsets(s, np.full_like(s, 5.0), 0.0 * s)
    tr = _kinematics(L, 2e-3, 1.25)
    np.testing.assert_allclose(tr.tip_pos[..., 1], 0.0, atol=1e-12)
    assert tr.tip_pos[-1, 0, 2] < -1.0     # delta_V > 0 (segment 1 ahead) bends toward -z


@pytest.mark.parametrize("axis", ["H", "V"])
def test_constant_offset_without_eps_is_a_circle_of_radius_one_over_k_delta(axis):
    k, delta = 2e-3, 4.0
    R = 1.0 / (k * delta)
    s = _depth(801, 0.25)
    if axis == "H":
        L = ps.lengths_from_offsets(s, 0.0 * s, np.full_like(s, delta))
        centre = np.array([0.0, R, 0.0])
    else:
        L = ps.lengths_from_offsets(s, np.full_like(s, delta), 0.0 * s)
        centre = np.array([0.0, 0.0, -R])
    tr = _kinematics(L, k, 0.0)                     # radius 0 -> eps = 0
    dist = np.linalg.norm(tr.tip_pos - centre, axis=-1)
    np.testing.assert_allclose(dist, R, rtol=1e-7)  # rear and leading tips on the same circle
    # the leading segment is delta further along that circle than the rear
    lead = 1 if axis == "H" else 0
    rear = 3 if axis == "H" else 2
    a = tr.tip_pos[-1, rear] - centre
    b = tr.tip_pos[-1, lead] - centre
    ang = math.acos(np.clip(a @ b / (R * R), -1, 1))
    assert ang * R == pytest.approx(delta, rel=1e-6)


def test_eps_feedback_reduces_the_tip_offset_as_the_needle_turns():
    eps = pm.epsilon_pbn4(1.25)
    L = np.array([10.0, 14.0, 10.0, 10.0])
    d0 = pm.tip_offsets(L, 0.0, 0.0, eps)
    d1 = pm.tip_offsets(L, 0.0, 0.2, eps)
    assert d0[1] - d0[3] == pytest.approx(4.0)
    assert d1[1] - d1[3] == pytest.approx(4.0 - eps * 0.2)          # delta_t,H = delta_H - eps psi
    d2 = pm.tip_offsets(L, 0.3, 0.0, eps)
    assert d2[0] - d2[2] == pytest.approx(0.0 - eps * 0.3)           # delta_t,V = delta_V - eps theta


def test_arc_reduces_to_the_planar_transforms_of_4_23():
    s, kh, kv = 7.0, 0.02, 0.015
    p, R = pm.arc_pose(s, 0.0, kh)
    xi, RH = kh * s, 1.0 / kh
    np.testing.assert_allclose(p, [RH * math.sin(xi), RH * (1 - math.cos(xi)), 0.0], atol=1e-12)
    np.testing.assert_allclose(R, rot_z(xi), atol=1e-12)
    p, R = pm.arc_pose(s, kv, 0.0)
    xi, RV = kv * s, 1.0 / kv
    np.testing.assert_allclose(p, [RV * math.sin(xi), 0.0, -RV * (1 - math.cos(xi))], atol=1e-12)
    np.testing.assert_allclose(R, rot_y(xi), atol=1e-12)


def test_arc_series_is_continuous_at_its_switch():
    lo = np.array(pm.arc_series(1e-2 * (1 - 1e-9)))
    hi = np.array(pm.arc_series(1e-2 * (1 + 1e-9)))
    np.testing.assert_allclose(lo, hi, atol=1e-12)


def test_torsion_rotates_points_about_the_insertion_axis():
    x = pm.state_from_pose(np.array([30.0, 2.0, -1.0, 0.05, 0.1]), np.array([30, 35, 30, 31.0]),
                           np.zeros(4), pm.epsilon_pbn4(1.25))
    offs = pm.DEFAULT_SENSOR_OFFSETS
    q0 = pm.measurement(x, 2e-3, pm.epsilon_pbn4(1.25), offs).reshape(4, 3)
    x[pm.IPHI + 1] = 0.4
    q1 = pm.measurement(x, 2e-3, pm.epsilon_pbn4(1.25), offs).reshape(4, 3)
    np.testing.assert_allclose(q1[[0, 2, 3]], q0[[0, 2, 3]])
    np.testing.assert_allclose(q1[1], rot_x(0.4) @ q0[1], atol=1e-12)


def _random_state(rng, big):
    x = np.zeros(pm.N_STATE)
    x[:3] = rng.normal(0, 10, 3)
    x[3:5] = rng.normal(0, 0.3, 2)
    x[5:9] = rng.normal(0, 0.6, 4)
    x[9:11] = rng.normal(0, 8, 2)
    x[11:15] = rng.normal(2, 4, 4) * (3.0 if big else 1.0)
    return x


@pytest.mark.parametrize("big", [False, True])
def test_measurement_jacobian_matches_finite_differences(big):
    rng = np.random.default_rng(3)
    k, eps = (8e-3 if big else 5e-4), pm.epsilon_pbn4(1.25)
    offs = pm.DEFAULT_SENSOR_OFFSETS
    for _ in range(4):
        x = _random_state(rng, big)
        h, H = pm.measurement_jacobian(x, k, eps, offs)
        np.testing.assert_allclose(h, pm.measurement(x, k, eps, offs), atol=1e-12)
        Hn = np.zeros_like(H)
        for j in range(pm.N_STATE):
            e = np.zeros(pm.N_STATE)
            e[j] = 1e-6
            Hn[:, j] = (pm.measurement(x + e, k, eps, offs) - pm.measurement(x - e, k, eps, offs)) / 2e-6
        np.testing.assert_allclose(H, Hn, atol=1e-7)


def test_transition_jacobian_matches_finite_differences():
    rng = np.random.default_rng(4)
    k, eps = 2e-3, pm.epsilon_pbn4(1.25)
    for _ in range(4):
        x = _random_state(rng, False)
        L = rng.uniform(20, 30, 4)
        F = pm.transition_jacobian(x, 0.1, k, eps)
        Fn = np.zeros_like(F)
        for j in range(pm.N_STATE):
            e = np.zeros(pm.N_STATE)
            e[j] = 1e-6
            Fn[:, j] = (pm.transition(x + e, L, 0.1, k, eps) - pm.transition(x - e, L, 0.1, k, eps)) / 2e-6
        np.testing.assert_allclose(F, Fn, atol=1e-8)


def test_filter_discretisation_follows_the_integrated_truth():
    sim = ps.simulate_pbn4("helix-tight", 0.0, 0)
    tr = sim.truth
    x = tr.states[0].copy()
    lr = tr.lengths.min(axis=1)
    for t in range(1, len(lr)):
        x = pm.transition(x, tr.lengths[t], lr[t] - lr[t - 1], sim.needle.k, sim.needle.eps)
    assert np.linalg.norm(x[:3] - tr.states[-1, :3]) < 0.05   # Euler vs RK4 over 110 mm


# ---------------------------------------------------------------------- simulator

def test_planar_profiles_keep_delta_v_zero_and_helical_ones_drive_both():
    for name, prof in ps.PROFILES.items():
        dv, dh = prof.offsets(np.linspace(0, 110, 500))
        if prof.planar:
            assert np.all(dv == 0) and np.abs(dh).max() > 1
        else:
            assert np.abs(dv).max() > 1 and np.abs(dh).max() > 1


def test_simulation_is_seeded_and_noise_has_the_requested_sigma():
    a = ps.simulate_pbn4("helix", 0.14, 5)
    b = ps.simulate_pbn4("helix", 0.14, 5)
    c = ps.simulate_pbn4("helix", 0.14, 6)
    np.testing.assert_array_equal(a.readings, b.readings)
    assert not np.array_equal(a.readings, c.readings)
    assert np.std(a.readings - a.truth.sensors) == pytest.approx(0.14, rel=0.05)
    assert a.truth.t.shape == (1101,)
    np.testing.assert_allclose(a.truth.lengths.min(axis=1), a.truth.t * 1.0, atol=1e-12)


def test_torsion_is_continuous_and_follows_the_leader():
    sim = ps.simulate_pbn4("helix-tight", 0.0, 0)
    phi = sim.truth.phi
    assert np.abs(np.diff(phi, axis=0)).max() < math.radians(0.5)   # no jumps when roles change
    assert np.abs(phi).max() > math.radians(2.0)
    # planar C-curve: segment 2 leads; at depth l the followers have the twist 2 had at l
    tr = ps.simulate_pbn4("planar-c", 0.0, 0).truth
    L, phi = tr.lengths, tr.phi
    assert phi[-1, 1] > phi[-1, 3] + math.radians(1.0)               # the leader is ahead in twist
    ok = L[:, 3] >= L[0, 1]
    for i in (0, 2, 3):
        leader_at_depth = np.interp(L[ok, i], L[:, 1], phi[:, 1])
        np.testing.assert_allclose(phi[ok, i], leader_at_depth, atol=math.radians(0.02))


def test_twist_sign_follows_the_leading_segment():
    s = _depth(1101)
    needle = pm.Pbn4Needle()
    for dh, sign in [(8.0, 1.0), (-8.0, -1.0)]:
        L = ps.lengths_from_offsets(s, 0.0 * s, np.full_like(s, dh) * np.minimum(s / 5, 1))
        tr = ps.truth_from_lengths(s, L, needle)
        assert np.sign(tr.phi[-1]).tolist() == [sign] * 4


def test_unknown_profile_is_bad_input():
    with pytest.raises(BadInputError, match="unknown pbn4 profile"):
        ps.simulate_pbn4("zigzag")
