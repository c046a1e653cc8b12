"""Four-segment EKF (4.33-4.39 + roll fix) and the geometric centre-line baseline."""

import dataclasses
import math

import numpy as np
import pytest

from needlenav.errors import BadInputError
from needlenav.estimation import metrics as me
from needlenav.estimation.data import InsertionLog
from needlenav.estimation.needles.pbn4 import ekf as pe
from needlenav.estimation.needles.pbn4 import geometric as pg
from needlenav.estimation.needles.pbn4 import model as pm
from needlenav.estimation.needles.pbn4 import simulate as ps
from needlenav.estimation.registry import get_model, make_filter


def _errors(sim, track):
    depth = sim.log.lengths.min(axis=1)
    et = me.position_error(track.position, sim.truth.position)
    re = np.abs(me.roll_error_deg(track.roll_deg, sim.truth.roll_deg))
    conv = max(me.convergence_length(depth, re[:, i]) for i in range(4))
    after = depth >= 10.0
    return np.median(et[after]), np.percentile(re[after], 95), conv


@pytest.fixture(scope="module")
def helix14():
    return ps.simulate("helix", 0.14, 11)


def test_tip_error_and_roll_meet_the_targets_at_sigma_014(helix14):
    et, roll95, _ = _errors(helix14, pe.make_ekf(helix14.params).run(helix14.log))
    assert et <= 0.15
    assert roll95 <= 5.0


def test_wrong_initial_roll_converges_with_the_fix_and_not_with_the_thesis_filter():
    sim = ps.simulate("planar-s", 0.07, 12)
    p30 = dataclasses.replace(sim.params, initial_roll_deg=30.0)
    _, roll95, conv = _errors(sim, pe.make_ekf(p30).run(sim.log))
    assert conv <= 15.0 and roll95 <= 5.0
    thesis = dataclasses.replace(p30, Qp=np.array(1e-2), Qm_mm2=np.array(1.0))
    _, roll95_t, conv_t = _errors(sim, pe.Pbn4EKF(thesis, roll_init=False, common_prior=False,
                                                  torsion_rate=False).run(sim.log))
    assert conv_t > conv


def test_initial_twist_of_the_needle_is_recovered():
    sim = ps.simulate("helix", 0.07, 13, initial_twist_deg=-25.0)
    track = pe.make_ekf(sim.params).run(sim.log)
    err = np.abs(me.roll_error_deg(track.roll_deg, sim.truth.roll_deg))
    assert err[5:].max() < 6.0


def test_common_roll_fit_recovers_a_twist_from_one_clean_sample():
    needle = pm.Pbn4Needle()
    x = pm.state_from_pose(np.zeros(5), np.array([0.0, 2.0, 0.0, 0.0]), np.full(4, 0.5), needle.eps)
    z = pm.measurement(x, needle.k, needle.eps, needle.offsets()).reshape(4, 3)
    phi, rho2 = pe.common_roll_fit(z, np.ones(4, bool), x, needle.k, needle.eps, needle.offsets())
    assert phi == pytest.approx(0.5, abs=1e-9)
    assert rho2 == pytest.approx(4 * 0.36)
    assert pe.common_roll_fit(z, np.zeros(4, bool), x, needle.k, needle.eps, needle.offsets()) is None


def test_compiled_loop_equals_the_readable_filter():
    sim = ps.simulate("helix-tight", 0.14, 3)
    short = InsertionLog(t=sim.log.t[:120], lengths=sim.log.lengths[:120], sensors=sim.log.sensors[:120],
                         valid=sim.log.valid[:120])
    f = pe.make_ekf(sim.params)
    xs, _, _ = f.run_states(short)
    ref = pe.run_reference(f, short)
    np.testing.assert_allclose(xs, ref, atol=1e-8)


def test_rotated_and_shifted_tracker_frame_gives_the_same_errors():
    from scipy.spatial.transform import Rotation
    M = np.eye(4)
    M[:3, :3] = Rotation.from_euler("zyx", [40, -20, 65], degrees=True).as_matrix()
    M[:3, 3] = [12.0, -40.0, 7.5]
    a = ps.simulate("planar-s", 0.14, 4)
    b = ps.simulate("planar-s", 0.14, 4, insertion_frame=M)
    assert not np.allclose(a.log.sensors, b.log.sensors)
    ea = _errors(a, make_filter(a.params).run(a.log))
    eb = _errors(b, make_filter(b.params).run(b.log))
    np.testing.assert_allclose(ea, eb, rtol=1e-6, atol=1e-9)


def test_missing_samples_are_skipped_cleanly():
    sim = ps.simulate("helix", 0.14, 5, drop_fraction=0.25)
    valid = sim.log.valid.copy()
    sensors = sim.log.sensors.copy()
    valid[200:230] = False          # 3 mm with no sensor at all: prediction only
    sensors[200:230] = np.nan
    log = dataclasses.replace(sim.log, valid=valid, sensors=sensors)
    track = pe.make_ekf(sim.params).run(log)
    assert np.isfinite(track.position).all() and np.isfinite(track.roll_deg).all()
    et, roll95, _ = _errors(sim, track)
    assert et <= 0.15 and roll95 <= 6.0
    # the position uncertainty grows while no sensor reports and shrinks afterwards
    std = track.pos_std_mm[:, 0]
    assert std[229] > std[199] and std[260] < std[229]


def test_state_vectors_of_the_wrong_length_are_bad_input(helix14):
    for n in (15, 16):
        assert pe.make_ekf(dataclasses.replace(helix14.params, Qp=np.full(n, 1e-6))).Q.shape == (16, 16)
    assert pe.Pbn4EKF(dataclasses.replace(helix14.params, Qp=np.full(15, 1e-6))).Q.shape == (15, 15)
    with pytest.raises(BadInputError, match="Qp"):
        pe.Pbn4EKF(dataclasses.replace(helix14.params, Qp=np.full(16, 1e-6)))
    with pytest.raises(BadInputError, match="Qp"):
        pe.make_ekf(dataclasses.replace(helix14.params, Qp=np.full(11, 1e-6)))
    with pytest.raises(BadInputError, match="P0"):
        pe.Pbn4EKF(dataclasses.replace(helix14.params, P0=np.full(3, 1e-6)))
    with pytest.raises(BadInputError, match="4 segments"):
        two = InsertionLog(t=helix14.log.t, lengths=helix14.log.lengths[:, :2],
                           sensors=helix14.log.sensors[:, :2], valid=helix14.log.valid[:, :2])
        pe.Pbn4EKF(helix14.params).run(two)


def test_registry_knows_pbn4():
    m = get_model("pbn4")
    assert m.n_segments == 4 and set(m.profiles) == set(ps.PROFILES)


# ---------------------------------------------------------------------- geometric baseline

def test_geometric_pose_is_defined_only_where_segments_are_side_by_side():
    sim = ps.simulate("planar-c", 0.0, 0)
    g = pg.run_geometric_pbn4(sim.log, sim.params)
    lead = sim.log.lengths.max(axis=1) - sim.log.lengths.min(axis=1)
    assert not g.defined[lead > 3.0].any()
    assert g.defined[(lead < 0.5) & (sim.log.t > 0.5)].mean() > 0.9
    assert np.isnan(g.track.roll_deg[~g.defined]).all()
    code = g.track.extras["geometric_reason"]
    assert set(code[lead > 3.0]) == {4.0}                        # "segments not side by side"
    assert pg.REASONS[int(code[-1])] != "defined" and (code[g.defined[:, 0]] == 0).all()


def test_geometric_orientation_is_right_on_clean_paired_data():
    sim = ps.simulate("paired", 0.0, 0, initial_twist_deg=20.0)
    g = pg.run_geometric_pbn4(sim.log, sim.params)
    d = g.defined
    assert d.mean() > 0.9
    re = np.abs(me.roll_error_deg(g.track.roll_deg, sim.truth.roll_deg))[d]
    oe = me.orientation_error_deg(g.track.quaternion, sim.truth.quaternion)[d]
    assert np.median(re) < 1.0 and np.median(oe) < 1.5
    et = me.position_error(g.track.position, sim.truth.position)[d]
    assert np.median(et) < 0.05


# ---------------------------------------------------------------------- observability

def test_roll_information_comes_from_the_distance_to_the_insertion_axis():
    from needlenav.bench.estimation import observability as po

    needle = pm.Pbn4Needle()
    straight = pm.state_from_pose(np.zeros(5), np.zeros(4), np.zeros(4), needle.eps)
    off_axis = pm.state_from_pose(np.array([60.0, 4.0, 0.0, 0.0, 0.1]), np.full(4, 60.0), np.zeros(4), needle.eps)
    info = po.roll_information(np.stack([straight, off_axis]), needle, 0.14)
    # on the axis only the 0.6 mm lumen offsets: sigma / rho per sensor, / 2 for the common twist
    np.testing.assert_allclose(info["rho"][0], 0.6, atol=1e-12)
    np.testing.assert_allclose(info["std_known_deg"][0], math.degrees(0.14 / 0.6), rtol=1e-9)
    assert info["common_std_known_deg"][0] == pytest.approx(math.degrees(0.14 / 1.2), rel=1e-9)
    # 4 mm off the axis roll is far better seen — if the pose is trusted; with the pose free
    # the common twist is back at the lumen level
    assert info["common_std_known_deg"][1] < 0.25 * info["common_std_known_deg"][0]
    assert info["common_std_free_deg"][1] > 3.0 * info["common_std_known_deg"][1]
    assert np.all(info["std_free_deg"] >= info["std_known_deg"] - 1e-9)
