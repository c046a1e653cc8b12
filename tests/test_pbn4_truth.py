"""The closed loop's true four-segment needle (needlenav.estimation.needles.pbn4.truth):
one physics with the batch simulator, each mismatch as documented, sensors, frames, seeds,
the centre line, saturation and bad input."""

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from needlenav.errors import BadInputError
from needlenav.estimation.data import EstimationParams
from needlenav.estimation.mismatch import (
    DRAW_STREAM,
    NONE,
    Mismatch,
    child_rng,
    draw,
    draw_for_seed,
    from_dict,
    slip_walk,
)
from needlenav.estimation.needles.pbn4 import model as pm
from needlenav.estimation.needles.pbn4 import simulate as ps
from needlenav.estimation.needles.pbn4.truth import LOOP_NEEDLE, MAX_OFFSET_MM, TrueNeedle, saturate_offsets
from needlenav.geometry.rotations import rot_x, rot_z

#: a rigid tracker_from_insertion: a turn about an oblique axis and a shift (mm)
A = np.eye(4)
A[:3, :3] = rot_z(0.7) @ rot_x(-0.4)
A[:3, 3] = [12.0, -30.0, 55.0]


def _step_through(needle, mismatch, lengths, t, rng=0, frame=None, **kw):
    """A TrueNeedle stepped through commanded lengths ndarray(T, 4) at times t ndarray(T);
    returns it and the per-row (positions, rotations, roll_deg, lengths)."""
    n = TrueNeedle(needle, mismatch, frame, rng, **kw)
    rows = [(*n.tips(), n.lengths)]
    for r in range(1, len(t)):
        n.advance(lengths[r], t[r] - t[r - 1])
        rows.append((*n.tips(), n.lengths))
    return n, [np.array(c) for c in zip(*rows)]


def _steer(s, dv=0.0, dh=6.0):
    """Commanded lengths ndarray(T, 4) for rear depths s: delta_V, delta_H ramped in over 5 mm."""
    ramp = np.minimum(s / 5.0, 1.0)
    return ps.lengths_from_offsets(s, dv * ramp, dh * ramp)


# ---------------------------------------------------------------- one physics, two drivers

@pytest.mark.parametrize("profile", ["planar-c", "helix-tight"])
def test_stepping_the_batch_lengths_reproduces_the_batch_truth(profile):
    sim = ps.simulate_pbn4(profile, 0.0, 3, length_mm=60.0)
    tr = sim.truth
    assert np.abs(tr.tip_pos[..., 1:]).max() > 1.0 and np.abs(tr.phi).max() > math.radians(0.5)  # steered, twisted
    n, (pos, rot, roll, L) = _step_through(sim.needle, NONE, tr.lengths, tr.t)
    np.testing.assert_allclose(pos, tr.tip_pos, rtol=0, atol=1e-6)
    np.testing.assert_allclose(rot, tr.tip_rot, rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.radians(roll), tr.phi, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(L, tr.lengths)
    np.testing.assert_allclose(n.state, tr.states[-1], rtol=0, atol=1e-9)


def test_stepping_reproduces_the_batch_truth_with_every_mismatch():
    m = draw("severe", 11)            # steering, torsion, slip, curvature vs depth, lag: all on
    assert m.lag_s > 0 and m.slip_deg_per_sqrt_mm > 0 and m.curvature_amplitude > 0
    sim = ps.simulate_pbn4("helix", 0.0, 7, length_mm=50.0, mismatch=m)
    tr = sim.truth
    # the batch's log holds the commands; its truth moves with the lagged lengths
    n, (pos, rot, roll, L) = _step_through(sim.needle, m, sim.encoder_lengths, tr.t, rng=child_rng(7))
    np.testing.assert_allclose(L, tr.lengths, rtol=0, atol=1e-12)
    np.testing.assert_allclose(pos, tr.tip_pos, rtol=0, atol=1e-6)
    np.testing.assert_allclose(rot, tr.tip_rot, rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.radians(roll), tr.phi, rtol=0, atol=1e-6)
    assert n.k_now == pytest.approx(sim.k_true * m.curvature_factor(tr.lengths[-1].min()), rel=1e-12)


# ---------------------------------------------------------------- each perturbation

def test_without_lag_the_segments_are_where_commanded():
    s = np.arange(51) * 0.1
    L = _steer(s, 2.0, -3.0)
    _, (_, _, _, got) = _step_through(LOOP_NEEDLE, NONE, L, s)
    np.testing.assert_array_equal(got, L)


def test_lag_is_a_first_order_system_from_command_to_actual_lengths():
    tau, dt = 0.5, 0.1
    t = np.arange(41) * dt
    v = 1.5
    ramp = np.repeat((v * t)[:, None], 4, axis=1)       # flush needle pushed at v mm/s
    n, (pos, _, _, L) = _step_through(LOOP_NEEDLE, Mismatch(lag_s=tau), ramp, t)
    np.testing.assert_allclose(ramp - L, np.repeat(v * tau * (1 - np.exp(-t / tau))[:, None], 4, axis=1),
                               rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(pos[:, :, 0], L, atol=1e-12)                       # straight: tips at l
    # then the command is held: the error decays as e^{-dt / tau} per sample
    err = []
    for _ in range(10):
        n.advance(ramp[-1], dt)
        err.append(ramp[-1, 0] - n.lengths[0])
    np.testing.assert_allclose(np.array(err[1:]) / np.array(err[:-1]), math.exp(-dt / tau), rtol=1e-9)
    np.testing.assert_array_equal(n.commanded, ramp[-1])


def _psi_track(needle, mismatch, delta_h, depth, dt=0.1):
    """Segment 2 moved ahead by delta_h first (the rear stays), then a cruise to ``depth``;
    returns (rear depths, psi) per sample, from the 15-state."""
    n = TrueNeedle(needle, mismatch, None, 0)
    n.advance(np.array([0.0, delta_h, 0.0, 0.0]), dt)
    s_all, psi = [0.0], [n.state[pm.IPS]]
    for s in np.arange(1, int(round(depth / 0.1)) + 1) * 0.1:
        n.advance(np.array([s, s + delta_h, s, s]), dt)
        s_all.append(s)
        psi.append(n.state[pm.IPS])
    return np.array(s_all), np.array(psi), n


@pytest.mark.parametrize("f", [0.6, 1.4])
def test_steering_factor_scales_the_curvature(f):
    flat = dataclasses.replace(LOOP_NEEDLE, radius_mm=0.0)      # eps = 0: psi' = k delta_H exactly
    s, psi1, _ = _psi_track(flat, NONE, 5.0, 30.0)
    _, psif, nf = _psi_track(flat, Mismatch(steering=f), 5.0, 30.0)
    np.testing.assert_allclose(psi1, LOOP_NEEDLE.k * 5.0 * s, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(psif, f * psi1, rtol=1e-9, atol=1e-15)
    # with eps: the truth is the nominal model with k f (and the filter keeps k)
    _, psi_k, _ = _psi_track(dataclasses.replace(LOOP_NEEDLE, k=f * LOOP_NEEDLE.k), NONE, 5.0, 30.0)
    _, psi_m, nm = _psi_track(LOOP_NEEDLE, Mismatch(steering=f), 5.0, 30.0)
    np.testing.assert_array_equal(psi_m, psi_k)
    assert nm.k_now == f * LOOP_NEEDLE.k and nm.needle.k == LOOP_NEEDLE.k
    kappa_h = np.gradient(psi_m, s)[5:-5]                     # d psi / d l_r = k f (delta_H - eps psi)
    np.testing.assert_allclose(kappa_h, f * LOOP_NEEDLE.k * (5.0 - LOOP_NEEDLE.eps * psi_m[5:-5]), rtol=1e-6)


def test_curvature_follows_the_depth_formula():
    a, P, p0, k, d = 0.3, 50.0, 2.1, LOOP_NEEDLE.k, 5.0
    m = Mismatch(curvature_amplitude=a, curvature_period_mm=P, curvature_phase_rad=p0)
    flat = dataclasses.replace(LOOP_NEEDLE, radius_mm=0.0)
    s, psi, n = _psi_track(flat, m, d, 110.0)
    exact = k * d * (s - a * P / (2 * np.pi) * (np.cos(2 * np.pi * s / P + p0) - np.cos(p0)))
    np.testing.assert_allclose(psi, exact, rtol=1e-7, atol=1e-10)
    assert n.k_now == pytest.approx(k * (1 + a * math.sin(2 * math.pi * 110.0 / P + p0)), rel=1e-12)
    _, psi0, _ = _psi_track(flat, NONE, d, 110.0)
    assert np.abs(psi - psi0).max() > 0.01                          # it did change the truth (~1 deg)
    kappa_ratio = np.gradient(psi, s)[5:-5] / np.gradient(psi0, s)[5:-5]   # k(s) / k, the sine itself
    np.testing.assert_allclose(kappa_ratio, m.curvature_factor(s[5:-5]), rtol=1e-4)


def test_torsion_factor_scales_the_torsion():
    s = np.arange(601) * 0.1
    L = _steer(s, 3.0, 8.0)
    _, (_, _, roll1, _) = _step_through(LOOP_NEEDLE, NONE, L, s)
    _, (_, _, roll2, _) = _step_through(LOOP_NEEDLE, Mismatch(torsion=1.7), L, s)
    assert 1.0 < np.abs(roll1).max() and np.abs(roll2).max() < 60.0          # below phi_max
    np.testing.assert_allclose(roll2, 1.7 * roll1, rtol=1e-9, atol=1e-12)


def test_slip_is_a_random_walk_of_sigma_per_root_mm_behind_the_front():
    sig_deg, depth, seeds = 0.15, 20.0, 1000
    m = Mismatch(slip_deg_per_sqrt_mm=sig_deg)
    cmd = [np.array([s, s + 5.0, s, s]) for s in np.arange(1, 21) * 1.0]  # segment 2 leads, 1 mm per sample

    def final_roll(mismatch, seed):
        n = TrueNeedle(LOOP_NEEDLE, mismatch, None, seed)
        n.advance(np.array([0.0, 5.0, 0.0, 0.0]), 1.0)
        for u in cmd:
            n.advance(u, 1.0)
        return n.tips()[2]

    base = final_roll(NONE, 0)
    w = np.radians(np.array([final_roll(m, seed) for seed in range(seeds)]) - base)
    np.testing.assert_allclose(w[:, 1], 0.0, atol=1e-12)              # the front never slips
    behind = w[:, [0, 2, 3]].ravel()                                   # 3 segments behind for 20 mm
    sigma = math.radians(sig_deg)
    assert np.var(behind) == pytest.approx(sigma ** 2 * depth, rel=0.1)   # 3000 draws: ~2.6 % std error
    assert abs(np.mean(behind)) < 4 * sigma * math.sqrt(depth / behind.size)
    # and a walk: independent increments (the needle's slip equals slip_walk of its lengths)
    n = TrueNeedle(LOOP_NEEDLE, m, None, child_rng(5))
    L = [n.lengths]
    roll = [n.tips()[2]]
    for u in cmd:
        n.advance(u, 1.0)
        L.append(n.lengths)
        roll.append(n.tips()[2])
    n0 = TrueNeedle(LOOP_NEEDLE, NONE, None, 0)
    roll0 = [n0.tips()[2]]
    for u in cmd:
        n0.advance(u, 1.0)
        roll0.append(n0.tips()[2])
    walk = slip_walk(np.array(L), sigma, child_rng(5))
    np.testing.assert_allclose(np.radians(np.array(roll) - np.array(roll0)), walk, atol=1e-12)


# ---------------------------------------------------------------- sensors, frames, seeds

def _steered_needle(mismatch=NONE, frame=None, rng=0, depth=40.0):
    n = TrueNeedle(LOOP_NEEDLE, mismatch, frame, rng, initial_twist_deg=25.0)
    for s in np.arange(1, int(depth * 10) + 1) * 0.1:
        r = min(s / 5.0, 1.0)
        n.advance(np.array([s + 4.0 * r, s + 7.0 * r, s, s]), 0.1)
    return n


def test_sensors_sit_at_the_sensor_offsets_in_the_tip_frames():
    n = _steered_needle(draw("nominal", 2), A)
    pos, rot, roll = n.tips()
    assert np.abs(roll).min() > 20.0                                     # twisted: torsion is in the frames
    q = n.sense(0.0, 1)
    local = np.einsum("nji,nj->ni", rot, q - pos)                        # R_tr^T (q - p)
    np.testing.assert_allclose(local, LOOP_NEEDLE.offsets(), atol=1e-10)
    # and they are the filter's measurement function h(x) (4.39) of the true state
    h = pm.measurement(n.state, n.k_now, LOOP_NEEDLE.eps, LOOP_NEEDLE.offsets()).reshape(4, 3)
    np.testing.assert_allclose(q, h @ A[:3, :3].T + A[:3, 3], atol=1e-10)


def test_sensor_noise_has_mean_zero_and_sigma_per_coordinate():
    n = _steered_needle(depth=15.0)
    clean = n.sense(0.0, 0)
    rng = np.random.default_rng(42)
    draws = np.array([n.sense(0.3, rng) for _ in range(4000)]) - clean  # (4000, 4, 3)
    np.testing.assert_allclose(draws.std(axis=0), 0.3, rtol=0.08)        # every coordinate
    assert np.abs(draws.mean(axis=0)).max() < 4 * 0.3 / math.sqrt(4000) * 1.5
    assert abs(np.corrcoef(draws[:, 0, 0], draws[:, 0, 1])[0, 1]) < 0.1
    np.testing.assert_array_equal(n.sense(0.3, 9), n.sense(0.3, 9))     # seeded


def test_tracker_frame_maps_the_insertion_frame_poses():
    a = _steered_needle(draw("severe", 4), None, rng=3)
    b = _steered_needle(draw("severe", 4), A, rng=3)
    pa, ra, rolla = a.tips()
    pb, rb, rollb = b.tips()
    np.testing.assert_allclose(pb, pa @ A[:3, :3].T + A[:3, 3], atol=1e-9)
    np.testing.assert_allclose(rb, A[:3, :3] @ ra, atol=1e-12)
    np.testing.assert_array_equal(rolla, rollb)
    np.testing.assert_allclose(b.centreline(), a.centreline() @ A[:3, :3].T + A[:3, 3], atol=1e-9)
    np.testing.assert_allclose(b.sense(0.0, 0), a.sense(0.0, 0) @ A[:3, :3].T + A[:3, 3], atol=1e-9)
    np.testing.assert_allclose(b.insertion_frame @ A, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(b.centreline()[0], A[:3, 3], atol=1e-12)   # starts at the entry
    row = b.truth_row()
    assert row["true_3_x"] == pb[2, 0] and row["true_4_roll_deg"] == rollb[3]
    w, x, y, z = (row[f"true_2_q{c}"] for c in "wxyz")
    assert w >= 0 and math.isclose(w * w + x * x + y * y + z * z, 1.0, rel_tol=1e-12)
    Rq = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                   [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                   [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    np.testing.assert_allclose(Rq, rb[1], atol=1e-12)
    assert list(row) == [f"true_{i}_{f}" for i in range(1, 5)
                         for f in ("x", "y", "z", "qw", "qx", "qy", "qz", "roll_deg")]
    # params.toml's insertion_frame is M = A^-1 (the EstimationParams the loop writes)
    p = EstimationParams(model="pbn4", radius_mm=1.25, k=LOOP_NEEDLE.k, sensor_offsets_mm=LOOP_NEEDLE.offsets(),
                         insertion_frame=b.insertion_frame)
    np.testing.assert_allclose(p.insertion_frame[:3, :3] @ pb[0] + p.insertion_frame[:3, 3], pa[0], atol=1e-9)


def test_the_truth_is_deterministic_per_seed():
    m = draw("severe", 1)
    a, b, c = (_steered_needle(m, A, rng=seed, depth=20.0) for seed in (5, 5, 6))
    assert a.truth_row() == b.truth_row()
    np.testing.assert_array_equal(a.centreline(), b.centreline())
    assert a.truth_row() != c.truth_row()                                 # the slip differs
    d, e = (_steered_needle(NONE, A, rng=seed, depth=20.0) for seed in (5, 6))
    assert d.truth_row() == e.truth_row()                                 # no slip: the seed is unused


def test_centreline_is_the_leading_tips_track_monotone_in_depth():
    n = TrueNeedle(LOOP_NEEDLE, draw("nominal", 3), A, 0)
    lead = [n.leading_tip()]
    for s in np.arange(1, 501) * 0.1:
        ph = 2 * math.pi * s / 30.0
        r = min(s / 3.0, 1.0)
        dv, dh = 10.0 * r * math.sin(ph), 10.0 * r * math.cos(ph)        # the leading role passes around
        n.advance(ps.lengths_from_offsets(np.array([s]), np.array([dv]), np.array([dh]))[0], 0.1)
        lead.append(n.leading_tip())
    c, depth = n.centreline(), n.centreline_depth()
    assert c.shape == (depth.shape[0], 3) and c.shape[0] > 400
    assert np.all(np.diff(depth) > 0) and depth[0] == 0.0
    assert depth[-1] == pytest.approx(n.depth_mm) and depth[-1] > 50.0
    np.testing.assert_allclose(c[-1], lead[-1], atol=1e-12)
    # every recorded point is one of the leading tips the needle had
    dist = np.linalg.norm(c[:, None, :] - np.array(lead)[None], axis=-1).min(axis=1)
    assert dist.max() < 1e-9
    assert np.linalg.norm(np.diff(c, axis=0), axis=1).max() < 0.5             # a track, no jumps
    # without lag: a pause adds nothing; a withdrawal keeps the path already cut, and
    # re-inserting adds points only past the deepest one
    n = TrueNeedle(LOOP_NEEDLE, NONE, None, 0)
    for s in np.arange(1, 101) * 0.1:
        n.advance(np.array([s, s + 3.0, s, s]), 0.1)
    m0, deepest = n.centreline().shape[0], n.depth_mm
    for u in ([10.0, 13.0, 10.0, 10.0], [8.0, 11.0, 8.0, 8.0], [6.0, 9.0, 6.0, 6.0], [9.5, 12.5, 9.5, 9.5]):
        n.advance(np.array(u), 0.1)
    assert deepest - 0.6 < n.depth_mm < deepest - 0.4 and n.centreline().shape[0] == m0
    n.advance(np.array([10.5, 13.5, 10.5, 10.5]), 0.1)
    assert n.centreline().shape[0] == m0 + 1


# ---------------------------------------------------------------- saturation, bad input

def test_offsets_beyond_the_limit_are_saturated_on_the_command_side():
    assert MAX_OFFSET_MM == 20.0
    out, changed = saturate_offsets(np.array([50.0, 10.0, 25.0, 40.0]))
    np.testing.assert_array_equal(out, [45.0, 10.0, 25.0, 30.0])         # leaders pulled back
    assert changed
    u = np.array([1.0, 2.0, 3.0, 4.0])
    same, changed = saturate_offsets(u)
    assert same is u and not changed
    n = TrueNeedle(LOOP_NEEDLE, Mismatch(lag_s=0.5), None, 0)
    n.advance(np.array([30.0, 0.0, 0.0, 0.0]), 0.1)
    assert n.saturated and n.commanded[0] == 20.0
    for _ in range(200):
        n.advance(np.array([30.0, 0.0, 0.0, 25.0]), 0.1)
        L = n.lengths
        assert abs(L[0] - L[2]) <= 20.0 + 1e-12 and abs(L[1] - L[3]) <= 20.0 + 1e-12
    np.testing.assert_allclose(n.lengths, [20.0, 0.0, 0.0, 20.0], atol=1e-9)   # 4 leads 2 by the limit


def test_bad_input_is_a_clear_error():
    n = TrueNeedle(LOOP_NEEDLE, NONE, None, 0)
    for cmd, dt, what in (([1.0, 2.0, 3.0], 0.1, "commanded_lengths"), ([0, 0, float("nan"), 0], 0.1, "commanded"),
                          ([0, 0, 0, 0], 0.0, "dt"), ([0, 0, 0, 0], float("inf"), "dt")):
        with pytest.raises(BadInputError, match=what):
            n.advance(np.array(cmd, dtype=float), dt)
    with pytest.raises(BadInputError, match="sigma_mm"):
        n.sense(-0.1, 0)
    bad = np.eye(4)
    bad[0, 0] = 2.0
    with pytest.raises(BadInputError, match="rigid"):
        TrueNeedle(LOOP_NEEDLE, NONE, bad, 0)
    with pytest.raises(BadInputError, match="4x4"):
        TrueNeedle(LOOP_NEEDLE, NONE, np.eye(3), 0)
    with pytest.raises(BadInputError, match="Mismatch"):
        TrueNeedle(LOOP_NEEDLE, {"lag_s": 0.5}, None, 0)
    assert n.t == 0.0 and np.all(n.lengths == 0.0)                      # nothing moved


def test_the_loops_needle_and_its_mismatch_draw(tmp_path):
    from needlenav.io.params import read_params, write_params

    assert LOOP_NEEDLE.radius_mm == 1.25 and LOOP_NEEDLE.k == 9.25e-4
    m = draw_for_seed("nominal", 4)
    assert m == draw_for_seed("nominal", 4) != draw_for_seed("nominal", 5)
    assert m == draw("nominal", child_rng(4, DRAW_STREAM)) != draw("nominal", 4)   # its own stream
    assert 0.8 <= m.steering <= 1.2 and m.lag_s == 0.5
    assert draw_for_seed("none", 4) == NONE
    table = m.simulation_table(LOOP_NEEDLE.k, preset="nominal", seed=4, rate_hz=None)
    assert table["preset"] == "nominal" and table["seed"] == 4 and "rate_hz" not in table
    assert table["k_true"] == m.steering * LOOP_NEEDLE.k and table["k_filter"] == LOOP_NEEDLE.k
    # through params.toml and back: the [simulation] table gives the same Mismatch
    n = TrueNeedle(LOOP_NEEDLE, m, A, 0)
    p = EstimationParams(model="pbn4", radius_mm=1.25, k=LOOP_NEEDLE.k, sensor_offsets_mm=LOOP_NEEDLE.offsets(),
                         insertion_frame=n.insertion_frame, simulation=table)
    write_params(tmp_path / "params.toml", p)
    back = read_params(tmp_path / "params.toml")
    assert from_dict(back.simulation["mismatch"]) == m and back.simulation["seed"] == 4
    np.testing.assert_allclose(back.insertion_frame, np.linalg.inv(A), atol=1e-12)


def test_history_and_truth_track_hold_every_sample():
    m = draw("nominal", 6)
    n = TrueNeedle(LOOP_NEEDLE, m, A, 2)
    rows, tips = [n.truth_row()], [n.leading_tip()]
    cmds = [np.array([s, s + 4.0 * min(s / 3, 1), s, s + 2.0]) for s in np.arange(1, 81) * 0.1]
    for u in cmds:
        n.advance(u, 0.1)
        rows.append(n.truth_row())
        tips.append(n.leading_tip())
    tr, h = n.truth_track(), n.history()
    assert tr.position.shape == (81, 4, 3) and h["rotation"].shape == (81, 4, 3, 3)
    np.testing.assert_allclose(tr.t, np.arange(81) * 0.1, atol=1e-12)
    np.testing.assert_array_equal(h["commanded"][1:], np.array(cmds))
    assert np.all(h["lengths"][1:] < h["commanded"][1:] + 1e-12)          # lagging behind the command
    for r in (0, 40, 80):
        for i in range(4):
            np.testing.assert_allclose(tr.position[r, i], [rows[r][f"true_{i + 1}_{c}"] for c in "xyz"], atol=1e-9)
            np.testing.assert_allclose(tr.quaternion[r, i], [rows[r][f"true_{i + 1}_q{c}"] for c in "wxyz"],
                                       atol=1e-12)
            assert tr.roll_deg[r, i] == rows[r][f"true_{i + 1}_roll_deg"]
    np.testing.assert_allclose(h["tip"], np.array(tips), atol=1e-9)
    assert h["depth_mm"][-1] == n.depth_mm


@settings(max_examples=25, deadline=None)
@given(preset=st.sampled_from(["none", "nominal", "severe"]), seed=st.integers(0, 10_000),
       steps=st.lists(st.tuples(st.floats(0.0, 2.0), st.floats(-40.0, 40.0), st.floats(-40.0, 40.0),
                                st.floats(0.005, 1.0)), min_size=1, max_size=15))
def test_any_command_sequence_keeps_the_needle_within_its_limits(preset, seed, steps):
    n = TrueNeedle(LOOP_NEEDLE, draw_for_seed(preset, seed), A, child_rng(seed))
    s = 0.0
    for ds, dv, dh, dt in steps:
        s += ds
        n.advance(ps.lengths_from_offsets(np.array([s]), np.array([dv]), np.array([dh]))[0], dt)
        L, u = n.lengths, n.commanded
        for x in (L, u):
            assert abs(x[0] - x[2]) <= MAX_OFFSET_MM + 1e-9 and abs(x[1] - x[3]) <= MAX_OFFSET_MM + 1e-9
        pos, rot, roll = n.tips()
        assert np.all(np.isfinite(pos)) and np.all(np.isfinite(roll))
        np.testing.assert_allclose(rot @ np.swapaxes(rot, -1, -2), np.broadcast_to(np.eye(3), (4, 3, 3)), atol=1e-9)
    assert np.all(np.diff(n.centreline_depth()) > 0)
    assert n.t == pytest.approx(sum(d for *_, d in steps))
