"""`needlenav simulate --model pbn4` and `needlenav estimate` on its output (CONTRACTS §4, N = 4)."""

import csv

import numpy as np
import pytest

from needlenav.cli import main
from needlenav.estimation.needles.pbn4.simulate import PROFILES
from needlenav.io.estimate_csv import read_track
from needlenav.io.insertion_log import log_columns, read_insertion_log
from needlenav.io.params import read_params


def _header(path):
    with open(path, newline="") as fh:
        return next(csv.reader(fh))


@pytest.fixture(scope="module")
def simdir(tmp_path_factory):
    out = tmp_path_factory.mktemp("pbn4") / "sim"
    assert main(["simulate", "--model", "pbn4", "--profile", "helix", "--sigma", "0.14",
                 "--seed", "3", "--out", str(out)]) == 0
    return out


def test_simulate_writes_the_contract_files_with_four_segments(simdir):
    assert sorted(p.name for p in simdir.iterdir()) == ["log.csv", "params.toml", "truth.csv"]
    assert _header(simdir / "log.csv") == log_columns(4)
    truth = _header(simdir / "truth.csv")
    assert truth[0] == "t" and len(truth) == 1 + 4 * 8
    assert truth[1:9] == [f"true_1_{f}" for f in ["x", "y", "z", "qw", "qx", "qy", "qz", "roll_deg"]]
    assert truth[-1] == "true_4_roll_deg"
    p = read_params(simdir / "params.toml")
    assert p.model == "pbn4" and p.sensor_offsets_mm.shape == (4, 3)
    log = read_insertion_log(simdir / "log.csv", 4)
    assert len(log) == 1101
    np.testing.assert_allclose(log.lengths.min(axis=1), log.t, atol=1e-9)   # v1 = 1 mm/s
    tr = read_track(simdir / "truth.csv")
    np.testing.assert_allclose(tr.position[0, np.argmin(log.lengths[0])], 0.0, atol=1e-12)


def test_simulate_is_reproducible(simdir, tmp_path):
    out = tmp_path / "again"
    assert main(["simulate", "--model", "pbn4", "--profile", "helix", "--sigma", "0.14",
                 "--seed", "3", "--out", str(out)]) == 0
    for name in ("log.csv", "truth.csv", "params.toml"):
        assert (out / name).read_text() == (simdir / name).read_text()


def test_estimate_on_the_simulation(simdir, tmp_path):
    est = tmp_path / "est.csv"
    assert main(["estimate", "--params", str(simdir / "params.toml"), "--log", str(simdir / "log.csv"),
                 "--out", str(est)]) == 0
    cols = _header(est)
    assert cols[:10] == ["t", "1_x", "1_y", "1_z", "1_qw", "1_qx", "1_qy", "1_qz", "1_roll_deg", "1_pos_std_mm"]
    assert "4_pos_std_mm" in cols
    e, t = read_track(est), read_track(simdir / "truth.csv")
    assert e.position.shape == (1101, 4, 3)
    assert np.median(np.linalg.norm(e.position - t.position, axis=-1)) < 0.15


def test_help_lists_the_pbn4_profiles(capsys):
    with pytest.raises(SystemExit):
        main(["simulate", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for name in PROFILES:
        assert name in text


def test_default_profile_is_the_first(tmp_path):
    out = tmp_path / "d"
    assert main(["simulate", "--model", "pbn4", "--out", str(out)]) == 0
    assert read_params(out / "params.toml").simulation["profile"] == "planar-c"


def test_unknown_profile_exits_2_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "x"
    assert main(["simulate", "--model", "pbn4", "--profile", "p1", "--out", str(out)]) == 2
    assert "profile" in capsys.readouterr().err
    assert not out.exists()


def test_two_segment_log_with_pbn4_params_exits_2(simdir, tmp_path, capsys):
    spbn = tmp_path / "spbn"
    assert main(["simulate", "--model", "spbn", "--out", str(spbn)]) == 0
    est = tmp_path / "e.csv"
    assert main(["estimate", "--params", str(simdir / "params.toml"), "--log", str(spbn / "log.csv"),
                 "--out", str(est)]) == 2
    err = capsys.readouterr().err
    assert "l3" in err and len(err.strip().splitlines()) == 1
    assert not est.exists()


def test_wrong_length_qp_exits_2(simdir, tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    text = (simdir / "params.toml").read_text()
    start = text.index("Qp = [")
    end = text.index("]", start)
    bad.write_text(text[:start] + "Qp = [1e-6, 1e-6, 1e-6]" + text[end + 1:])
    est = tmp_path / "e.csv"
    assert main(["estimate", "--params", str(bad), "--log", str(simdir / "log.csv"), "--out", str(est)]) == 2
    assert "Qp" in capsys.readouterr().err
    assert not est.exists()


def test_four_segment_bench_section_writes_its_table_and_resumes(tmp_path, monkeypatch):
    from needlenav.bench.estimation import pbn4 as b4

    monkeypatch.setattr(b4, "_config", lambda quick: {"version": 1, "quick": True, "cases": ["helix"],
                                                      "sigmas": [0.14], "repetitions": 1, "skip_mm": 10.0})
    md = b4.run_pbn4_section(tmp_path, quick=True)
    out = tmp_path / "pbn4"
    assert "Four-segment PBN" in md and "0.57" in md
    rows = list(csv.DictReader(open(out / "results.csv")))
    assert [r["method"] for r in rows] == ["ekf", "ekf-fixed-k", "ekf-thesis", "geometric"]
    assert _header(out / "results.csv")[:11] == ["method", "case", "sigma_mm", "repetition", "e_t_median_mm",
                                                 "e_t_p95_mm", "roll_median_deg", "roll_p95_deg",
                                                 "orientation_median_deg", "convergence_mm", "steps_per_s"]
    ekf = rows[0]
    assert float(ekf["e_t_median_mm"]) < 0.15 and float(ekf["rmse_x_mm"]) > 0
    n = len((out / "jobs.jsonl").read_text().splitlines())
    b4.run_pbn4_section(tmp_path, quick=True)                     # resumes: nothing recomputed
    assert len((out / "jobs.jsonl").read_text().splitlines()) == n
