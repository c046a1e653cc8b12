"""LOG.csv, PARAMS.toml, EST.csv/truth.csv: round trips and every bad input of CONTRACTS §4."""

import numpy as np
import pytest

from needlenav.errors import BadInputError
from needlenav.estimation.data import EstimationParams
from needlenav.estimation.needles.spbn.ekf import SpbnEKF
from needlenav.estimation.needles.spbn.simulate import simulate_spbn
from needlenav.io.estimate_csv import read_track, write_track
from needlenav.io.insertion_log import read_insertion_log, write_insertion_log
from needlenav.io.params import parse_params, read_params, write_params

HEADER = "t,l1,l2,s1_x,s1_y,s1_z,s2_x,s2_y,s2_z"
ROWS = ["0,0,0,-1,0.6,0,-1,-0.6,0", "0.1,0.1,0.1,-0.9,0.6,0,-0.9,-0.6,0", "0.2,0.2,0.2,-0.8,0.6,0,,,"]


def _write(tmp_path, lines, name="log.csv"):
    p = tmp_path / name
    p.write_text("\n".join(lines) + "\n")
    return p


def test_log_round_trip_keeps_missing_cells(tmp_path):
    sim = simulate_spbn("p1", 0.07, 0, length_mm=5.0, drop_fraction=0.3)
    p = tmp_path / "log.csv"
    write_insertion_log(p, sim.log)
    log = read_insertion_log(p, 2)
    np.testing.assert_array_equal(log.valid, sim.log.valid)
    np.testing.assert_allclose(log.sensors[log.valid], sim.log.sensors[sim.log.valid], rtol=1e-9)
    np.testing.assert_allclose(log.lengths, sim.log.lengths, rtol=1e-9)
    assert ",," in p.read_text()


def test_log_reads_missing_samples_and_optional_directions(tmp_path):
    lines = [HEADER + ",s1_ux,s1_uy,s1_uz,extra"] + [r + ",1,0,0,x" for r in ROWS]
    log = read_insertion_log(_write(tmp_path, lines), 2)
    assert log.valid.tolist() == [[True, True], [True, True], [True, False]]
    assert np.isnan(log.sensors[2, 1]).all()
    np.testing.assert_allclose(log.directions[:, 0], [[1, 0, 0]] * 3)
    assert np.isnan(log.directions[:, 1]).all()


@pytest.mark.parametrize("lines, match", [
    (["t,l1,l2,s1_x,s1_y,s1_z,s2_x,s2_y"] + [r.rsplit(",", 1)[0] for r in ROWS], r"column 's2_z': missing column"),
    (["t,l1,s1_x,s1_y,s1_z,s2_x,s2_y,s2_z"] + ROWS, r"column 'l2': missing column"),
    ([HEADER, ROWS[0], ROWS[1], "0.1,0.2,0.2,-0.8,0.6,0,-1,0,0"], r"row 4, column 't': time must be strictly increasing"),
    ([HEADER, ROWS[0], "0.1,0.1,abc,-0.9,0.6,0,-0.9,-0.6,0"], r"row 3, column 'l2': not a number: 'abc'"),
    ([HEADER, ROWS[0], "0.1,0.1,0.1,-0.9,nan,0,-0.9,-0.6,0"], r"row 3, column 's1_y': not a finite number"),
    ([HEADER, ROWS[0], ",0.1,0.1,-0.9,0.6,0,-0.9,-0.6,0"], r"row 3, column 't': empty cell"),
    ([HEADER, "0,0,0,-1,0.6,0,,,", "0.1,0.1,0.1,-0.9,0.6,0,,,"], r"column 's2_x': sensor 2 has no sample"),
    ([HEADER, ROWS[0]], r"at least two sample rows"),
    ([HEADER], r"at least two sample rows"),
    ([], r"empty log"),
    ([HEADER + ",t"] + [r + ",1" for r in ROWS], r"column 't': duplicate column name"),
    ([HEADER + ",l3,l4"] + [r + ",1,1" for r in ROWS], r"column 'l3': the log has 4 segments but the model has 2"),
    ([HEADER + ",s1_ux,s1_uy"] + [r + ",1,0" for r in ROWS], r"column 's1_uz': missing column"),
    ([HEADER + ",s1_ux,s1_uy,s1_uz"] + [r + ",1,1,0" for r in ROWS], r"row 2, column 's1_ux': sensor direction is not a unit"),
])
def test_bad_logs_name_file_row_and_column(tmp_path, lines, match):
    p = _write(tmp_path, lines)
    with pytest.raises(BadInputError, match=match) as exc:
        read_insertion_log(p, 2)
    assert str(p) in str(exc.value) and "\n" not in str(exc.value)


def test_missing_log_file_is_bad_input(tmp_path):
    with pytest.raises(BadInputError, match="not found"):
        read_insertion_log(tmp_path / "nope.csv", 2)


GOOD = """model = "spbn"
[needle]
radius_mm = 1.25
k = 1.85e-4
sensor_offsets_mm = [[-1.0, 0.6, 0.0], [-1.0, -0.6, 0.0]]
[frame]
insertion_frame = [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]
[filter]
Qp = 1e-9
Qm_mm2 = 1.0
[simulation]
anything = "ignored"
"""


def test_contract_example_parameters_are_read(tmp_path):
    p = tmp_path / "params.toml"
    p.write_text(GOOD)
    par = read_params(p)
    assert par.model == "spbn" and par.n_segments == 2 and par.k == 1.85e-4
    assert par.sensor_offsets_mm.shape == (2, 3)
    np.testing.assert_array_equal(par.insertion_frame, np.eye(4))
    assert float(par.Qp) == 1e-9 and float(par.Qm_mm2) == 1.0
    assert par.check_state_vector("Qp", 11).shape == (11,)
    SpbnEKF(par)  # a filter can be built from it


def test_params_round_trip(tmp_path):
    sim = simulate_spbn("p2", 0.14, 1, length_mm=2.0)
    p = tmp_path / "params.toml"
    write_params(p, sim.params)
    back = read_params(p)
    np.testing.assert_allclose(back.sensor_offsets_mm, sim.params.sensor_offsets_mm)
    np.testing.assert_allclose(back.Qp, sim.params.Qp)
    assert back.k == sim.params.k and back.simulation["profile"] == "p2"


@pytest.mark.parametrize("edit, match", [
    (lambda s: s.replace('model = "spbn"', 'model = "pbn7"'), r"unknown model 'pbn7'"),
    (lambda s: s.replace('model = "spbn"\n', ''), r"missing key 'model'"),
    (lambda s: s.replace("radius_mm = 1.25", "radius_mm = 1.25\ncolour = 3"), r"\[needle\] unknown key 'colour'"),
    (lambda s: s.replace("insertion_frame =", "scale = 2\ninsertion_frame ="), r"\[frame\] unknown key 'scale'"),
    (lambda s: s.replace("Qp = 1e-9", "Qp = 1e-9\nQq = 1"), r"\[filter\] unknown key 'Qq'"),
    (lambda s: s.replace("[[-1.0, 0.6, 0.0], [-1.0, -0.6, 0.0]]", "[[-1.0, 0.6], [-1.0, -0.6]]"), r"sensor_offsets_mm: expected shape \[2, 3\], got \[2, 2\]"),
    (lambda s: s.replace("[[-1.0, 0.6, 0.0], [-1.0, -0.6, 0.0]]", "[[-1.0, 0.6, 0.0]]"), r"sensor_offsets_mm: expected shape"),
    (lambda s: s.replace("[0,0,0,1]]", "[0,0,0,1],[0,0,0,1]]"), r"insertion_frame: expected shape \[4, 4\]"),
    (lambda s: s.replace("[[1,0,0,0],[0,1,0,0]", "[[2,0,0,0],[0,1,0,0]"), r"insertion_frame: the 3x3 part must be a rotation"),
    (lambda s: s.replace("Qm_mm2 = 1.0", "Qm_mm2 = [1.0, 2.0]"), r"Qm_mm2: must be a number or a list of 3"),
    (lambda s: s.replace("Qm_mm2 = 1.0", "Qm_mm2 = -1.0"), r"Qm_mm2: variances must be >= 0"),
    (lambda s: s.replace("k = 1.85e-4", 'k = "big"'), r"\[needle\] k: must be a number"),
    (lambda s: s.replace("radius_mm = 1.25", "radius_mm = 0"), r"radius_mm: must be > 0"),
    (lambda s: s.replace("k = 1.85e-4\n", ""), r"\[needle\] missing key 'k'"),
    (lambda s: s.replace("[needle]", "[needle"), r"not valid TOML"),
])
def test_bad_parameter_files_are_clear_errors(tmp_path, edit, match):
    p = tmp_path / "params.toml"
    p.write_text(edit(GOOD))
    with pytest.raises(BadInputError, match=match) as exc:
        read_params(p)
    assert str(p) in str(exc.value)


def test_per_state_vector_of_the_wrong_length_is_bad_input(tmp_path):
    p = tmp_path / "params.toml"
    p.write_text(GOOD.replace("Qp = 1e-9", "Qp = [1e-9, 1e-9, 1e-9]"))
    par = read_params(p)
    with pytest.raises(BadInputError, match=r"Qp: must be a number or a list of 11"):
        SpbnEKF(par)


def test_estimate_and_truth_tracks_have_the_contract_columns_and_round_trip(tmp_path):
    sim = simulate_spbn("p1", 0.07, 2, length_mm=3.0)
    est = SpbnEKF(sim.params).run(sim.log)
    pe, pt = tmp_path / "est.csv", tmp_path / "truth.csv"
    write_track(pe, est)
    write_track(pt, sim.truth, truth=True)
    he = pe.read_text().splitlines()[0].split(",")
    fields = ("x", "y", "z", "qw", "qx", "qy", "qz", "roll_deg", "pos_std_mm")
    assert he[:19] == ["t"] + [f"{i}_{f}" for i in (1, 2) for f in fields]
    ht = pt.read_text().splitlines()[0].split(",")
    assert ht == ["t"] + [f"true_{i}_{f}" for i in (1, 2) for f in ("x", "y", "z", "qw", "qx", "qy", "qz", "roll_deg")]
    back = read_track(pe)
    np.testing.assert_allclose(back.position, est.position, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(back.quaternion, est.quaternion, rtol=1e-8, atol=1e-12)
    assert "k1_per_mm2" in back.extras
    tb = read_track(pt)
    np.testing.assert_allclose(tb.roll_deg, sim.truth.roll_deg, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(back.quaternion, axis=2), 1.0, atol=1e-8)


def test_params_dataclass_is_frozen():
    par = parse_params({"model": "spbn", "needle": {"radius_mm": 1.0, "k": 1e-4,
                                                      "sensor_offsets_mm": [[0, 0, 0], [0, 0, 0]]}})
    assert isinstance(par, EstimationParams)
    with pytest.raises(Exception):
        par.k = 2.0
