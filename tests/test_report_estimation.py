"""The estimation report: errors against the truth, ±2σ bands, orientation maths, bad input."""

from __future__ import annotations

import json
import re

import _report_data as D
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from needlenav.cli import main
from needlenav.geometry.rotations import orientation_error_deg, quaternion_to_matrix, wrap_deg
from needlenav.report.estimation_report import (
    estimation_report_html,
    heading_deg,
    load_estimation,
    position_figure,
    summary_rows,
)


def _figures(page: str) -> dict:
    match = re.search(r"const figures = (\[.*?\]);\nconst config", page, re.S)
    return {f["id"]: f for f in json.loads(match.group(1).replace("<\\/", "</"))}


def test_report_written_beside_the_estimate_with_all_views(tmp_path):
    est = D.make_estimate(tmp_path)
    assert main(["report", str(est)]) == 0
    page = (tmp_path / "report.html").read_text()
    assert set(_figures(page)) == {"errors", "position", "orientation", "needle3d"}
    assert "truth.csv beside it" in page and "log.csv beside it" in page


def test_depth_is_the_rear_segment_encoder_insertion(tmp_path):
    data = load_estimation(D.make_estimate(tmp_path))
    assert data.depth_label.startswith("insertion depth (mm, rear segment encoder)")
    assert data.depth[0] == 0 and abs(data.depth[-1] - 60.0) < 1e-3  # 1 mm/s for 60 s


def test_band_is_two_sigma_of_pos_std_around_the_estimate(tmp_path):
    data = load_estimation(D.make_estimate(tmp_path))
    fig = position_figure(data)
    band = [t for t in fig.data if t.name == "±2σ (σ = pos_std_mm)" or t.fill == "tonexty"]
    lower = band[0]  # segment 1, x: the filled trace is the lower edge
    p = data.est.position[:, 0, 0]
    std = data.est.pos_std_mm[:, 0]
    np.testing.assert_allclose(lower.y, p - 2 * std)
    upper = fig.data[list(fig.data).index(lower) - 1]
    np.testing.assert_allclose(upper.y, p + 2 * std)
    truth = [t for t in fig.data if t.name == "truth"]
    assert len(truth) == 3 * data.est.n_segments


def test_summary_errors_match_a_direct_computation(tmp_path):
    data = load_estimation(D.make_estimate(tmp_path))
    rows = summary_rows(data)
    err = np.linalg.norm(data.est.position[:, 1] - data.truth.position[:, 1], axis=1)
    assert rows[1][2] == f"{np.median(err):.3g}"
    assert rows[1][3] == f"{np.percentile(err, 95):.3g}"
    inside = np.mean(err <= 2 * data.est.pos_std_mm[:, 1]) * 100
    assert rows[1][-1] == f"{inside:.0f} %"


def test_estimate_alone_plots_over_time_without_error_views(tmp_path):
    est = D.make_estimate(tmp_path, with_truth=False, with_log=False)
    page = estimation_report_html(est)
    assert set(_figures(page)) == {"position", "orientation", "needle3d"}
    assert load_estimation(est).depth_label == "time (s)"


def test_four_segment_estimate(tmp_path):
    est = D.make_estimate(tmp_path, n_segments=4, n_rows=40)
    assert main(["report", str(est)]) == 0
    fig = _figures((tmp_path / "report.html").read_text())["needle3d"]
    tracks = [t for t in fig["data"] if t.get("name", "").endswith("estimated tip track")]
    assert len(tracks) == 4


def test_missing_samples_in_the_estimate_are_gaps_not_errors(tmp_path):
    est = D.make_estimate(tmp_path)
    lines = est.read_text().splitlines()
    cells = lines[10].split(",")
    cells[1:4] = ["", "", ""]
    lines[10] = ",".join(cells)
    est.write_text("\n".join(lines) + "\n")
    assert main(["report", str(est)]) == 0


# ------------------------------------------------------------------------ orientation maths


def test_rotation_matrices_match_scipy():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(20, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    expected = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()
    np.testing.assert_allclose(quaternion_to_matrix(q), expected, atol=1e-12)


def test_orientation_error_is_the_rotation_angle_and_sign_blind():
    q = np.array([1.0, 0, 0, 0])
    r = Rotation.from_rotvec([0, 0, np.radians(30)]).as_quat()
    r = np.array([r[3], r[0], r[1], r[2]])
    assert orientation_error_deg(q, r) == pytest.approx(30.0)
    assert orientation_error_deg(-r, r) == pytest.approx(0.0, abs=1e-6)


def test_heading_of_the_tip_axis():
    r = Rotation.from_euler("ZY", [40, -20], degrees=True).as_quat()  # yaw 40, then pitch up 20
    yaw, pitch = heading_deg(np.array([r[3], r[0], r[1], r[2]]))
    assert yaw == pytest.approx(40.0) and pitch == pytest.approx(20.0)


def test_wrap_deg_into_half_open_interval():
    np.testing.assert_allclose(wrap_deg([190, -190, 180, -180, 0, 540]), [-170, 170, 180, 180, 0, 180])


# ------------------------------------------------------------------------ bad input


def _assert_bad(capsys, target, folder, needle):
    assert main(["report", str(target)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and needle in err, err
    assert not (folder / "report.html").exists()


def test_non_numeric_cell_is_bad_input(tmp_path, capsys):
    est = D.make_estimate(tmp_path)
    text = est.read_text().splitlines()
    cells = text[3].split(",")
    cells[2] = "abc"
    text[3] = ",".join(cells)
    est.write_text("\n".join(text) + "\n")
    _assert_bad(capsys, est, tmp_path, "row 4, column '1_y'")


def test_csv_that_is_not_an_estimate_is_bad_input(tmp_path, capsys):
    D.make_estimate(tmp_path)
    _assert_bad(capsys, tmp_path / "truth.csv", tmp_path, "not an estimate CSV")
    _assert_bad(capsys, tmp_path / "log.csv", tmp_path, "not an estimate CSV")


def test_binary_csv_is_bad_input(tmp_path, capsys):
    (tmp_path / "est.csv").write_bytes(b"\xff\xfe\x00\x81garbage")
    _assert_bad(capsys, tmp_path / "est.csv", tmp_path, "not a text CSV")


def test_truth_with_other_rows_is_bad_input(tmp_path, capsys):
    est = D.make_estimate(tmp_path)
    lines = (tmp_path / "truth.csv").read_text().splitlines()
    (tmp_path / "truth.csv").write_text("\n".join(lines[:-5]) + "\n")
    _assert_bad(capsys, est, tmp_path, "does not match the rows")


def test_non_increasing_time_is_bad_input(tmp_path, capsys):
    est = D.make_estimate(tmp_path, with_truth=False, with_log=False)
    lines = est.read_text().splitlines()
    lines[5], lines[6] = lines[6], lines[5]
    est.write_text("\n".join(lines) + "\n")
    _assert_bad(capsys, est, tmp_path, "strictly increasing")


def test_single_row_estimate_is_bad_input(tmp_path, capsys):
    est = D.make_estimate(tmp_path, with_truth=False, with_log=False)
    lines = est.read_text().splitlines()
    est.write_text("\n".join(lines[:2]) + "\n")
    _assert_bad(capsys, est, tmp_path, "fewer than two rows")


def test_broken_log_beside_the_estimate_is_bad_input(tmp_path, capsys):
    est = D.make_estimate(tmp_path)
    (tmp_path / "log.csv").write_text("t,l1\n0,1\n")
    _assert_bad(capsys, est, tmp_path, "log.csv")


def test_flat_needle_track_is_drawn_with_stretched_lateral_axes_and_says_so(tmp_path):
    from needlenav.report.estimation_report import _aspect

    pos = np.zeros((50, 1, 3))
    pos[:, 0, 0] = np.linspace(0, 100, 50)
    pos[:, 0, 1] = np.linspace(0, 5, 50)
    pos[:, 0, 2] = np.linspace(0, 50, 50)
    aspect, stretch = _aspect(pos)
    np.testing.assert_allclose(aspect, [1.0, 0.25, 0.5])
    np.testing.assert_allclose(stretch, [1.0, 5.0, 1.0])
    page = estimation_report_html(D.make_estimate(tmp_path))
    assert "axes stretched for visibility" in page
