"""5-DoF sensors: the sensor axis is the tip frame's x axis; Jacobians; the update uses it."""

import numpy as np
import pytest

from needlenav.estimation import metrics
from needlenav.estimation.needles import five_dof as fd
from needlenav.estimation.needles.spbn import model as sm


def _fd_jac(fun, x, h=1e-7):
    J = np.zeros((fun(x).shape[0], x.shape[0]))
    for j in range(x.shape[0]):
        a, b = x.copy(), x.copy()
        a[j] += h
        b[j] -= h
        J[:, j] = (fun(a) - fun(b)) / (2 * h)
    return J


@pytest.mark.parametrize("delta", [6.0, -4.0, 0.0])
def test_spbn_direction_jacobian_matches_finite_differences(delta):
    rng = np.random.default_rng(3)
    eps = sm.epsilon(1.25)
    for _ in range(5):
        x = np.zeros(sm.N_STATES)
        x[:5] = [rng.normal(), rng.normal(), rng.normal(scale=0.2), delta + rng.normal(scale=0.5), 5e-4]
        x[sm.IPHI_A], x[sm.IPHI_B] = rng.normal(scale=0.5, size=2)
        u, J = fd.spbn_directions_and_jacobian(x, eps)
        np.testing.assert_allclose(np.linalg.norm(u.reshape(2, 3), axis=1), 1.0, atol=1e-12)
        np.testing.assert_allclose(J, _fd_jac(lambda y: fd.spbn_directions(y, eps), x), atol=1e-6)


def test_spbn_direction_is_the_tip_frame_x_axis():
    eps = sm.epsilon(1.25)
    x = np.zeros(sm.N_STATES)
    x[:5] = [3.0, 1.0, 0.3, 5.0, 4e-4]
    x[sm.IPHI_A], x[sm.IPHI_B] = 0.4, -0.2
    _, rot = sm.tip_poses(x, eps)
    np.testing.assert_allclose(fd.spbn_directions(x, eps).reshape(2, 3), rot[:, :, 0], atol=1e-12)


def test_pbn4_direction_is_the_tip_x_axis_and_its_jacobian_is_consistent():
    from needlenav.estimation.needles.pbn4 import model as pm
    from needlenav.estimation.needles.pbn4.simulate import simulate

    sim = simulate("helix", 0.07, 3, length_mm=40.0)
    needle = pm.Pbn4Needle(radius_mm=sim.params.radius_mm, k=sim.params.k)
    x = pm.state_from_pose(np.array([30.0, 2.0, -1.0, 0.1, -0.2]), sim.log.lengths[200],
                           np.array([0.1, 0.2, -0.1, 0.05]), needle.eps)
    _, rot = pm.tip_poses(x, needle)
    u, J = fd.pbn4_directions_and_jacobian(x, needle.k, needle.eps)
    np.testing.assert_allclose(u.reshape(4, 3), rot[:, :, 0], atol=1e-12)
    np.testing.assert_allclose(J, _fd_jac(lambda y: fd.pbn4_directions(y, needle.k, needle.eps), x, 1e-5),
                               atol=1e-6)


def test_simulated_directions_are_unit_noisy_and_missing_with_the_position():
    from needlenav.estimation.needles.spbn.simulate import simulate_spbn

    sim = simulate_spbn("p1", 0.07, 1, length_mm=20.0, drop_fraction=0.1)
    exact = fd.add_directions(sim.log, sim.truth, 0.0, 0)
    v = sim.log.valid
    np.testing.assert_allclose(exact.directions[v], fd.directions_from_track(sim.truth.quaternion)[v], atol=1e-12)
    noisy = fd.add_directions(sim.log, sim.truth, 0.5, 0).directions
    assert np.all(np.isnan(noisy[~sim.log.valid]))
    v = noisy[sim.log.valid]
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-12)
    ang = np.degrees(np.arccos(np.clip(np.sum(v * exact.directions[sim.log.valid], axis=1), -1, 1)))
    # angle of a 2-D Gaussian of std 0.5 deg: Rayleigh, median 0.5 * sqrt(2 ln 2) = 0.59 deg
    assert 0.45 < np.median(ang) < 0.75


def _roll_stats(sim, track):
    depth = sim.log.lengths.min(axis=1)
    late = depth >= 10.0
    roll = np.abs(metrics.roll_error_deg(track.roll_deg, sim.truth.roll_deg))
    return float(np.percentile(roll[late], 95))


@pytest.mark.parametrize("kind", ["ekf-gated", "ukf"])
def test_directions_improve_the_roll_of_a_steering_insertion(kind):
    from needlenav.estimation.needles.spbn.simulate import simulate_spbn
    from needlenav.estimation.registry import make_filter

    sim = simulate_spbn("p3", 0.28, 44, length_mm=60.0)
    with_dir = fd.add_directions(sim.log, sim.truth, 0.5, 45)
    r3 = _roll_stats(sim, make_filter(sim.params, kind).run(sim.log))
    r5 = _roll_stats(sim, make_filter(sim.params, kind).run(with_dir))
    assert r5 < r3


def test_directions_survive_the_log_file_and_a_rotated_tracker_frame(tmp_path):
    from scipy.spatial.transform import Rotation

    from needlenav.estimation.needles.spbn.simulate import simulate_spbn
    from needlenav.estimation.registry import make_filter
    from needlenav.io.insertion_log import read_insertion_log, write_insertion_log

    M = np.eye(4)
    M[:3, :3] = Rotation.from_euler("zyx", [70, 10, -30], degrees=True).as_matrix()
    M[:3, 3] = [5.0, 60.0, -20.0]
    a = simulate_spbn("p2", 0.14, 8, length_mm=30.0)
    b = simulate_spbn("p2", 0.14, 8, length_mm=30.0, insertion_frame=M)
    # noise-free axes: the noise's perpendicular basis depends on the frame it is drawn in
    la = fd.add_directions(a.log, a.truth, 0.0, 9)
    lb = fd.add_directions(b.log, b.truth, 0.0, 9)
    write_insertion_log(tmp_path / "log.csv", lb)
    lb2 = read_insertion_log(tmp_path / "log.csv", 2)
    assert lb2.directions is not None
    np.testing.assert_allclose(lb2.directions, lb.directions, atol=1e-9, equal_nan=True)
    ta = make_filter(a.params, "ukf").run(la)
    tb = make_filter(b.params, "ukf").run(lb2)
    np.testing.assert_allclose(_roll_stats(a, ta), _roll_stats(b, tb), rtol=1e-5)


@pytest.mark.parametrize("model", ["spbn", "pbn4"])
def test_ekf_gated_is_the_sequential_gated_ekf_and_ekf_leaves_the_axes_alone(model):
    """``ekf-gated`` on a 5-DoF log is the gated sequential EKF on the model's adapter (what
    ``ekf`` silently became on such logs before it had a name of its own); ``ekf`` is the
    model's own EKF on the positions, the same with or without the axes."""
    from needlenav.estimation.filters.sequential import GatedEKF
    from needlenav.estimation.needles.pbn4.adapter import Pbn4Adapter
    from needlenav.estimation.needles.pbn4.simulate import simulate
    from needlenav.estimation.needles.spbn.adapter import SpbnAdapter
    from needlenav.estimation.needles.spbn.simulate import simulate_spbn
    from needlenav.estimation.registry import make_filter

    if model == "spbn":
        sim, adapter = simulate_spbn("p3", 0.28, 46, length_mm=30.0), SpbnAdapter
    else:
        sim, adapter = simulate("helix", 0.14, 47, length_mm=20.0), Pbn4Adapter
    log5 = fd.add_directions(sim.log, sim.truth, 0.5, 48)
    got = make_filter(sim.params, "ekf-gated", 3).run(log5)
    want = GatedEKF(adapter(sim.params), 3).run(log5)
    np.testing.assert_array_equal(got.position, want.position)
    np.testing.assert_array_equal(got.quaternion, want.quaternion)
    np.testing.assert_array_equal(got.pos_std_mm, want.pos_std_mm)
    assert got.extras.keys() == want.extras.keys()
    for k in got.extras:
        np.testing.assert_array_equal(got.extras[k], want.extras[k])
    # the gated EKF does use the axes
    assert not np.array_equal(make_filter(sim.params, "ekf-gated", 3).run(sim.log).position, got.position)
    plain, five = (make_filter(sim.params, "ekf").run(lg) for lg in (sim.log, log5))
    np.testing.assert_array_equal(five.position, plain.position)
    np.testing.assert_array_equal(five.roll_deg, plain.roll_deg)
    assert "low_confidence" in five.extras
