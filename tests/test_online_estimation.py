"""On-line estimation (issue 15): the step API equals the batch filters row for row."""

import dataclasses

import numpy as np
import pytest

from needlenav.errors import BadInputError
from needlenav.estimation.filters import monitoring
from needlenav.estimation.needles import five_dof as fd
from needlenav.estimation.needles.pbn4 import geometric as pg
from needlenav.estimation.needles.pbn4.simulate import simulate
from needlenav.estimation.needles.spbn.simulate import simulate_spbn
from needlenav.estimation.online import make_online, run_online, track_of
from needlenav.estimation.registry import MODELS, make_filter


def _with_gaps(sim, seed):
    """The log with ~8 % of the samples missing and one sensor frozen for a stretch."""
    log = sim.log
    rng = np.random.default_rng(seed)
    drop = rng.random(log.valid.shape) < 0.08
    drop[0] = False
    sens = log.sensors.copy()
    sens[40:55, 0] = sens[40, 0]          # frozen coil: repeats while the encoder advances
    sens[drop] = np.nan
    log = dataclasses.replace(log, sensors=sens, valid=log.valid & ~drop)
    return dataclasses.replace(sim, log=log)


@pytest.fixture(scope="module")
def sims():
    p = simulate("helix", 0.14, 5, length_mm=12.0)
    s = simulate_spbn("p3", 0.14, 5, length_mm=12.0)
    return {"pbn4": _with_gaps(p, 1), "spbn": _with_gaps(s, 2)}


def _same(a, b):
    np.testing.assert_allclose(b.position, a.position, atol=1e-9, rtol=0)
    dots = np.abs(np.sum(a.quaternion * b.quaternion, axis=-1))   # q and -q are one rotation
    np.testing.assert_allclose(dots, 1.0, atol=1e-9)
    np.testing.assert_allclose(b.roll_deg, a.roll_deg, atol=1e-9, rtol=0)
    np.testing.assert_allclose(b.pos_std_mm, a.pos_std_mm, atol=1e-9, rtol=0)
    assert set(a.extras) == set(b.extras)
    for c in a.extras:
        np.testing.assert_allclose(np.asarray(b.extras[c], float), np.asarray(a.extras[c], float), atol=1e-9)


CASES = [(m, f) for m in ("pbn4", "spbn") for f in MODELS[m].filters]


@pytest.mark.parametrize("model,name", CASES)
def test_step_equals_batch_with_missing_samples(sims, model, name):
    sim = sims[model]
    assert (~sim.log.valid).any()
    batch = make_filter(sim.params, name, 3).run(sim.log)
    _same(batch, track_of(run_online(make_online(sim.params, name, 3), sim.log)))


@pytest.mark.parametrize("model,name", [(m, f) for m, f in CASES if f in ("ekf-gated", "ukf", "pf")])
def test_step_equals_batch_with_5dof_axes(sims, model, name):
    sim = sims[model]
    log5 = fd.add_directions(sim.log, sim.truth, 0.5, 9)
    batch = make_filter(sim.params, name, 4).run(log5)
    online = track_of(run_online(make_online(sim.params, name, 4), log5))
    _same(batch, online)
    # the axes are used: without them the estimate differs
    assert not np.allclose(make_filter(sim.params, name, 4).run(sim.log).position, online.position)


def test_the_k_estimate_is_reported_per_step(sims):
    sim = sims["pbn4"]
    steps = run_online(make_online(sim.params, "ekf"), sim.log)
    ks = np.array([s.k for s in steps])
    np.testing.assert_allclose(ks, make_filter(sim.params, "ekf").run(sim.log).extras["k_per_mm2"], rtol=1e-12)
    assert ks[0] == pytest.approx(sim.params.k)
    assert all(s.k is None for s in run_online(make_online(sim.params, "ekf-fixed-k"), sim.log))
    spbn = sims["spbn"]
    assert run_online(make_online(spbn.params, "ekf"), spbn.log)[-1].k > 0


def test_monitor_row_by_row_equals_confidence_columns():
    rng = np.random.default_rng(0)
    T, N = 300, 4
    depth = np.cumsum(rng.uniform(0, 0.2, T))
    dof = np.where(rng.random((T, N)) < 0.9, 3, 0)
    d2 = rng.chisquare(3, (T, N)) * (1 + 3 * (np.arange(T)[:, None] > 150))
    acc = rng.random((T, N)) < 0.8
    acc[100:120, 1] = False                     # a long rejection run
    dof[200:240] = 0                            # a blind stretch
    std = rng.uniform(0, 1.2, (T, N))
    fr = rng.random((T, N)) < 0.02
    want = monitoring.confidence_columns(depth, d2, dof, acc, std, fr)
    mon = monitoring.ConfidenceMonitor(N)
    got = [mon.row(depth[k], d2[k], dof[k], acc[k], std[k], fr[k]) for k in range(T)]
    for c in want:
        np.testing.assert_allclose([g[c] for g in got], want[c])
    assert want["low_confidence"].any() and not want["low_confidence"].all()


def test_online_geometric_is_causal_and_its_batch_twin_is_the_loop():
    sim = simulate("paired", 0.14, 5, length_mm=30.0)
    res = pg.run_geometric_online(sim.log, sim.params)
    assert res.defined[:, 0].mean() > 0.5
    # causal: the estimate of row k is the same when the log stops at k
    k = 200
    cut = dataclasses.replace(sim.log, t=sim.log.t[:k + 1], lengths=sim.log.lengths[:k + 1],
                              sensors=sim.log.sensors[:k + 1], valid=sim.log.valid[:k + 1])
    short = pg.run_geometric_online(cut, sim.params)
    np.testing.assert_array_equal(short.track.position[k], res.track.position[k])
    est = make_online(sim.params, "geometric")
    steps = run_online(est, sim.log)
    np.testing.assert_array_equal(track_of(steps).position, res.track.position)
    assert steps[k].k is None and np.isnan(steps[k].pos_std_mm).all()


def test_bad_rows_are_one_line_errors(sims):
    sim = sims["pbn4"]
    est = make_online(sim.params, "ekf")
    L, S = sim.log.lengths[0], sim.log.sensors[0]
    est.step(0.0, L, S)
    for args, msg in [((0.0, L, S), "strictly increasing"), ((1.0, L[:3], S), "lengths must have shape"),
                      ((1.0, L, S[:, :2]), "sensors must have shape"),
                      ((1.0, np.array([0, 0, np.nan, 0]), S), "finite"),
                      ((float("nan"), L, S), "strictly increasing")]:
        with pytest.raises(BadInputError, match=msg) as e:
            est.step(*args)
        assert "\n" not in str(e.value)
    part = S.copy()
    part[1, 0] = np.nan
    with pytest.raises(BadInputError, match="partly missing"):
        est.step(1.0, L, part)
    gated = make_online(sim.params, "ekf-gated")
    gated.step(0.0, L, S)
    with pytest.raises(BadInputError, match="directions arrived"):
        gated.step(0.1, L, S, np.tile([1.0, 0.0, 0.0], (4, 1)))
    with pytest.raises(BadInputError, match="unknown filter"):
        make_online(sim.params, "kalman")


def test_online_geometric_spbn_defines_the_rear_and_matches_its_offline_frame():
    from needlenav.estimation.metrics import roll_error_deg
    from needlenav.estimation.needles.spbn import geometric as sg

    sim = simulate_spbn("p1", 0.07, 6, length_mm=60.0)
    on = sg.run_geometric_online(sim.log, sim.params)
    off = sg.run_geometric_spbn(sim.log, sim.params)
    steps = run_online(make_online(sim.params, "geometric"), sim.log)
    np.testing.assert_array_equal(track_of(steps).position, on.track.position)
    both = on.defined & off.defined
    assert both.sum() > 100
    err_on = np.abs(roll_error_deg(on.track.roll_deg, sim.truth.roll_deg))[both]
    err_off = np.abs(roll_error_deg(off.track.roll_deg, sim.truth.roll_deg))[both]
    assert np.median(err_on) < 2 * np.median(err_off) + 2.0
