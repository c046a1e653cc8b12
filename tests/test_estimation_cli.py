"""`needlenav simulate` and `needlenav estimate` end to end: files, exit codes, nothing written on error."""

import numpy as np
import pytest

from needlenav.cli import main
from needlenav.estimation import metrics
from needlenav.io.estimate_csv import read_track


def _simulate(tmp_path, *extra, name="sim"):
    out = tmp_path / name
    assert main(["simulate", "--model", "spbn", "--out", str(out), *extra]) == 0
    return out


def test_simulate_then_estimate_reproduces_the_truth(tmp_path):
    sim = _simulate(tmp_path, "--profile", "p2", "--sigma", "0.14", "--seed", "3")
    assert sorted(p.name for p in sim.iterdir()) == ["log.csv", "params.toml", "truth.csv"]
    est_path = tmp_path / "est.csv"
    assert main(["estimate", "--params", str(sim / "params.toml"), "--log", str(sim / "log.csv"),
                 "--out", str(est_path)]) == 0
    est, truth = read_track(est_path), read_track(sim / "truth.csv")
    assert est.position.shape == truth.position.shape == (1101, 2, 3)
    et = metrics.position_error(est.position, truth.position)[100:]
    roll = np.abs(metrics.roll_error_deg(est.roll_deg, truth.roll_deg))[100:]
    assert np.median(et) < 0.15 and np.percentile(roll, 95) < 5.0


def test_simulate_is_deterministic_per_seed(tmp_path):
    a = _simulate(tmp_path, "--seed", "7", name="a")
    b = _simulate(tmp_path, "--seed", "7", name="b")
    for f in ("log.csv", "truth.csv"):
        assert (a / f).read_text() == (b / f).read_text()


@pytest.mark.parametrize("args, match", [
    (["--model", "spbn3"], "unknown model"),
    (["--model", "spbn", "--profile", "p9"], "unknown spbn profile 'p9'"),
    (["--model", "spbn", "--sigma", "-1"], "--sigma"),
    (["--model", "spbn", "--sigma", "abc"], "--sigma"),
    (["--model", "spbn", "--seed", "x"], "--seed"),
])
def test_bad_simulate_arguments_exit_2_and_write_nothing(tmp_path, capsys, args, match):
    out = tmp_path / "out"
    assert main(["simulate", *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert match in err and err.count("\n") == 1
    assert not out.exists()


def test_bad_log_exits_2_naming_file_row_column_and_writes_nothing(tmp_path, capsys):
    sim = _simulate(tmp_path)
    lines = (sim / "log.csv").read_text().splitlines()
    lines[5] = lines[5].replace(lines[5].split(",")[3], "oops", 1)
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(lines) + "\n")
    out = tmp_path / "est.csv"
    assert main(["estimate", "--params", str(sim / "params.toml"), "--log", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "row 6" in err and "s1_x" in err
    assert not out.exists()


def test_bad_params_exit_2(tmp_path, capsys):
    sim = _simulate(tmp_path)
    bad = tmp_path / "p.toml"
    bad.write_text((sim / "params.toml").read_text().replace("radius_mm", "radius"))
    out = tmp_path / "est.csv"
    assert main(["estimate", "--params", str(bad), "--log", str(sim / "log.csv"), "--out", str(out)]) == 2
    assert "unknown key 'radius'" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("name", ["kalman", "EKF", "ekf-5dof", ""])
def test_unknown_filter_is_bad_input(tmp_path, capsys, name):
    sim = _simulate(tmp_path)
    out = tmp_path / "est.csv"
    assert main(["estimate", "--params", str(sim / "params.toml"), "--log", str(sim / "log.csv"),
                 "--filter", name, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "unknown filter" in err and "ekf-gated" in err and err.count("\n") == 1
    assert not out.exists()


def test_known_filter_without_an_implementation_for_the_model_is_bad_input(tmp_path, capsys, monkeypatch):
    import dataclasses
    from types import MappingProxyType

    from needlenav.estimation import registry

    sim = _simulate(tmp_path)
    out = tmp_path / "est.csv"
    spbn = registry.MODELS["spbn"]
    lacking = dataclasses.replace(spbn, filters={k: v for k, v in spbn.filters.items() if k != "pf"})
    monkeypatch.setattr(registry, "MODELS", MappingProxyType({**registry.MODELS, "spbn": lacking}))
    assert main(["estimate", "--params", str(sim / "params.toml"), "--log", str(sim / "log.csv"),
                 "--filter", "pf", "--out", str(out)]) == 2
    assert "is not available for model 'spbn'" in capsys.readouterr().err
    assert not out.exists()


def _with_axes(tmp_path, sim_dir):
    """sim_dir's log with 5-DoF axis columns (the true tip axes, 0.5 deg noise) beside it."""
    from needlenav.estimation.needles.five_dof import add_directions
    from needlenav.io.insertion_log import read_insertion_log, write_insertion_log

    log = read_insertion_log(sim_dir / "log.csv", 2)
    path = tmp_path / "log5.csv"
    write_insertion_log(path, add_directions(log, read_track(sim_dir / "truth.csv", truth=True), 0.5, 1))
    return path


def test_ekf_on_a_log_with_axes_says_in_one_line_that_they_are_not_used(tmp_path, capsys):
    sim = _simulate(tmp_path, "--profile", "p3", "--seed", "2")
    log5 = _with_axes(tmp_path, sim)
    args = ["estimate", "--params", str(sim / "params.toml")]
    capsys.readouterr()
    assert main(args + ["--log", str(sim / "log.csv"), "--out", str(tmp_path / "plain.csv")]) == 0
    assert capsys.readouterr().err == ""
    assert main(args + ["--log", str(log5), "--out", str(tmp_path / "ekf5.csv")]) == 0
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not used" in err and "--filter ekf-gated" in err and str(log5) in err
    # the axes really are not used: the same estimate as without them
    assert (tmp_path / "ekf5.csv").read_bytes() == (tmp_path / "plain.csv").read_bytes()
    for name in ("ekf-gated", "ukf"):
        assert main(args + ["--log", str(log5), "--filter", name, "--out", str(tmp_path / f"{name}.csv")]) == 0
        assert capsys.readouterr().err == ""
    assert (tmp_path / "ekf-gated.csv").read_bytes() != (tmp_path / "plain.csv").read_bytes()


def test_ekf_note_on_axes_never_adds_a_second_line_to_a_bad_input_error(tmp_path, capsys):
    sim = _simulate(tmp_path, "--profile", "p3", "--seed", "2")
    log5 = _with_axes(tmp_path, sim)
    folder = tmp_path / "a_folder"
    folder.mkdir()
    capsys.readouterr()
    assert main(["estimate", "--params", str(sim / "params.toml"), "--log", str(log5), "--out", str(folder)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not used" not in err


def test_estimate_help_says_which_filters_use_the_axes(capsys):
    with pytest.raises(SystemExit):
        main(["estimate", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "ekf, ekf-gated, ukf, pf" in out and "ukf and pf also use the 5-DoF sensor axes" in out


def test_simulate_help_lists_the_profiles(capsys):
    with pytest.raises(SystemExit):
        main(["simulate", "--help"])
    assert "p1..p4" in capsys.readouterr().out


def test_estimation_bench_quick_writes_contract_files_and_resumes(tmp_path, monkeypatch):
    import csv
    import json

    from needlenav.bench.estimation import filters, leader, mismatch, pbn4, run_estimation_bench
    from needlenav.errors import BadInputError

    # the two-segment study only (the four-segment section has its own tests)
    monkeypatch.setattr(pbn4, "run_pbn4_section", lambda out, quick, progress: "")
    # and without the filter comparison (tests/test_faults.py covers it), the leader table
    # and the mismatch section (tests/test_estimation_mismatch.py)
    monkeypatch.setattr(filters, "bench_section", lambda out, quick, progress: ("", [], {}))
    monkeypatch.setattr(mismatch, "bench_section", lambda out, quick, progress: ("", [], {}))
    monkeypatch.setattr(leader, "run_section", lambda out, quick: ("", {}))

    out = tmp_path / "bench"
    run_estimation_bench(out, quick=True)
    for name in ("results.csv", "summary.json", "report.md", "fig_4_5.png"):
        assert (out / name).exists()
    with open(out / "results.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0])[:11] == ["method", "case", "sigma_mm", "repetition", "e_t_median_mm", "e_t_p95_mm",
                                  "roll_median_deg", "roll_p95_deg", "orientation_median_deg",
                                  "convergence_mm", "steps_per_s"]
    # --quick keeps the thesis's filter beside ours at every sigma
    assert {r["method"] for r in rows} == {"ekf", "ekf-thesis", "geometric"} and len(rows) == 12
    assert {r["sigma_mm"] for r in rows if r["method"] == "ekf-thesis"} == {"0.07", "0.28"}
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) == {"ekf", "ekf-thesis", "geometric"}
    assert "ekf-thesis" in (out / "report.md").read_text()
    assert summary["ekf"]["median"]["e_t_median_mm"] < summary["geometric"]["median"]["e_t_median_mm"]
    assert "Fig. 4.5 table" in (out / "report.md").read_text()
    n_jobs = len((out / "jobs.jsonl").read_text().splitlines())
    before = (out / "results.csv").read_text()
    run_estimation_bench(out, quick=True)  # resumes: nothing re-run
    assert len((out / "jobs.jsonl").read_text().splitlines()) == n_jobs
    strip = lambda text: [",".join(r.split(",")[:10]) for r in text.splitlines()]  # noqa: E731
    assert strip((out / "results.csv").read_text()) == strip(before)
    with pytest.raises(BadInputError, match="other settings"):
        run_estimation_bench(out, quick=False)


def test_every_registry_entry_resolves_to_its_implementation():
    """The table names its implementations as "module:attr" (loaded on first use), which no
    import checker sees: resolve each, so a typo fails here and not at a user's first call."""
    import dataclasses

    from needlenav.estimation import registry

    for model in registry.MODELS.values():
        for ref in (model.simulate, model.run_geometric, *model.filters.values()):
            parts = [ref.ref] if isinstance(ref, registry.Lazy) else [
                f"filters.sequential:{ref.filter}", ref.adapter]
            for part in parts:
                assert callable(registry._resolve(part)), (model.name, part)
        assert dataclasses.is_dataclass(model)
