"""`--filter ekf-thesis`: the thesis's filter with the thesis's own settings (Table 4.1 for the
sPBN, §4.3.2 for the PBN4), registered in the one table, overriding the file's tuning."""

import dataclasses

import numpy as np
import pytest

from needlenav.cli import main
from needlenav.estimation import metrics
from needlenav.estimation.needles.pbn4 import defaults as pd
from needlenav.estimation.needles.pbn4.ekf import Pbn4EKF
from needlenav.estimation.needles.spbn import defaults as sd
from needlenav.estimation.needles.spbn.ekf import SpbnEKF
from needlenav.estimation.registry import FILTER_NAMES, get_model, make_filter
from needlenav.io.estimate_csv import read_track


def test_table_4_1_values_are_the_thesis_filter_settings():
    # Table 4.1, "EKF" columns: Q_p = 10^-9, Q_m = 1 (mm^2); §4.3.2 for the four-segment PBN
    assert sd.THESIS_QP == 1e-9 and sd.THESIS_QM_MM2 == 1.0
    assert pd.THESIS_QP == 1e-2 and pd.THESIS_QM_MM2 == 1.0


def test_spbn_ekf_thesis_is_registered_with_table_4_1_and_no_coupling():
    assert "ekf-thesis" in FILTER_NAMES
    sim = get_model("spbn").simulate("p1", 0.07, 0, length_mm=5.0)
    # a file tuned otherwise: the thesis's filter ignores that tuning
    tuned = dataclasses.replace(sim.params, Qp=np.array(1e-3), Qm_mm2=np.array(0.01), coupling_deg=3.0, gate=9.0)
    f = make_filter(tuned, "ekf-thesis")
    assert isinstance(f, SpbnEKF)
    np.testing.assert_array_equal(f.Q, np.eye(11) * 1e-9)
    np.testing.assert_array_equal(f.R, np.eye(6) * 1.0)
    assert f.r_c == 0.0 and f.gate == 0.0
    ours = make_filter(tuned, "ekf").inner
    assert ours.r_c > 0 and not np.allclose(ours.Q, f.Q)


def test_pbn4_ekf_thesis_is_the_15_state_filter_with_the_in_gel_settings():
    sim = get_model("pbn4").simulate("planar-c", 0.07, 0, length_mm=5.0)
    f = make_filter(sim.params, "ekf-thesis")
    assert isinstance(f, Pbn4EKF)
    assert f.n_state == 15 and not f.torsion_rate and not f.roll_init and not f.common_prior
    np.testing.assert_array_equal(f.Q, np.eye(15) * 1e-2)
    np.testing.assert_array_equal(f.R, np.eye(12) * 1.0)


def test_thesis_filter_rolls_worse_than_ours_at_sigma_4():
    sim = get_model("spbn").simulate("p1", 0.28, 1)
    late = np.repeat((sim.log.lengths.min(axis=1) >= 10.0)[:, None], 2, axis=1)
    p95 = {}
    for name in ("ekf", "ekf-thesis"):
        tr = make_filter(sim.params, name).run(sim.log)
        p95[name] = np.percentile(np.abs(metrics.roll_error_deg(tr.roll_deg, sim.truth.roll_deg))[late], 95)
    assert p95["ekf-thesis"] > 1.5 * p95["ekf"]


@pytest.mark.parametrize("model", ["spbn", "pbn4"])
def test_estimate_command_accepts_ekf_thesis(tmp_path, model):
    sim = tmp_path / "sim"
    assert main(["simulate", "--model", model, "--sigma", "0.07", "--seed", "2", "--out", str(sim)]) == 0
    out = tmp_path / "est.csv"
    assert main(["estimate", "--params", str(sim / "params.toml"), "--log", str(sim / "log.csv"),
                 "--filter", "ekf-thesis", "--out", str(out)]) == 0
    est, truth = read_track(out), read_track(sim / "truth.csv")
    assert np.median(metrics.position_error(est.position, truth.position)[100:]) < 0.5
