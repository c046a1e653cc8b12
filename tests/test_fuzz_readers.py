"""Fuzzing the readers and ``needlenav plan``'s arguments: success or a clean error, nothing else.

Hypothesis, seeded (``derandomize=True``: the examples are a function of the test alone,
so a failure reproduces) and bounded (``max_examples`` per test, ``deadline=None``
because the machine is shared). The only outcomes allowed:

- a reader returns a value or raises :class:`~needlenav.errors.BadInputError`;
- ``needlenav plan`` exits 0 or 3 with a complete ``plan.json``, or exits 2 with one line on
  stderr and nothing under ``--out``.

Anything else — another exception type, an internal error (exit 1), a traceback, a
half-written output — fails the test with the example that caused it.
"""

from __future__ import annotations

import contextlib
import copy
import csv
import io
import json
import tempfile
from pathlib import Path

import numpy as np
import pytest
import tomli_w
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from needlenav.cli import main
from needlenav.errors import BadInputError

FUZZ = settings(max_examples=150, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz")


def _file(folder: Path, name: str, content: str | bytes) -> Path:
    d = Path(tempfile.mkdtemp(dir=folder))
    p = d / name
    p.write_bytes(content if isinstance(content, bytes) else content.encode("utf-8", "surrogatepass"))
    return p


def _clean(fn, *args):
    """Call a reader: its value, or None after a BadInputError; anything else propagates (a failure)."""
    try:
        return fn(*args)
    except BadInputError as exc:
        assert str(exc).strip(), "a BadInputError must say what is wrong"
        return None


# ---------------------------------------------------------------- insertion logs (CSV)

LOG_HEAD = ["t", "l1", "l2", "s1_x", "s1_y", "s1_z", "s2_x", "s2_y", "s2_z"]


def _valid_log_rows(n=6):
    rows = []
    for r in range(n):
        rows.append([f"{0.1 * r:g}", f"{0.2 * r:g}", f"{0.1 * r:g}",
                     f"{-1 + 0.2 * r:g}", "0.6", "0", f"{-1 + 0.1 * r:g}", "-0.6", "0"])
    return [list(LOG_HEAD)] + rows  # a copy: the strategy mutates rows in place


CELL = st.one_of(
    st.sampled_from(["", " ", "nan", "inf", "-inf", "1e400", "0x10", "1,5", "\"", "1.0.0", "−1", "١", "NaN",
                     "1e-400", "+3", " 2 ", "\x00", "t", "l1", "s1_x"]),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-10**30, 10**30).map(str),
    st.text(max_size=12),
)


@st.composite
def mutated_logs(draw):
    rows = _valid_log_rows(draw(st.integers(0, 8)))
    for _ in range(draw(st.integers(0, 6))):
        kind = draw(st.sampled_from(["cell", "drop_row", "drop_col", "dup_col", "extra_cell", "swap_rows",
                                     "short_row", "rename"]))
        if kind == "cell" and rows:
            r = draw(st.integers(0, len(rows) - 1))
            if rows[r]:
                rows[r][draw(st.integers(0, len(rows[r]) - 1))] = draw(CELL)
        elif kind == "drop_row" and rows:
            rows.pop(draw(st.integers(0, len(rows) - 1)))
        elif kind == "drop_col" and rows and rows[0]:
            j = draw(st.integers(0, len(rows[0]) - 1))
            rows = [r[:j] + r[j + 1:] for r in rows]
        elif kind == "dup_col" and rows and rows[0]:
            j = draw(st.integers(0, len(rows[0]) - 1))
            rows = [r + r[j:j + 1] for r in rows]
        elif kind == "extra_cell" and rows:
            rows[draw(st.integers(0, len(rows) - 1))].append(draw(CELL))
        elif kind == "swap_rows" and len(rows) > 2:
            a, b = draw(st.integers(1, len(rows) - 1)), draw(st.integers(1, len(rows) - 1))
            rows[a], rows[b] = rows[b], rows[a]
        elif kind == "short_row" and rows:
            r = draw(st.integers(0, len(rows) - 1))
            rows[r] = rows[r][: draw(st.integers(0, len(rows[r])))]
        elif kind == "rename" and rows and rows[0]:
            rows[0][draw(st.integers(0, len(rows[0]) - 1))] = draw(st.sampled_from(LOG_HEAD + ["s1_ux", "x", ""]))
    buf = io.StringIO()
    csv.writer(buf, lineterminator=draw(st.sampled_from(["\n", "\r\n"]))).writerows(rows)
    return buf.getvalue()


@FUZZ
@given(text=st.one_of(mutated_logs(), st.text(max_size=200), st.binary(max_size=200)))
def test_insertion_log_reader_returns_a_log_or_a_clean_error(folder, text):
    from needlenav.io.insertion_log import read_insertion_log

    path = _file(folder, "log.csv", text)
    log = _clean(read_insertion_log, path, 2)
    if log is not None:  # what it accepted keeps the contract's promises
        assert len(log) >= 2 and np.all(np.diff(log.t) > 0) and np.all(np.isfinite(log.lengths))
        assert log.valid.any(axis=0).all()


@settings(FUZZ, max_examples=40)
@given(text=mutated_logs())
def test_estimate_on_a_fuzzed_log_exits_0_or_2_and_writes_only_on_success(folder, params_path, text):
    log = _file(folder, "log.csv", text)
    out = log.parent / "est.csv"
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        status = main(["estimate", "--params", str(params_path), "--log", str(log), "--out", str(out)])
    assert status in (0, 2), err.getvalue()
    if status == 2:
        assert err.getvalue().count("\n") == 1 and not out.exists()
    else:
        assert out.is_file()


@pytest.fixture(scope="module")
def params_path(folder):
    p = folder / "params.toml"
    p.write_text('model = "spbn"\n[needle]\nradius_mm = 1.25\nk = 1.85e-4\n'
                 'sensor_offsets_mm = [[-1.0, 0.6, 0.0], [-1.0, -0.6, 0.0]]\n'
                 '[filter]\nQm_mm2 = 0.0049\n')
    return p


# ---------------------------------------------------------------- parameters (TOML)

TOML_SCALAR = st.one_of(st.booleans(), st.integers(-10**20, 10**20), st.floats(allow_nan=True),
                        st.text(max_size=8), st.sampled_from(["spbn", "pbn4", "ekf"]))
TOML_VALUE = st.recursive(TOML_SCALAR, lambda inner: st.lists(inner, max_size=5), max_leaves=20)
KEYS = st.sampled_from(["radius_mm", "k", "sensor_offsets_mm", "insertion_frame", "Qp", "Qm_mm2", "P0",
                        "initial_roll_deg", "gate", "coupling_deg", "model", "extra"])


PLAUSIBLE = {  # values of the right kind, so that fuzzed documents are also accepted now and then
    "radius_mm": [1.25, 0.5, 0, -1.0], "k": [1.85e-4, 0, -1e-4, 1],
    "sensor_offsets_mm": [[[-1.0, 0.6, 0.0], [-1.0, -0.6, 0.0]], [[0.0, 0.0, 0.0]] * 4, [[1.0, 2.0]]],
    "insertion_frame": [np.eye(4).tolist(), [[0, -1, 0, 5], [1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
                        (2 * np.eye(4)).tolist()],
    "Qp": [1e-9, [1e-6] * 11, [1e-6] * 16, [1e-6] * 3, -1.0], "Qm_mm2": [1.0, [1.0, 1.0, 1.0], 0.0, [1.0, 1.0]],
    "P0": [1.0, [1.0] * 11], "initial_roll_deg": [0.0, 30.0], "gate": [0.0, 9.0, -1.0],
    "coupling_deg": [0.0, 1.5], "model": ["spbn", "pbn4"], "extra": [1],
}
TABLE_OF = {"radius_mm": "needle", "k": "needle", "sensor_offsets_mm": "needle", "insertion_frame": "frame",
            "Qp": "filter", "Qm_mm2": "filter", "P0": "filter", "initial_roll_deg": "filter", "gate": "filter",
            "coupling_deg": "filter", "model": "needle", "extra": "filter"}


@st.composite
def toml_docs(draw):
    if draw(st.integers(0, 3)) == 0:  # free-form: tables and keys drawn from the vocabulary
        doc = {}
        if draw(st.booleans()):
            doc["model"] = draw(st.one_of(st.sampled_from(["spbn", "pbn4", "pbn3", ""]), TOML_VALUE))
        for table in draw(st.lists(st.sampled_from(["needle", "frame", "filter", "simulation", "other"]),
                                   max_size=4, unique=True)):
            if draw(st.integers(0, 5)) == 0:
                doc[table] = draw(TOML_VALUE)  # a table that is not a table
            else:
                doc[table] = draw(st.dictionaries(KEYS, TOML_VALUE, max_size=6))
        return doc
    model = draw(st.sampled_from(["spbn", "pbn4"]))
    n = 2 if model == "spbn" else 4
    doc = {"model": model,
           "needle": {"radius_mm": 1.25, "k": 1.85e-4, "sensor_offsets_mm": [[-1.0, 0.5 * i, 0.0] for i in range(n)]},
           "frame": {"insertion_frame": np.eye(4).tolist()}, "filter": {"Qp": 1e-9, "Qm_mm2": 1.0}}
    for _ in range(draw(st.integers(0, 2))):
        key = draw(KEYS)
        table = TABLE_OF[key] if key != "model" else None
        how = draw(st.sampled_from(["plausible", "plausible", "random", "delete", "drop_table", "side_table"]))
        holder = doc if table is None else doc.setdefault(table, {})
        if how == "plausible":
            holder[key] = draw(st.sampled_from(PLAUSIBLE[key]))
        elif how == "random":
            holder[key] = draw(TOML_VALUE)
        elif how == "delete":
            holder.pop(key, None)
        elif how == "drop_table" and table is not None:
            doc.pop(table, None)
        else:
            doc["simulation"] = {"anything": draw(TOML_VALUE)}  # ignored by the reader
    return doc


def _toml_text(doc) -> str:
    try:
        return tomli_w.dumps(doc)
    except (TypeError, ValueError):  # e.g. a mixed-type array tomli-w cannot write: write a broken file
        return "model = [" + repr(doc)[:50]


@FUZZ
@given(text=st.one_of(toml_docs().map(_toml_text), st.text(max_size=200)))
@example(text="model = []\n")  # found by this test: an unhashable model raised TypeError
def test_params_reader_returns_params_or_a_clean_error(folder, text):
    from needlenav.estimation.registry import make_filter
    from needlenav.io.params import read_params

    path = _file(folder, "params.toml", text)
    params = _clean(read_params, path)
    if params is not None:
        assert params.model in ("spbn", "pbn4") and params.radius_mm > 0
        assert params.sensor_offsets_mm.shape == (params.n_segments, 3)
        # the filter checks the per-state lengths it alone knows; again a value or a clean error
        _clean(make_filter, params, "ekf", 0)


# ---------------------------------------------------------------- JSON: labels, plan.json

JSON = st.recursive(st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6),
                              st.floats(allow_nan=False, allow_infinity=False), st.text(max_size=8)),
                    lambda inner: st.one_of(st.lists(inner, max_size=4),
                                            st.dictionaries(st.text(max_size=6), inner, max_size=4)),
                    max_leaves=25)


@FUZZ
@given(obj=st.one_of(JSON, st.dictionaries(st.one_of(st.integers(-3, 5).map(str), st.text(max_size=4)), JSON,
                                           max_size=5)),
       raw=st.one_of(st.none(), st.text(max_size=40), st.binary(max_size=40)))
def test_labels_json_reader_returns_names_or_a_clean_error(folder, obj, raw):
    from needlenav.scene.readers import read_labels_json

    path = _file(folder, "labels.json", json.dumps(obj) if raw is None else raw)
    names = _clean(read_labels_json, path)
    if names is not None:
        assert all(int(k) > 0 and isinstance(v, str) and v.strip() for k, v in names.items())


def _good_plan() -> dict:
    pts = np.linspace([0.0, 0.0, 27.0], [0.0, 0.0, 0.0], 60).tolist()
    metrics = {"length_mm": 27.0, "normalized_length_pct": 0.0, "d_min_mm": 3.0, "d_mean_mm": 9.0,
               "k_max_per_mm": 0.0, "cost": 0.1}
    return {"version": 1,
            "query": {"entry": [0, 0, 27], "entry_radius_mm": 0, "target": [0, 0, 0], "planner": "ksv", "seed": 0},
            "needle": {"kmax_per_mm": 0.014, "diameter_mm": 2.5},
            "scene": {"source": "scene.nii.gz", "brain": None, "labels": {"1": "x"}, "voxel_size_mm": [2, 2, 2]},
            "candidates": [{"entry": [0, 0, 27], "target": [0, 0, 0], "points": pts, "metrics": metrics,
                            "timing_s": {"total": 1.0}}],
            "failures": [{"entry": [1, 0, 27], "reason": "none"}], "best": 0, "timing_s": {"total": 1.0}}


WRONG_TYPES = st.sampled_from([0, 5, True, -1.5, float("1e308"), "x", "", None, [], {}, [[1, 2]], [1, 2, 3],
                               {"a": 1}, [None], [[0, 0, 0], [0, 0, 1]]]).map(copy.deepcopy)  # never shared


@st.composite
def mutated_plans(draw):
    plan = _good_plan()
    for _ in range(draw(st.integers(1, 4))):
        # walk to a random place in the document and replace or delete what is there
        node, key = plan, None
        for _depth in range(draw(st.integers(0, 4))):
            keys = list(node) if isinstance(node, dict) else list(range(len(node))) if isinstance(node, list) else []
            if not keys:
                break
            key = draw(st.sampled_from(keys))
            if not isinstance(node[key], (dict, list)) or draw(st.booleans()):
                break
            node = node[key]
            key = None
        if key is None:
            keys = list(node) if isinstance(node, dict) else list(range(len(node))) if isinstance(node, list) else []
            if not keys:
                continue
            key = draw(st.sampled_from(keys))
        if isinstance(node, dict) and draw(st.integers(0, 3)) == 0:
            del node[key]
        else:
            node[key] = draw(st.one_of(WRONG_TYPES, JSON))
    return plan


@settings(FUZZ, max_examples=300)
@given(plan=mutated_plans())
@example(plan={**_good_plan(), "failures": 5})  # found by this test: TypeError in the report's old reader
@example(plan=_good_plan())
def test_plan_json_reader_returns_a_plan_or_a_clean_error(folder, plan):
    from needlenav.io.plan_json import plan_to_dict, read_plan_json, write_plan_json

    path = _file(folder, "plan.json", json.dumps(plan))
    read = _clean(read_plan_json, path)
    if read is not None:  # what it accepted, written back, reads back the same
        again = path.parent / "again.json"
        write_plan_json(again, read)
        assert plan_to_dict(read_plan_json(again)) == plan_to_dict(read)


# ---------------------------------------------------------------- EST.csv (report input)


def _good_est_rows(n=4):
    from needlenav.io.estimate_csv import track_columns

    head = track_columns(2)
    rows = [head]
    for r in range(n):
        vals = {c: "0" for c in head}
        vals.update({"t": f"{0.1 * r:g}", "1_qw": "1", "2_qw": "1", "1_x": f"{r:g}"})
        rows.append([vals[c] for c in head])
    return rows


@st.composite
def mutated_estimates(draw):
    rows = _good_est_rows(draw(st.integers(0, 5)))
    for _ in range(draw(st.integers(0, 5))):
        r = draw(st.integers(0, len(rows) - 1))
        if not rows[r]:
            continue
        j = draw(st.integers(0, len(rows[r]) - 1))
        action = draw(st.sampled_from(["cell", "drop_col", "short"]))
        if action == "cell":
            rows[r][j] = draw(CELL)
        elif action == "drop_col":
            rows = [row[:j] + row[j + 1:] for row in rows]
        else:
            rows[r] = rows[r][:j]
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerows(rows)
    return buf.getvalue()


@FUZZ
@given(text=st.one_of(mutated_estimates(), st.binary(max_size=120)))
@example(text=b"\x80")  # found by this test: a non-UTF-8 file raised UnicodeDecodeError
def test_estimate_csv_readers_return_a_track_or_a_clean_error(folder, text):
    from needlenav.io.estimate_csv import read_track
    from needlenav.report.estimation_report import load_estimation

    path = _file(folder, "est.csv", text)
    _clean(read_track, path)
    _clean(load_estimation, path)


# ---------------------------------------------------------------- needlenav plan arguments


@pytest.fixture(scope="module")
def scene_files(folder):
    import test_bad_input_matrix as m  # the same small synthetic scene (2 mm voxels, brain ball, one obstacle)

    return m.write_good_scene(folder / "scene")


# option -> (values that are good here, values that are bad input)
OPTION_VALUES = {
    "--entry": (["0,0,27", "-5,0,26", " 0 , 0 , 27 ", "1e-320,0,27", "0,-3,27.5"],
                ["nan,0,27", "0,27", "", "0,0,1e308", "a,b,c", "0,0,27,", "0,0,12"]),
    "--target": (["0,0,0", "-5,5,5", "5,-5,-5"], ["10,0,0", "0,0,100", "0,0,30.5", "0,0,-inf", "0,0,27"]),
    "--entry-radius": (["0", "2", "-0", "1e-9"], ["-1", "nan", "inf", "x"]),
    "--max-entries": (["1", "2", " 2", "99999999999999999999"], ["0", "-1", "1.5", "x"]),
    "--kmax": (["0.014", "0.05", "1", "1e-300"], ["0", "1.0000001", "-0", "nan", "0x1"]),
    "--diameter": (["2.5", "1", "1e-300"], ["0", "20.0001", "inf", "-2", "20"]),
    "--planner": (["ksv", "astar", "rg-rrt", "ellipsoidal"], ["KSV", "foo", ""]),
    "--seed": (["0", "7", "99999999999999999999999"], ["-1", "1e3", "0.5"]),
    "--workers": (["1", "2"], ["0", "many"]),
}


@st.composite
def plan_argvs(draw, scene_files):
    argv = ["plan"]
    scene = draw(st.sampled_from(["files"] * 3 + ["files+brain"] * 3 + ["none", "both", "missing"]))
    if scene.startswith("files") or scene == "both":
        argv += ["--obstacles", str(scene_files["obstacles"])]
    if scene == "files+brain":
        argv += ["--brain", str(scene_files["brain"])]
    if scene == "both":
        argv += ["--scene", "mni"]
    if scene == "missing":
        argv += ["--obstacles", str(scene_files["obstacles"]) + ".gone"]
    for option, (good, bad) in OPTION_VALUES.items():
        required = option in ("--entry", "--target")
        mode = draw(st.sampled_from(["skip"] * (1 if required else 9) + ["good"] * 9 * (2 if required else 1)
                                    + ["bad"] * 2))
        if mode == "skip":
            continue  # the default (or a required option left out)
        argv += [option, draw(st.sampled_from(good if mode == "good" else bad))]
        if draw(st.integers(0, 20)) == 0:
            argv += [option, draw(st.sampled_from(good + bad))]  # given twice: the last wins (argparse)
    if draw(st.integers(0, 15)) == 0:
        argv.insert(draw(st.integers(1, len(argv))), draw(st.sampled_from(["--bogus", "stray", "-x", "--"])))
    # every success stays small: a radius of at most 2 mm gives a handful of entry points
    return argv


@settings(FUZZ, max_examples=60)
@given(data=st.data())
def test_plan_with_fuzzed_arguments_exits_0_3_or_2_cleanly(folder, scene_files, data):
    argv = data.draw(plan_argvs(scene_files))
    out = Path(tempfile.mkdtemp(dir=folder)) / "out"
    err, std = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(std):
        status = main(argv + ["--out", str(out)])
    message = err.getvalue()
    assert status in (0, 2, 3), f"{argv}: exit {status}: {message}"
    assert "Traceback" not in message
    if status == 2:
        assert message.count("\n") == 1, message
        assert not out.exists() and list(out.parent.iterdir()) == []
    else:
        plan = json.loads((out / "plan.json").read_text())
        assert (status == 0) == bool(plan["candidates"])
        assert sorted(p.name for p in out.iterdir()) == ["best_path.mrk.json", "candidates.mrk.json",
                                                        "entry_target.mrk.json", "plan.json"]
